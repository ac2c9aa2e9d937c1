"""The result pytree of :func:`trajrep.solve`: statuses, the stop rule that fired, the solution.

Two codes say how a solve ended. :class:`Status` is the outcome a program
branches on (converged, saturated, stalled, out of budget, diverged);
:class:`StopReason` is the rule that fired, finer and with a message (which
convergence test, which saturation rule, which budget). Both are int32 arrays
in :class:`Solution`, so they survive ``jax.jit`` and ``jax.vmap``.
"""

from __future__ import annotations

import enum
from typing import Any

import equinox as eqx
import jax
import numpy as np
from jaxtyping import Array, Float, Int


class Status(enum.IntEnum):
    """How a solve ended. Compare with ``sol.status == Status.CONVERGED``."""

    CONVERGED = 0
    """A convergence test passed (``sol.reason`` says which), whatever rule noticed it: an
    iterative method that stalls or runs out of budget at an optimum ends converged."""
    SATURATED = 1
    """The error stopped falling at the rate of the decay law (11) at a plateau ``e* > 0``:
    the Gauss-Newton model at the end reaches no much lower error either."""
    MAX_STEPS = 2
    """The step or iteration budget (``max_steps``) was used up."""
    DIVERGED = 3
    """Non-finite values, or an error that grew past ``divergence`` times its initial value."""
    THETA_MAX = 4
    """The θ-flow ran to ``theta_max`` without meeting another stop rule."""
    STALLED = 5
    """The method could not make progress: the adaptive Δθ fell below its floor, the
    damping of an iterative method exceeded its limit (no step lowers the objective) away
    from an optimum, or the θ-flow slowed down short of an error it could still reach."""
    UNRESOLVED = 6
    """The grid no longer resolves the control: the discrete error and a finer
    re-integration of the same control part by more than ``grid_tolerance``."""
    INFEASIBLE = 7
    """A constrained solve converged to a point that violates the constraints, where no
    step lowers the violation any more (a local minimiser of the infeasibility): the
    problem is infeasible, or locally so from this start. (The ECSA route: its flow
    stopped with the goal or a constraint missed, :attr:`StopReason.UNMET`.)"""

    @property
    def message(self) -> str:
        return _STATUS_MESSAGES[self]

    @property
    def successful(self) -> bool:
        """Converged, saturated at the plateau (the end of a tracking problem), or
        stopped where the grid stops resolving the control (the end a grid allows)."""
        return self in (Status.CONVERGED, Status.SATURATED, Status.UNRESOLVED)


_STATUS_MESSAGES = {
    Status.CONVERGED: "converged",
    Status.SATURATED: "error saturated (stopped following the decay law)",
    Status.MAX_STEPS: "step budget used",
    Status.DIVERGED: "diverged",
    Status.THETA_MAX: "reached theta_max",
    Status.STALLED: "stalled (no further progress possible)",
    Status.UNRESOLVED: "the grid no longer resolves the control",
    Status.INFEASIBLE: "infeasible (locally: no step lowers the constraint violation)",
}


class StopReason(enum.IntEnum):
    """The stop rule that ended a solve; each belongs to one :class:`Status`."""

    TARGET = 0
    GRADIENT = 1
    DECREASE = 2
    STEP = 3
    RATE = 4
    LAW = 5
    STEP_FLOOR = 6
    DAMPING = 7
    BUDGET = 8
    HORIZON = 9
    NONFINITE = 10
    GROWTH = 11
    INTEGRATOR = 12
    STEP_RATE = 13
    GRID = 14
    KKT = 15
    INFEASIBLE = 16
    UNMET = 17
    STOPPED_SHORT = 18
    STATIONARY = 19
    ACCEPTABLE = 20

    @property
    def status(self) -> Status:
        return _REASONS[self][0]

    @property
    def message(self) -> str:
        return _REASONS[self][1]


_REASONS = {
    StopReason.TARGET: (Status.CONVERGED, "the error fell below the target"),
    StopReason.GRADIENT: (
        Status.CONVERGED,
        "the gradient's dual L2 norm fell below gtol times its initial value",
    ),
    StopReason.DECREASE: (
        Status.CONVERGED,
        "an accepted step changed the objective by less than ftol times its value",
    ),
    StopReason.STEP: (Status.CONVERGED, "an accepted step was shorter than xtol (relative)"),
    StopReason.RATE: (
        Status.SATURATED,
        "the damped flow realised less than saturation times the decay rate gamma",
    ),
    StopReason.LAW: (
        Status.SATURATED,
        "e_T lagged the decay law e_T(0) exp(-gamma theta) by more than law_tolerance",
    ),
    StopReason.STEP_FLOOR: (
        Status.STALLED,
        "the adaptive theta-step had to fall below dtheta_min / gamma (the flow turned stiff)",
    ),
    StopReason.DAMPING: (
        Status.STALLED,
        "the damping exceeded max_damping: no step lowers the objective any more",
    ),
    StopReason.BUDGET: (Status.MAX_STEPS, "the budget of max_steps steps was used up"),
    StopReason.HORIZON: (Status.THETA_MAX, "the flow reached theta_max"),
    StopReason.NONFINITE: (Status.DIVERGED, "non-finite values in the rollout, alpha or e_T"),
    StopReason.GROWTH: (
        Status.DIVERGED,
        "the error grew past divergence times its initial value",
    ),
    StopReason.INTEGRATOR: (Status.DIVERGED, "the theta integrator failed"),
    StopReason.STEP_RATE: (
        Status.SATURATED,
        "the last theta-step lowered e_T at less than saturation times the decay law's rate",
    ),
    StopReason.GRID: (
        Status.UNRESOLVED,
        "the discrete error and a finer re-integration of the control parted by more than "
        "grid_tolerance (lower errors would exploit the grid)",
    ),
    StopReason.KKT: (
        Status.CONVERGED,
        "the KKT conditions (stationarity, feasibility, complementarity) hold to tol",
    ),
    StopReason.ACCEPTABLE: (
        Status.CONVERGED,
        "the KKT conditions hold to acceptable_tol (IPOPT's acceptable level), for "
        "acceptable_iter iterations in a row or at the end of the budget; not to tol",
    ),
    StopReason.INFEASIBLE: (
        Status.INFEASIBLE,
        "the constraints stay violated: no step lowers the violation, or the elastic "
        "goal's optimum misses the goal (a stationary point of the infeasibility)",
    ),
    StopReason.UNMET: (
        Status.INFEASIBLE,
        "the flow on the extended (ECSA) problem stopped with the goal or a constraint "
        "missed by more than extend_problem's tolerance (out of reach, or locally so; or a "
        "flow target looser than the tolerance)",
    ),
    StopReason.STOPPED_SHORT: (
        Status.STALLED,
        "the flow fell behind the decay law, but it stopped short: the Gauss-Newton model "
        "at its end still removes at least reachable_fraction of e_T, so the error could "
        "still decrease (try a smaller damping, or trajrep.GaussNewton from this control)",
    ),
    StopReason.STATIONARY: (
        Status.CONVERGED,
        "first-order optimal: the Gauss-Newton model promises a decrease below "
        "stationary_tol times the objective (noticed at a stall or at the step budget)",
    ),
}

RUNNING = -1
"""The reason code of a loop that has not stopped yet."""


def status_of(reason: Array) -> Array:
    """The :class:`Status` codes of :class:`StopReason` codes (traceable)."""
    table = np.asarray([_REASONS[r][0] for r in StopReason], dtype=np.int32)
    return jax.numpy.asarray(table)[reason]


def successful_reason(reason: Array) -> Array:
    """Whether :class:`StopReason` codes end successfully (their status's
    :attr:`Status.successful`; traceable)."""
    table = np.asarray([_REASONS[r][0].successful for r in StopReason])
    return jax.numpy.asarray(table)[reason]


class Solution(eqx.Module):
    """Result of a solve. Histories have a fixed length (``max_steps + 1``; an iterative
    method's at most 4096 entries: the start, the first 4094 accepted steps and the
    last) and are padded with ``inf`` past ``num_steps``, so that solutions can be batched.

    Attributes:
        progress: where the history was saved: θ for the θ-flow, the
            iteration number for iterative methods (``progress_label`` says
            which); ``0`` first.
        error_history: the objective at those points, ``(H, s)``
            (``e_T`` for the θ-flow; the scalar objective for iterative methods).
        control: final control parameters ``p`` (the representation's vector).
        controls: the final control at the grid nodes, ``(N + 1, m)``.
        ts: the grid nodes, ``(N + 1,)``.
        states: the state trajectory ``q(t_k)`` under the final control.
        outputs: the output ``y(t_k)``.
        desired: the desired output ``y_d(t_k)``.
        error_initial, error_final: ``e_T`` at the start and at the end, ``(s,)``
            (with the task map's control penalty, if it has one).
        tracking_error_final: the tracking part of ``error_final`` alone.
        progress_final: θ where the flow ended, or the number of iterations.
        status: a :class:`Status` code (int32).
        reason: the :class:`StopReason` code of the rule that fired (int32).
        num_steps: accepted θ-steps or iterations; num_rejected: rejected ones.
        num_evaluations: evaluations of rollout + derivative (+ pseudo-inverse or step).
        solver_state: what a later solve of a neighbouring problem can start from
            (``trajrep.solve(..., warm_start=sol)``), for solvers that warm start
            (:class:`~trajrep.InteriorPoint`: its primal-dual point); else ``None``. Not
            saved by :func:`~trajrep.save_solution`.
        progress_label: ``"theta"`` or ``"iteration"`` (static).
    """

    progress: Float[Array, " H"]
    error_history: Float[Array, "H s"]
    control: Array
    controls: Array
    ts: Array
    states: Array
    outputs: Array
    desired: Array
    error_initial: Array
    error_final: Array
    tracking_error_final: Array
    progress_final: Array
    status: Int[Array, ""]
    reason: Int[Array, ""]
    num_steps: Int[Array, ""]
    num_rejected: Int[Array, ""]
    num_evaluations: Int[Array, ""]
    solver_state: Any = None
    progress_label: str = eqx.field(static=True, default="theta")

    @property
    def theta(self) -> Array:
        """θ at the saved points (θ-flow solutions only)."""
        return self._theta_field(self.progress, "theta")

    @property
    def theta_final(self) -> Array:
        """θ where the flow ended (θ-flow solutions only)."""
        return self._theta_field(self.progress_final, "theta_final")

    def _theta_field(self, value, name):
        if self.progress_label != "theta":
            raise AttributeError(
                f"Solution.{name}: this solution comes from an iterative method, which has "
                "iterations, not θ; use Solution.progress / Solution.progress_final"
            )
        return value

    def history(self) -> tuple[np.ndarray, np.ndarray]:
        """``(progress, objective)`` as NumPy arrays without the padding (unbatched solutions)."""
        x = np.asarray(self.progress)
        keep = np.isfinite(x)
        return x[keep], np.asarray(self.error_history)[keep]

    @property
    def status_name(self) -> str:
        """The status as a name, e.g. ``"converged"`` (unbatched solutions)."""
        return Status(int(self.status)).name.lower()

    @property
    def reason_name(self) -> str:
        """The stop rule as a name, e.g. ``"gradient"`` (unbatched solutions)."""
        return StopReason(int(self.reason)).name.lower()

    @property
    def message(self) -> str:
        """What happened, in words: the status and the rule that fired (unbatched solutions)."""
        reason = StopReason(int(self.reason))
        return f"{Status(int(self.status)).message}: {reason.message}"

    def __repr__(self) -> str:
        try:
            s = np.asarray(self.status)
            if s.ndim == 0:
                e0 = np.sum(np.asarray(self.error_initial))
                e1 = np.sum(np.asarray(self.error_final))
                return (
                    f"Solution({self.status_name} [{self.reason_name}], e_T {e0:.4g} -> "
                    f"{e1:.4g}, {self.progress_label} {float(self.progress_final):.4g}, "
                    f"{int(self.num_steps)} steps, {int(self.num_rejected)} rejected, "
                    f"{int(self.num_evaluations)} evaluations)"
                )
            return f"Solution(batch of {s.size}, statuses {np.bincount(s.ravel()).tolist()})"
        except Exception:  # traced or abstract: equinox's field view
            return super().__repr__()


def build_solution(problem, p: Array, errors: Array, states: Array, **fields) -> Solution:
    """Assemble a :class:`Solution` from the final control ``p``, its errors ``e_T``
    (penalty included) and states; ``fields`` give the rest (the record of the solve).

    ``status`` is derived from ``reason`` when not given. A system with a
    ``stop_reason(states, reason)`` method has the last word on the reason first: the
    ECSA extended system (:class:`~trajrep.ExtendedSystem`) turns a successful stop
    with the goal or a constraint missed into :attr:`StopReason.UNMET`.
    """
    grid = problem.grid
    outputs = jax.vmap(problem.system.output)(states)
    desired = jax.vmap(problem.task.desired)(grid.ts)
    if "status" not in fields:
        stop_reason = getattr(problem.system, "stop_reason", None)
        if stop_reason is not None:
            fields["reason"] = stop_reason(states, fields["reason"])
        fields["status"] = status_of(fields["reason"])
    return Solution(
        control=p,
        controls=problem.control_values(p),
        ts=grid.ts,
        states=states,
        outputs=outputs,
        desired=desired,
        error_final=errors,
        tracking_error_final=errors - problem.task.penalty(p, problem.control, grid),
        **fields,
    )
