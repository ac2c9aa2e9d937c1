"""The iterative-solver protocol and the one driver that runs it.

A method implements ``init`` / ``step`` / ``terminate`` / ``postprocess`` over
its own named state (:class:`AbstractIterativeSolver`); :func:`iterate` owns
everything else: the ``lax.while_loop``, the step budget, the inf-padded
histories (a fixed length, so that solutions batch under ``jax.vmap``: ``max_steps
+ 1`` entries, at most :data:`HISTORY_LENGTH`), the counters, the stop reason and
its status, and the :class:`~trajrep.Solution`, assembled from one rollout of the
final control.
"""

from __future__ import annotations

import abc
from typing import Any, Generic, TypeVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Int

from .._problem import Problem
from .._solution import RUNNING, Solution, StopReason, build_solution
from ._base import AbstractSolver

_State = TypeVar("_State")

HISTORY_LENGTH = 4096
"""The most entries an iterative solve's history keeps: its memory is bounded whatever
``max_steps`` allows. A solve with more accepted steps keeps the start and the first
``HISTORY_LENGTH - 2`` accepted steps, then, in the last entry, the latest accepted step
(at the end of the solve: the last one)."""


def history_length(max_steps: int) -> int:
    """The length of the histories of an iterative solve with the budget ``max_steps``."""
    return min(max_steps + 1, HISTORY_LENGTH)


class Report(eqx.Module):
    """What one ``init`` or ``step`` of an iterative solver tells the driver.

    Attributes:
        value: the objective at the (new) current control, a scalar.
        accepted: whether the step moved the control (``init``: ``True``).
        evaluations: rollout-equivalent evaluations the call spent (a rollout,
            a derivative sweep or a Riccati solve counts one).
    """

    value: Array
    accepted: Bool[Array, ""] | bool
    evaluations: Int[Array, ""] | int


class AbstractIterativeSolver(AbstractSolver, Generic[_State]):
    """An iterative method: ``init`` / ``step`` / ``terminate`` / ``postprocess``.

    The driver calls ``init`` once, then ``step`` until ``terminate`` says
    done or ``max_steps`` iterations have run, then ``postprocess``; it keeps
    the histories (the objective after each accepted step), the counters and
    the status, and assembles the :class:`~trajrep.Solution` from the final
    control's rollout (one more evaluation, counted by the driver). A
    non-finite objective at ``p0`` ends the solve before the first step.

    Subclasses have the fields ``max_steps`` (an int, static: it sizes the
    history, up to :data:`HISTORY_LENGTH`) and ``integrator`` (the rollout that
    defines the objective).
    Everything must be traceable: the driver runs inside ``jax.jit``.
    """

    @abc.abstractmethod
    def init(self, problem: Problem, p0: Array) -> tuple[_State, Report]:
        """The state at the initial control, and the report of what it cost."""

    @abc.abstractmethod
    def step(self, problem: Problem, p: Array, state: _State) -> tuple[Array, _State, Report]:
        """One iteration from the control ``p``: ``(p_next, state_next, report)``."""

    @abc.abstractmethod
    def terminate(self, problem: Problem, p: Array, state: _State) -> tuple[Array, Array]:
        """``(done, reason)`` after a step: whether to stop, and the
        :class:`~trajrep.StopReason` code that says why (ignored while not done)."""

    def postprocess(self, problem: Problem, p: Array, state: _State) -> Array:
        """The control to report (default: the last one)."""
        return p

    def solver_state(self, problem: Problem, p: Array, state: _State) -> Any:
        """What a later solve can start from (:attr:`Solution.solver_state`), for solvers
        with ``supports_warm_start``; default none."""
        return None

    def warm_init(self, problem: Problem, p0: Array, previous: Any) -> tuple[_State, Report]:
        """``init`` from a previous solve's :attr:`~trajrep.Solution.solver_state`
        (solvers with ``supports_warm_start``)."""
        raise NotImplementedError(f"{type(self).__name__} does not warm start")

    def run(self, problem: Problem, p0: Array, warm_start: Any = None) -> Solution:
        return iterate(self, problem, p0, warm_start)


class _Carry(eqx.Module):
    p: Array
    state: Any
    iterations: Int[Array, ""]
    accepted: Int[Array, ""]
    evaluations: Int[Array, ""]
    history_x: Array
    history_value: Array
    reason: Int[Array, ""]


def iterate(
    solver: AbstractIterativeSolver, problem: Problem, p0: Array, warm_start: Any = None
) -> Solution:
    """Run ``solver`` from ``p0`` (and a previous solve's ``solver_state``, if given) to a
    stop rule or its budget; return the :class:`Solution`."""
    dtype = p0.dtype
    if warm_start is None:
        state, report = solver.init(problem, p0)
    else:
        state, report = solver.warm_init(problem, p0, warm_start)
    value0 = jnp.asarray(report.value, dtype)
    size = history_length(solver.max_steps)
    history_x = jnp.full((size,), jnp.inf, dtype).at[0].set(0.0)
    history_value = jnp.full((size, 1), jnp.inf, dtype).at[0, 0].set(value0)
    int32 = jnp.int32
    reason0 = jnp.where(jnp.isfinite(value0), RUNNING, StopReason.NONFINITE).astype(int32)
    zero = jnp.asarray(0, int32)
    init = _Carry(
        p0, state, zero, zero, jnp.asarray(report.evaluations, int32), history_x,
        history_value, reason0,
    )  # fmt: skip

    def cond(c):
        return c.reason == RUNNING

    def body(c):
        p, state, report = solver.step(problem, c.p, c.state)
        k = c.iterations + 1
        good = jnp.asarray(report.accepted)
        accepted = c.accepted + good.astype(int32)
        # Past the end of the history the last entry is overwritten: it keeps the latest.
        at = jnp.minimum(accepted, size - 1)
        history_x = jnp.where(good, c.history_x.at[at].set(k.astype(dtype)), c.history_x)
        history_value = jnp.where(
            good, c.history_value.at[at, 0].set(report.value), c.history_value
        )
        done, why = solver.terminate(problem, p, state)
        reason = jnp.where(done, why, jnp.where(k >= solver.max_steps, StopReason.BUDGET, RUNNING))
        evaluations = c.evaluations + jnp.asarray(report.evaluations, int32)
        return _Carry(
            p, state, k, accepted, evaluations, history_x, history_value, reason.astype(int32)
        )

    out = jax.lax.while_loop(cond, body, init)
    p = solver.postprocess(problem, out.p, out.state)
    errors, states = solver.integrator.errors(problem, p)
    return build_solution(
        problem,
        p,
        errors,
        states,
        progress=out.history_x,
        error_history=out.history_value,
        error_initial=jnp.reshape(value0, (1,)),
        progress_final=out.iterations.astype(dtype),
        reason=out.reason,
        num_steps=out.accepted,
        num_rejected=out.iterations - out.accepted,
        num_evaluations=out.evaluations + 1,
        progress_label="iteration",
        solver_state=solver.solver_state(problem, p, out.state),
    )
