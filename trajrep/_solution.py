"""The result pytree of :func:`trajrep.solve` and its status codes."""

from __future__ import annotations

import enum

import equinox as eqx
import numpy as np
from jaxtyping import Array, Float, Int


class Status(enum.IntEnum):
    """How a solve ended. Stored as an int32 array in :class:`Solution`, so that it
    survives ``jax.jit`` and ``jax.vmap``; compare with ``sol.status == Status.CONVERGED``.
    """

    CONVERGED = 0
    """The target error was reached."""
    SATURATED = 1
    """The error stopped falling: the damped flow realised less than ``saturation * gamma``."""
    MAX_STEPS = 2
    """The step budget (``max_steps``) was used up."""
    DIVERGED = 3
    """Non-finite values (or an exploding error) appeared in the rollout, ``alpha`` or ``e_T``."""
    THETA_MAX = 4
    """The flow ran to ``theta_max`` without meeting another stop rule."""

    @property
    def message(self) -> str:
        return _MESSAGES[self]


_MESSAGES = {
    Status.CONVERGED: "target error reached",
    Status.SATURATED: "error saturated (stopped falling)",
    Status.MAX_STEPS: "step budget used",
    Status.DIVERGED: "non-finite values or exploding error (diverged)",
    Status.THETA_MAX: "reached theta_max",
}


class Solution(eqx.Module):
    """Result of a solve. Histories have a fixed length (``max_steps + 1``) and are
    padded with ``inf`` past ``num_steps``, so that solutions can be batched.

    Attributes:
        theta: θ at the saved points (θ = 0 first).
        error_history: ``e_T`` at those points, shape ``(max_steps + 1, s)``.
        control: final control parameters ``p`` (the representation's vector).
        controls: the final control at the grid nodes, ``(N + 1, m)``.
        ts: the grid nodes, ``(N + 1,)``.
        states: the state trajectory ``q(t_k)`` under the final control.
        outputs: the output ``y(t_k)``.
        desired: the desired output ``y_d(t_k)``.
        error_initial, error_final: ``e_T`` at θ = 0 and at the end, ``(s,)``
            (with the task map's control penalty, if it has one).
        tracking_error_final: the tracking part of ``error_final`` alone.
        theta_final: θ where the solve ended.
        status: a :class:`Status` code (int32).
        num_steps: accepted θ-steps; num_rejected: rejected ones.
        num_evaluations: evaluations of rollout + ``alpha`` + pseudo-inverse.
    """

    theta: Float[Array, " H"]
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
    theta_final: Array
    status: Int[Array, ""]
    num_steps: Int[Array, ""]
    num_rejected: Int[Array, ""]
    num_evaluations: Int[Array, ""]

    def history(self) -> tuple[np.ndarray, np.ndarray]:
        """``(theta, e_T)`` as NumPy arrays without the padding (unbatched solutions)."""
        theta = np.asarray(self.theta)
        keep = np.isfinite(theta)
        return theta[keep], np.asarray(self.error_history)[keep]

    @property
    def status_name(self) -> str:
        """The status as a name, e.g. ``"converged"`` (unbatched solutions)."""
        return Status(int(self.status)).name.lower()
