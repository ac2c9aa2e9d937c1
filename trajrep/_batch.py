"""Many problems at once: one ``jax.vmap`` of the solve.

The solve is one ``equinox.filter_jit``-compiled function of the problem's
arrays, so a batch of problems is a ``jax.vmap`` of it. Each member of the
batch keeps its own adaptive steps, stop rules and :class:`Status`: under
``vmap`` the while loop runs until the last member stops, and a member that
has stopped (converged, saturated or diverged) is frozen, so one problem
diverging does not spoil the others. The result is one :class:`Solution`
whose every leaf has a leading batch axis; :func:`take` picks one problem out
of it. Multistart (:mod:`trajrep._multistart`) and sharding over devices
(:mod:`trajrep._sharding`) build on this.
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from ._problem import Problem
from ._solution import Solution, Status
from ._solve import _solve, check_entry, raise_unless_successful
from ._solver import AbstractSolver, ThetaFlow

# ---------------------------------------------------------------------------
# Checks at the API boundary (concrete arrays only, before anything is traced).


def _batch_size(name: str, x, trailing: tuple[int, ...]) -> int:
    shape = tuple(np.shape(x))
    if len(shape) != 1 + len(trailing) or shape[1:] != trailing:
        raise ValueError(
            f"{name} must have shape (B, {', '.join(map(str, trailing))}); got {shape}"
        )
    if shape[0] < 1:
        raise ValueError(f"{name} must hold at least one problem; got batch size 0")
    return shape[0]


def _check_finite(name: str, x) -> None:
    if not isinstance(x, jax.core.Tracer) and not np.all(np.isfinite(np.asarray(x))):
        raise ValueError(f"{name} must be finite; got non-finite values")


def _batched_args(problem: Problem, solver, u0, q0, gamma, desired) -> tuple[dict, int | None]:
    """Validate and convert the batched arguments; return them and the batch size."""
    dtype = problem.u0.dtype
    args: dict[str, Any] = {"u0": None, "q0": None, "gamma": None, "desired": None}
    sizes: dict[str, int] = {}
    if u0 is not None:
        u0 = jnp.asarray(u0, dtype=dtype)
        sizes["u0"] = _batch_size("u0", u0, problem.u0.shape)
        _check_finite("u0", u0)
        args["u0"] = u0
    if q0 is not None:
        q0 = jnp.asarray(q0, dtype=dtype)
        sizes["q0"] = _batch_size("q0", q0, problem.q0.shape)
        _check_finite("q0", q0)
        args["q0"] = q0
    if gamma is not None:
        if not hasattr(solver, "gamma"):
            raise TypeError(
                f"gamma= needs a solver with a gamma field; got {type(solver).__name__}"
            )
        gamma = jnp.asarray(gamma, dtype=dtype)
        sizes["gamma"] = _batch_size("gamma", gamma, ())
        g = np.asarray(gamma)
        if not np.all(np.isfinite(g)) or not np.all(g > 0):
            raise ValueError(f"gamma must be finite and > 0; got {g!r}")
        args["gamma"] = gamma
    if desired is not None:
        if not callable(desired):
            raise TypeError("desired must be a callable (an eqx.Module) t -> y_d(t)")
        leaves = jax.tree.leaves(eqx.filter(desired, eqx.is_array))
        if not leaves:
            raise ValueError("desired has no array fields to batch over")
        for leaf in leaves:
            if leaf.ndim == 0:
                raise ValueError("every array field of desired needs a leading batch axis")
            sizes["desired"] = leaf.shape[0]
            if leaf.shape[0] != leaves[0].shape[0]:
                raise ValueError("the array fields of desired have different batch sizes")
        args["desired"] = desired
    if len(set(sizes.values())) > 1:
        raise ValueError(f"the batched arguments have different batch sizes: {sizes}")
    return args, next(iter(sizes.values()), None)


def _problem_batch_size(problem: Problem, problem_axes) -> int:
    if problem_axes != 0:
        raise ValueError("problem_axes must be None or 0 (every array leaf batched on axis 0)")
    leaves = jax.tree.leaves(eqx.filter(problem, eqx.is_array))
    sizes = {leaf.shape[0] if leaf.ndim > 0 else 0 for leaf in leaves}
    if len(sizes) != 1 or 0 in sizes:
        raise ValueError(
            "with problem_axes=0 every array leaf of problem needs the same leading batch axis;"
            f" found leading sizes {sorted(sizes)}"
        )
    return sizes.pop()


# ---------------------------------------------------------------------------
# The batched core.


def _one(problem: Problem, solver: AbstractSolver, args: dict) -> Solution:
    """One member of the batch: substitute its own arrays, then the usual solve."""
    if args["q0"] is not None:
        problem = eqx.tree_at(lambda p: p.q0, problem, args["q0"])
    if args["desired"] is not None:
        problem = eqx.tree_at(lambda p: p.task.desired, problem, args["desired"])
    if args["gamma"] is not None:
        # gamma is a field of ThetaFlow; an array value works everywhere it is used
        # (the rate in (13), theta_max and the step bounds scale with 1/γ).
        solver = eqx.tree_at(lambda s: s.gamma, solver, args["gamma"])
    p0 = problem.u0 if args["u0"] is None else args["u0"]
    return _solve(problem, solver, p0)


def _map_members(member, mapped, chunk_size):
    """``member`` over the leading axis of ``mapped``: one vmap, or chunks of it in sequence."""
    dynamic, static = eqx.partition(mapped, eqx.is_array)

    def f(d):
        return member(eqx.combine(d, static))

    if chunk_size is None:
        return jax.vmap(f)(dynamic)
    # lax.map runs chunks of chunk_size members one after another (each chunk a
    # vmap): on a CPU, where one solve already keeps a core busy, chunk_size=1
    # spares the batch from waiting for its slowest member at every θ step.
    return jax.lax.map(f, dynamic, batch_size=chunk_size)


@eqx.filter_jit
def _solve_batch(problem, solver, args, problem_axes, chunk_size):
    # Only the given arrays get the batch axis; the problem and solver are shared.
    if problem_axes is None:
        return _map_members(lambda a: _one(problem, solver, a), args, chunk_size)
    return _map_members(lambda m: _one(m[0], solver, m[1]), (problem, args), chunk_size)


def solve_batch(
    problem: Problem,
    solver: AbstractSolver | None = None,
    *,
    u0: Array | None = None,
    q0: Array | None = None,
    gamma: Array | None = None,
    desired: Any = None,
    problem_axes: int | None = None,
    chunk_size: int | None = None,
    throw: bool = False,
) -> Solution:
    """Solve a batch of problems that differ in ``u_0``, ``q_0``, ``γ`` or ``y_d``.

    Every member runs the θ-flow (13) of ``solver`` with its own adaptive steps
    and stop rules, all under one ``jax.vmap`` and one compilation. Members that
    stop early are frozen while the others go on, so a member that diverges
    only gets ``Status.DIVERGED`` itself.

    Args:
        problem: the shared :class:`Problem` (or, with ``problem_axes=0``, a
            problem whose array leaves all carry a leading batch axis, e.g. one
            built by ``equinox.filter_vmap`` over a function returning a
            ``Problem``).
        solver: the method, default :class:`ThetaFlow`.
        u0: initial controls, shape ``(B, *problem.u0.shape)``.
        q0: initial states, shape ``(B, n)``.
        gamma: decay rates ``γ`` of (11), shape ``(B,)`` (a solver with a
            ``gamma`` field, such as :class:`ThetaFlow`).
        desired: a batched ``y_d``: a callable ``equinox.Module`` (e.g.
            ``trajrep.paper.Circle``) whose array fields all have a leading
            batch axis, replacing ``problem.task.desired``.
        problem_axes: ``None`` (the problem is shared) or ``0``.
        chunk_size: ``None`` (default) solves all members in one ``jax.vmap``,
            best on a GPU, where a single solve leaves the device mostly idle.
            An int solves chunks of that many members one after another
            (``jax.lax.map``); ``1`` is a compiled loop of single solves, which
            is as fast per problem as single solves on a CPU.
        throw: raise if any member ends other than converged, saturated or unresolved
            (as :func:`trajrep.solve`), naming the stop rule of the first such member.
            The check runs on the batch's result, outside its compiled program, so
            ``throw=True`` and ``throw=False`` share one program.

    Returns:
        A :class:`Solution` whose leaves have a leading batch axis ``B``:
        ``sol.status`` is ``(B,)``, ``sol.error_final`` is ``(B, s)`` and so
        on. :func:`take` gives member ``i`` as an ordinary solution.

    Example:
        >>> sim = trajrep.paper.simulation(3, num_steps=250)
        >>> u0 = sim.problem.u0 * jnp.linspace(0.5, 1.5, 8)[:, None, None]
        >>> sols = trajrep.solve_batch(sim.problem, sim.solver(), u0=u0)
        >>> sols.status, sols.error_final[:, 0]
    """
    solver = ThetaFlow() if solver is None else solver
    psize = None
    if problem_axes is not None and isinstance(problem, Problem):
        psize = _problem_batch_size(problem, problem_axes)
    check_entry(problem, solver, batched_problem=problem_axes is not None)
    args, size = _batched_args(problem, solver, u0, q0, gamma, desired)
    if psize is not None:
        if size is not None and size != psize:
            raise ValueError(f"the problem's batch size {psize} differs from the arguments' {size}")
        size = psize
    if size is None:
        raise ValueError("solve_batch needs at least one batched argument (u0, q0, gamma, desired)")
    if chunk_size is not None and (not isinstance(chunk_size, int) or chunk_size < 1):
        raise ValueError(f"chunk_size must be None or an int >= 1; got {chunk_size!r}")
    sols = _solve_batch(problem, solver, args, problem_axes, chunk_size)
    return raise_unless_successful(sols) if throw else sols


def take(solutions: Solution, index: int | Array) -> Solution:
    """Member ``index`` of a batched :class:`Solution` (or of any pytree batched the same
    way, every array with the batch axis first), as an unbatched one; a slice keeps a batch.

    Raises:
        ValueError: ``solutions`` holds an array without a batch axis.
        IndexError: a concrete ``index`` outside ``[-B, B)`` for a batch of ``B``.
    """
    if isinstance(index, slice):
        return jax.tree.map(lambda x: x[index], solutions)
    shapes = [jnp.shape(x) for x in jax.tree.leaves(solutions) if eqx.is_array(x)]
    if not shapes or not all(shapes):
        raise ValueError(
            "solutions must be batched (every array with a leading batch axis); got arrays "
            f"of shapes {shapes}"
        )
    size = shapes[0][0]
    if isinstance(index, int | np.integer) and not -size <= index < size:
        raise IndexError(f"index must be in [-{size}, {size}) for a batch of {size}; got {index}")
    return _take(solutions, jnp.asarray(index))


@eqx.filter_jit
def _take(solutions: Solution, index: Array) -> Solution:
    # One small program for the whole solution, not one eager gather per leaf (each a
    # compilation of its own at a new shape); the index is traced, so it is the same
    # program for every member.
    return jax.tree.map(lambda x: x[index], solutions)


@eqx.filter_jit
def best_index(solutions: Solution) -> Array:
    """Index of the lowest final ``sum(e_T)`` among the members that did not diverge.

    Non-finite errors count as diverged. If every member diverged, the answer
    is 0 (for :func:`multistart`, the given ``u_0``).
    """
    e = jnp.sum(solutions.error_final, axis=-1)
    ok = (solutions.status != Status.DIVERGED) & jnp.isfinite(e)
    return jnp.where(jnp.any(ok), jnp.argmin(jnp.where(ok, e, jnp.inf)), 0)
