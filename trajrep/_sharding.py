"""Batches split over several devices (``jax.shard_map``), on one host or many."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P
from jaxtyping import Array

from ._batch import _batched_args, _map_members, _one, take
from ._problem import Problem
from ._solution import Solution
from ._solve import check_entry
from ._solver import AbstractSolver, ThetaFlow

BATCH_AXIS = "batch"
"""Name of the mesh axis that :func:`solve_sharded` splits the batch over."""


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
        return _map_members(lambda a_: _one(pr, so, a_), a, chunk_size)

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
