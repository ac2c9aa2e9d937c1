"""Many problems at once: batched solves, multistart and sharding over devices.

The θ-flow (13) is one ``equinox.filter_jit``-compiled function of the
problem's arrays, so a batch of problems is a ``jax.vmap`` of it. Each member
of the batch keeps its own adaptive θ steps, stop rules and :class:`Status`:
under ``vmap`` diffrax's while loop runs until the last member stops, and a
member that has stopped (converged, saturated or diverged) is frozen, so one
problem diverging does not spoil the others. The result is one
:class:`Solution` whose every leaf has a leading batch axis; :func:`take`
picks one problem out of it.

Convergence of the flow depends on ``u_0`` (the paper's open problem, Sec. 5),
which is what :func:`multistart` is for: ``K`` initial controls solved as one
batch, keeping the lowest final ``e_T``.
"""

from __future__ import annotations

import math
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P
from jaxtyping import Array, PRNGKeyArray

from ._base import AbstractSolver
from ._control import FourierControl
from ._flow import ThetaFlow
from ._problem import Problem
from ._solution import Solution, Status
from ._solve import _solve
from ._validate import check_entry

BATCH_AXIS = "batch"
"""Name of the mesh axis that :func:`solve_sharded` splits the batch over."""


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


def _one(problem: Problem, solver: AbstractSolver, args: dict, throw: bool) -> Solution:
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
    return _solve(problem, solver, p0, throw)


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
def _solve_batch(problem, solver, args, problem_axes, chunk_size, throw):
    # Only the given arrays get the batch axis; the problem and solver are shared.
    if problem_axes is None:
        return _map_members(lambda a: _one(problem, solver, a, throw), args, chunk_size)
    return _map_members(lambda m: _one(m[0], solver, m[1], throw), (problem, args), chunk_size)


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
        throw: raise if any member ends as ``DIVERGED``.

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
    check_entry(problem, solver)
    args, size = _batched_args(problem, solver, u0, q0, gamma, desired)
    if problem_axes is not None:
        psize = _problem_batch_size(problem, problem_axes)
        if size is not None and size != psize:
            raise ValueError(f"the problem's batch size {psize} differs from the arguments' {size}")
        size = psize
    if size is None:
        raise ValueError("solve_batch needs at least one batched argument (u0, q0, gamma, desired)")
    if chunk_size is not None and (not isinstance(chunk_size, int) or chunk_size < 1):
        raise ValueError(f"chunk_size must be None or an int >= 1; got {chunk_size!r}")
    return _solve_batch(problem, solver, args, problem_axes, chunk_size, throw)


def take(solutions: Solution, index: int | Array) -> Solution:
    """Member ``index`` of a batched :class:`Solution`, as an unbatched solution."""
    return jax.tree.map(lambda x: x[index], solutions)


def best_index(solutions: Solution) -> Array:
    """Index of the lowest final ``sum(e_T)`` among the members that did not diverge.

    Non-finite errors count as diverged. If every member diverged, the answer
    is 0 (for :func:`multistart`, the given ``u_0``).
    """
    e = jnp.sum(solutions.error_final, axis=-1)
    ok = (solutions.status != Status.DIVERGED) & jnp.isfinite(e)
    return jnp.where(jnp.any(ok), jnp.argmin(jnp.where(ok, e, jnp.inf)), 0)


# ---------------------------------------------------------------------------
# Multistart.


def fourier_perturbations(
    problem: Problem, key: PRNGKeyArray, num: int, scale: float, harmonics: int = 3
) -> Array:
    """``num`` random low-order Fourier controls in the problem's representation.

    Each is ``delta(t) = c_0 + sum_{k<=harmonics} (a_k cos(2πkt/T) + b_k sin(2πkt/T))``
    per control component, with normal coefficients damped like ``1/k`` (smooth,
    low-frequency shapes), scaled to the RMS amplitude
    ``sqrt(||delta||^2_{L2} / T) = scale``, then projected onto ``problem.control``.

    Returns:
        An array of shape ``(num, *problem.u0.shape)``.
    """
    grid, m = problem.grid, problem.system.control_dim
    basis = FourierControl(harmonics)
    decay = jnp.concatenate([jnp.ones(1), 1.0 / jnp.tile(jnp.arange(1, harmonics + 1), 2)])
    coef = jax.random.normal(key, (num, 2 * harmonics + 1, m), dtype=problem.u0.dtype)
    coef = coef * decay[:, None]
    # ||delta||^2 = sum_j M_jj c_j^2 exactly for the orthogonal Fourier basis.
    rms = jnp.sqrt(jax.vmap(lambda c: basis.inner(c, c, grid))(coef) / grid.horizon)
    coef = coef * (scale / rms)[:, None, None]

    def project(c):
        return problem.control.project(lambda t: basis.evaluate(c, t, grid), grid, m)

    return jax.vmap(project)(coef)


def control_rms(problem: Problem, p: Array) -> Array:
    """The RMS amplitude ``sqrt(<u, u>_{L2} / T)`` of the control with parameters ``p``."""
    return jnp.sqrt(problem.control.inner(p, p, problem.grid) / problem.grid.horizon)


def multistart(
    problem: Problem,
    solver: AbstractSolver | None = None,
    *,
    num_starts: int = 16,
    seed: int = 0,
    scale: float | None = None,
    harmonics: int = 3,
    chunk_size: int | None = None,
) -> tuple[Solution, Solution]:
    """Solve from ``num_starts`` initial controls as one batch and keep the best.

    The starts are ``problem.u0`` itself and ``num_starts - 1`` perturbations
    ``u0 + delta_k``, where ``delta_k`` are random Fourier terms up to
    ``harmonics`` (see :func:`fourier_perturbations`), drawn with
    ``jax.random.key(seed)``. The best start has the lowest final ``sum(e_T)``
    among those that did not diverge (:func:`best_index`); since ``u0`` is
    among the starts, multistart never does worse than a single solve.

    Args:
        problem: the :class:`Problem`.
        solver: the method, default :class:`ThetaFlow`.
        num_starts: ``K >= 1``, the batch size.
        seed: the seed of the perturbations.
        scale: the RMS amplitude of each perturbation; default the RMS
            amplitude of ``u0`` (1 if ``u0 = 0``).
        harmonics: the highest harmonic of the perturbations.
        chunk_size: as in :func:`solve_batch`.

    Returns:
        ``(best, solutions)``: the best solution (unbatched) and the batch of all
        ``K`` (start ``k`` is ``take(solutions, k)``, start 0 is ``u0``).
    """
    if not isinstance(num_starts, int) or num_starts < 1:
        raise ValueError(f"num_starts must be an int >= 1; got {num_starts!r}")
    if not isinstance(harmonics, int) or harmonics < 0:
        raise ValueError(f"harmonics must be an int >= 0; got {harmonics!r}")
    if scale is None:
        scale = float(control_rms(problem, problem.u0))
        scale = scale if scale > 0 else 1.0
    if not math.isfinite(scale) or scale <= 0:
        raise ValueError(f"scale must be finite and > 0; got {scale!r}")
    u0 = problem.u0[None]
    if num_starts > 1:
        delta = fourier_perturbations(
            problem, jax.random.key(seed), num_starts - 1, scale, harmonics
        )
        u0 = jnp.concatenate([u0, problem.u0 + delta], axis=0)
    solutions = solve_batch(problem, solver, u0=u0, chunk_size=chunk_size)
    return take(solutions, best_index(solutions)), solutions


# ---------------------------------------------------------------------------
# Several devices.


def batch_mesh(devices=None) -> Mesh:
    """A one-axis mesh named ``"batch"`` over ``devices`` (default: all, ``jax.devices()``)."""
    devices = jax.devices() if devices is None else devices
    return Mesh(np.asarray(devices), (BATCH_AXIS,))


@eqx.filter_jit
def _solve_sharded(problem, solver, args, mesh, chunk_size):
    dynamic, static = eqx.partition((problem, solver, args), eqx.is_array)

    def local(dyn):
        # Each device solves its own slice with its own while loop: nothing is
        # communicated, so a device's loop ends when its own members stop.
        pr, so, a = eqx.combine(dyn, static)
        return _map_members(lambda a_: _one(pr, so, a_, False), a, chunk_size)

    # The problem and solver are replicated (P()); the batched arguments and
    # every leaf of the result are split over the batch axis.
    # check_vma=False: the body has no collectives, and the replicated problem
    # arrays meet per-device values inside lax.scan/while carries, which the
    # varying-manual-axes type check would otherwise reject.
    specs = (P(), P(), P(BATCH_AXIS))
    sharded = jax.shard_map(
        local, mesh=mesh, in_specs=(specs,), out_specs=P(BATCH_AXIS), check_vma=False
    )
    return sharded(dynamic)


def solve_sharded(
    problem: Problem,
    solver: AbstractSolver | None = None,
    u0_batch: Array | None = None,
    mesh: Mesh | None = None,
    *,
    q0: Array | None = None,
    gamma: Array | None = None,
    chunk_size: int | None = None,
) -> Solution:
    """:func:`solve_batch` with the batch split over several devices.

    The batch is laid out with ``NamedSharding(mesh, PartitionSpec("batch"))``
    and solved by ``jax.shard_map`` inside ``jax.jit`` (``equinox.filter_jit``):
    each device runs the vmapped θ-flow on its own slice, independently. The
    problem and solver are replicated. A batch that does not divide evenly is
    padded with copies of its last member, which are dropped from the result.
    The numbers equal :func:`solve_batch`'s (same arithmetic per member).

    Multi-host use: start the same program on every host and call
    ``jax.distributed.initialize()`` (or
    ``jax.distributed.initialize(coordinator_address, num_processes, process_id)``
    outside a managed cluster) before anything else touches JAX. Then
    ``jax.devices()``, and so the default mesh, spans the devices of all hosts.
    Give every process the same full ``u0_batch``; each host computes its own
    slice. The result is a global array: read it on every host with
    ``jax.experimental.multihost_utils.process_allgather(sol)``.

    Args:
        problem: the shared :class:`Problem`.
        solver: the method, default :class:`ThetaFlow`.
        u0_batch: initial controls, shape ``(B, *problem.u0.shape)``.
        mesh: a mesh with a ``"batch"`` axis; default :func:`batch_mesh` over
            all devices.
        q0: initial states ``(B, n)``, optional.
        gamma: decay rates ``(B,)``, optional.
        chunk_size: as in :func:`solve_batch`, for each device's slice.

    Returns:
        The batched :class:`Solution`, sharded over the mesh's batch axis.
    """
    solver = ThetaFlow() if solver is None else solver
    check_entry(problem, solver)
    mesh = batch_mesh() if mesh is None else mesh
    if BATCH_AXIS not in mesh.axis_names:
        raise ValueError(f"mesh needs an axis named {BATCH_AXIS!r}; got {mesh.axis_names}")
    args, size = _batched_args(problem, solver, u0_batch, q0, gamma, None)
    if size is None:
        raise ValueError("solve_sharded needs a batch: u0_batch, q0 or gamma")
    num_devices = mesh.shape[BATCH_AXIS]
    pad = -size % num_devices

    def place(x, spec):
        if pad and spec != P():
            x = jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)], axis=0)
        return jax.device_put(x, NamedSharding(mesh, spec))

    args = jax.tree.map(lambda x: place(x, P(BATCH_AXIS)), args)
    shared, static = eqx.partition((problem, solver), eqx.is_array)
    problem, solver = eqx.combine(jax.tree.map(lambda x: place(x, P()), shared), static)
    if chunk_size is not None and (not isinstance(chunk_size, int) or chunk_size < 1):
        raise ValueError(f"chunk_size must be None or an int >= 1; got {chunk_size!r}")
    out = _solve_sharded(problem, solver, args, mesh, chunk_size)
    return take(out, slice(0, size)) if pad else out
