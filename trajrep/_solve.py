"""The one entry point, :func:`trajrep.solve`."""

from __future__ import annotations

import equinox as eqx
from jaxtyping import Array

from ._base import AbstractSolver
from ._flow import ThetaFlow
from ._problem import Problem
from ._solution import Solution, Status
from ._validate import check_entry, check_initial_control


def solve(
    problem: Problem,
    solver: AbstractSolver | None = None,
    *,
    u0: Array | None = None,
    throw: bool = False,
) -> Solution:
    """Find the control that makes ``problem.system`` follow ``problem.task.desired``.

    Args:
        problem: the :class:`Problem`.
        solver: the method; default :class:`ThetaFlow` (the paper's θ-flow (13)).
        u0: initial control parameters, overriding ``problem.u0`` (shape of
            ``problem.u0``). Batch over it with ``jax.vmap``.
        throw: raise an error if the solve ends as ``DIVERGED`` (inside jit,
            through ``equinox.error_if``) instead of only reporting the status.

    Returns:
        A :class:`Solution` pytree. The whole solve runs under one
        ``equinox.filter_jit``; calling again with arrays of the same shapes
        reuses the compiled code.
    """
    solver = ThetaFlow() if solver is None else solver
    check_entry(problem, solver)
    p0 = problem.u0 if u0 is None else check_initial_control(problem, u0)
    return _solve(problem, solver, p0, throw)


@eqx.filter_jit
def _solve(problem, solver, p0, throw):
    sol = solver.run(problem, p0)
    if throw:
        status = eqx.error_if(
            sol.status, sol.status == Status.DIVERGED, "trajrep.solve: the flow diverged"
        )
        sol = eqx.tree_at(lambda s: s.status, sol, status)
    return sol
