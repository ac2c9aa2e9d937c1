"""The one entry point, :func:`trajrep.solve`, and the checks every entry point starts with."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array

from ._checks import once_per_object, recheck
from ._problem import Problem, check_initial_control
from ._solution import Solution, Status, StopReason
from ._solver import AbstractIterativeSolver, AbstractSolver, ThetaFlow


def check_entry(problem: Problem, solver: AbstractSolver, *, batched_problem: bool = False):
    """The checks of every public entry point (solve, solve_batch, implicit_solve, ...),
    before anything is traced: the kinds of ``problem`` and ``solver``, the problem's
    shapes and finiteness, the solver's options, and whether it applies to the problem.

    They run on every call (cheaply: shape evaluation, no solve), so that a problem or
    solver changed with ``equinox.tree_at`` gets the same messages as a fresh one.
    ``batched_problem``: the problem's arrays carry a leading batch axis (member 0 is checked).
    """
    if not isinstance(problem, Problem):
        raise TypeError(f"problem must be a trajrep.Problem; got {type(problem).__name__}")
    if not isinstance(solver, AbstractSolver):
        raise TypeError(
            f"solver must be a trajrep solver (e.g. trajrep.ThetaFlow); got {type(solver).__name__}"
        )
    member = problem
    if batched_problem:
        dynamic, static = eqx.partition(problem, eqx.is_array)
        member = eqx.combine(jax.tree.map(lambda x: x[0] if x.ndim else x, dynamic), static)
    once_per_object(Problem.check, member)
    once_per_object(recheck, solver)
    if member.constraints is not None and not solver.supports_constraints:
        raise TypeError(
            f"{type(solver).__name__} does not impose constraints, and this problem has "
            "constraints (problem.constraints); use a solver with supports_constraints, "
            "e.g. trajrep.InteriorPoint()"
        )
    solver.check(member)


def solve(
    problem: Problem,
    solver: AbstractSolver | None = None,
    *,
    u0: Array | None = None,
    warm_start: Solution | None = None,
    throw: bool = False,
) -> Solution:
    """Find the control that makes ``problem.system`` follow ``problem.task.desired``.

    Args:
        problem: the :class:`Problem`.
        solver: the method; default :class:`ThetaFlow` (the paper's θ-flow (13)).
        u0: initial control parameters, overriding ``problem.u0`` (shape of
            ``problem.u0``). Batch over it with ``jax.vmap``.
        warm_start: a previous :class:`Solution` of a neighbouring problem (the same
            system, shapes and solver kind; e.g. the goal or an obstacle moved) to start
            from: its control (unless ``u0`` is given) and its ``solver_state`` (for
            :class:`InteriorPoint`: the shooting states, slacks, multipliers and barrier
            parameter). Solvers with ``supports_warm_start`` only.
        throw: raise an error (also inside jit, through ``equinox``'s runtime errors)
            when the solve does not succeed (ends other than ``CONVERGED``,
            ``SATURATED`` or ``UNRESOLVED``); the message names the stop rule that fired.
            The check runs on the solve's result, outside its compiled program, so
            ``throw=True`` and ``throw=False`` share one program (and it can be kept in
            the persistent compilation cache, which holds no program with a host callback).

    Returns:
        A :class:`Solution` pytree; ``sol.status``, ``sol.reason`` and
        ``sol.message`` say how it ended. The whole solve runs under one
        ``equinox.filter_jit``; calling again with arrays of the same shapes
        reuses the compiled code.

    Raises:
        TypeError, ValueError: bad input, before anything is traced, naming the
            parameter, what was expected and what was given.
        TypeError: when differentiated (``jax.grad``, ``jax.jvp``, ...) with an iterative
            solver (every solver but :class:`ThetaFlow`), at trace time: its iterations
            are a ``lax.while_loop``; the message says what to use instead
            (:func:`trajrep.implicit_solve`, or ``ThetaFlow(..., stop_rules=False)``).
    """
    solver = ThetaFlow() if solver is None else solver
    check_entry(problem, solver)
    if warm_start is not None:
        check_warm_start(problem, solver, warm_start)
        if u0 is None:
            u0 = warm_start.control
    p0 = problem.u0 if u0 is None else check_initial_control(problem, u0)
    warm = None if warm_start is None else warm_start.solver_state
    sol = _solve(problem, solver, p0, warm)
    return raise_unless_successful(sol) if throw else sol


def _messages(entry: str, subject: str) -> tuple[str, ...]:
    # One message per stop rule, in StopReason's order (the runtime error's branch index).
    return tuple(
        f"{entry}: {subject} ended {r.status.name.lower()}: {r.message}" for r in StopReason
    )


_ERRORS = _messages("trajrep.solve", "the solve")
_BATCH_ERRORS = _messages("trajrep.solve_batch", "a member")


@eqx.filter_jit
def raise_unless_successful(sol: Solution) -> Solution:
    """``sol`` with a runtime error attached that fires unless it converged, saturated or
    ended unresolved. A batched ``sol`` (``status`` of shape ``(B,)``) fires unless every
    member did, naming the stop rule of the first member that did not.

    Compiled on its own (a few operations, one small program per solution shape), after
    the solve's program: the runtime error is a host callback, which would keep the solve's
    program out of JAX's persistent compilation cache."""
    failed = (sol.status != Status.CONVERGED) & (sol.status != Status.SATURATED)
    failed = (failed & (sol.status != Status.UNRESOLVED)).ravel()
    # The first failing member's rule (a single solve: its own); one scalar branch index.
    reason = sol.reason.ravel()[jnp.argmax(failed)]
    index = jnp.clip(reason, 0, len(_ERRORS) - 1)
    messages = _ERRORS if sol.status.ndim == 0 else _BATCH_ERRORS
    status = eqx.branched_error_if(sol.status, jnp.any(failed), index, messages)
    return eqx.tree_at(lambda s: s.status, sol, status)


def check_warm_start(problem: Problem, solver: AbstractSolver, warm_start) -> None:
    """The checks of ``solve``'s ``warm_start``: a solution, from a solver that warm
    starts, whose state fits this problem."""
    name = type(solver).__name__
    if not solver.supports_warm_start:
        raise TypeError(
            f"trajrep.solve: warm_start is not supported by {name} (its supports_warm_start "
            "is False); use a solver that warm starts, e.g. trajrep.InteriorPoint()"
        )
    if not isinstance(warm_start, Solution):
        raise TypeError(
            "trajrep.solve: warm_start must be a trajrep.Solution of a previous solve; got "
            f"{type(warm_start).__name__}"
        )
    if warm_start.solver_state is None:
        raise ValueError(
            "trajrep.solve: warm_start has no solver_state to start from (it comes from a "
            f"solver that does not warm start, or was loaded from a file); solve with {name} "
            "first, or pass its control as u0"
        )
    if jnp.ndim(warm_start.status) != 0:
        raise ValueError(
            "trajrep.solve: warm_start must be a single solution; got a batch of shape "
            f"{jnp.shape(warm_start.status)} (index one member, or vmap over solve)"
        )
    solver.check_warm_start(problem, warm_start.solver_state)


@eqx.filter_jit
def _solve(problem, solver, p0, warm=None):
    if isinstance(solver, AbstractIterativeSolver):
        return _iterations(problem, solver, p0, warm)
    return solver.run(problem, p0)


def not_differentiable_message(solver: AbstractSolver) -> str:
    """Why ``trajrep.solve`` refuses to differentiate ``solver``, and what to use instead."""
    name = type(solver).__name__
    head = (
        f"trajrep.solve: {name}'s iterations (a lax.while_loop) are not differentiable "
        "through trajrep.solve (JAX cannot reverse-differentiate the loop, and forward mode "
        "would differentiate the iterates, not the solution); "
    )
    if solver.supports_constraints:
        return head + (
            f"gradients of a {name} solve are not supported: trajrep.implicit_solve "
            "differentiates an unconstrained stationary point (grad e_T = 0), which a "
            "constrained optimum is not. Without constraints, use "
            "trajrep.implicit_solve(problem, trajrep.LevenbergMarquardt())."
        )
    return head + (
        f"use trajrep.implicit_solve(problem, {name}(...)) instead (the implicit function "
        "theorem at the converged solution: it needs a converged solve of a well-posed "
        "objective, e.g. a control penalty rho > 0 on a tracking problem), or "
        "trajrep.ThetaFlow(..., stop_rules=False) to differentiate the flow at a fixed theta."
    )


@eqx.filter_custom_jvp
def _iterations(problem, solver, p0, warm=None):
    """``solver.run``, whose derivative (forward or reverse) is a clear error at trace
    time instead of JAX's message from deep inside (or a derivative of the iterates)."""
    return solver.run(problem, p0, warm)


@_iterations.def_jvp
def _iterations_jvp(primals, tangents):
    raise TypeError(not_differentiable_message(primals[1]))
