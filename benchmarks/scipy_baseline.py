"""A paper-style θ-step in NumPy/SciPy: the stand-in for the paper's MATLAB code.

One step of the θ-flow as the paper computes it, its DAE (19):

* the state ``q(t)`` of (1) by ``scipy.integrate.solve_ivp`` (RK45, tight
  tolerances) under the piecewise-linear interpolation of the control samples;
* the fundamental matrix backwards from ``Φ(T, T) = I``,
  ``dΦ(T, t)/dt = -Φ(T, t) A(t)``, again by RK45 (``A`` from the state's dense
  output);
* ``α1(t) = Bᵀ(t) ∫_t^T Φᵀ(s, t) Cᵀ(s) W (y(s) - y_d(s)) ds`` (17), with
  ``Φ(s, t) = Φ(T, s)⁻¹ Φ(T, t)`` so that the integral is one reverse cumulative
  trapezoid sum of ``Φ(T, s)⁻ᵀ Cᵀ W (y - y_d)``; for K2 one column per output
  component (``α2``, with ``Φᵀ(s, t)``, not the paper's misprinted ``Φᵀ(t, s)``);
* ``e_T`` (6) and ``‖α‖²`` (or the Gram matrix ``Γ = ∫ α2ᵀ α2 dt``) by the
  trapezoid rule, and the direction ``du/dθ = -γ α Γ⁻¹ e_T`` of (13)/(16).

The dynamics and ``A, B, C`` of the two paper systems are written here by hand
in NumPy: a code path independent of trajrep (which uses autodiff), so that
comparing the two checks trajrep against the paper's formula.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
from scipy.integrate import solve_ivp

__all__ = [
    "PAPER_SIMULATIONS",
    "SYSTEMS",
    "PaperStep",
    "circle",
    "paper_alpha",
    "paper_step",
    "straight_line",
]


@dataclasses.dataclass(frozen=True)
class PaperSystem:
    """``q' = F(q, u)``, ``y = k(q)`` and its linearisation ``A, B, C`` (4), by hand."""

    name: str
    state_dim: int
    control_dim: int
    output_dim: int
    field: Callable[[np.ndarray, np.ndarray], np.ndarray]
    A: Callable[[np.ndarray, np.ndarray], np.ndarray]
    B: Callable[[np.ndarray], np.ndarray]
    output: Callable[[np.ndarray], np.ndarray]
    C: Callable[[np.ndarray], np.ndarray]


# --- Unicycle: q' = (u1 cos q3, u1 sin q3, u2), y = q. -------------------------------


def _uni_field(q, u):
    return np.array([u[0] * np.cos(q[2]), u[0] * np.sin(q[2]), u[1]])


def _uni_A(q, u):
    A = np.zeros((3, 3))
    A[0, 2] = -u[0] * np.sin(q[2])
    A[1, 2] = u[0] * np.cos(q[2])
    return A


def _uni_B(q):
    return np.array([[np.cos(q[2]), 0.0], [np.sin(q[2]), 0.0], [0.0, 1.0]])


UNICYCLE = PaperSystem(
    "unicycle", 3, 2, 3, _uni_field, _uni_A, _uni_B, lambda q: np.array(q), lambda q: np.eye(3)
)

# --- RR̄ manipulator after partial feedback linearisation, (21). ----------------------
# l1 = l2 = 0.5, m2 = 0.5 (m1 does not enter (21)). With k = m2 l1 l2 / 2:
#   M21 = k cos q2 + l2² m2 / 3,  M22 = l2² m2 / 3,  N21 = k q3 sin q2,  N22 = 0,
#   q4' = -(N21 q3 + N22 q4) / M22 - M21 / M22 u.

_L1, _L2, _M2 = 0.5, 0.5, 0.5
_K = _M2 * _L1 * _L2 / 2.0
_M22 = _L2**2 * _M2 / 3.0


def _rr_field(q, u):
    s2, c2 = np.sin(q[1]), np.cos(q[1])
    m21 = _K * c2 + _M22
    return np.array([q[2], q[3], u[0], -(_K * s2 * q[2] ** 2) / _M22 - m21 / _M22 * u[0]])


def _rr_A(q, u):
    s2, c2 = np.sin(q[1]), np.cos(q[1])
    A = np.zeros((4, 4))
    A[0, 2] = 1.0
    A[1, 3] = 1.0
    A[3, 1] = (-_K * c2 * q[2] ** 2 + _K * s2 * u[0]) / _M22
    A[3, 2] = -2.0 * _K * s2 * q[2] / _M22
    return A


def _rr_B(q):
    return np.array([[0.0], [0.0], [1.0], [-(_K * np.cos(q[1]) + _M22) / _M22]])


def _rr_output(q):
    a, b = q[0], q[0] + q[1]
    return np.array([_L1 * np.cos(a) + _L2 * np.cos(b), _L1 * np.sin(a) + _L2 * np.sin(b)])


def _rr_C(q):
    a, b = q[0], q[0] + q[1]
    return np.array(
        [
            [-_L1 * np.sin(a) - _L2 * np.sin(b), -_L2 * np.sin(b), 0.0, 0.0],
            [_L1 * np.cos(a) + _L2 * np.cos(b), _L2 * np.cos(b), 0.0, 0.0],
        ]
    )


RRBAR = PaperSystem("rrbar", 4, 1, 2, _rr_field, _rr_A, _rr_B, _rr_output, _rr_C)

SYSTEMS: dict[str, PaperSystem] = {"unicycle": UNICYCLE, "rrbar": RRBAR}


# --- The paper's desired trajectories, vectorised over t. -----------------------------


def straight_line(length: float, horizon: float) -> Callable[[np.ndarray], np.ndarray]:
    """Simulation 1's ``y_d(t) = (length (T - t)/T, 0)``; returns ``(len(t), 2)``."""

    def desired(t):
        t = np.asarray(t, dtype=float)
        return np.stack([length * (horizon - t) / horizon, np.zeros_like(t)], axis=-1)

    return desired


def circle(period: float, radius: float = 1.0) -> Callable[[np.ndarray], np.ndarray]:
    """Sims 2-3: ``q_d(t) = (r sin φ, -r cos φ, φ)``, ``φ = 2πt/T``; ``(len(t), 3)``."""

    def desired(t):
        phase = 2.0 * np.pi * np.asarray(t, dtype=float) / period
        return np.stack([radius * np.sin(phase), -radius * np.cos(phase), phase], axis=-1)

    return desired


PAPER_SIMULATIONS: dict[int, dict] = {
    1: dict(
        system="rrbar",
        task="K1",
        horizon=5.0,
        gamma=3.0,
        q0=np.zeros(4),
        u0=lambda t: 0.1 * np.sin(2 * np.pi * np.asarray(t) / 5.0)[..., None],
        desired=straight_line(_L1 + _L2, 5.0),
    ),
    2: dict(
        system="unicycle",
        task="K2",
        horizon=5.0,
        gamma=4.0,
        q0=np.array([0.0, -1.0, 0.0]),
        u0=lambda t: np.stack([np.asarray(t) / 4, np.asarray(t) / 4], axis=-1),
        desired=circle(5.0),
    ),
    3: dict(
        system="unicycle",
        task="K1",
        horizon=10.0,
        gamma=4.0,
        q0=np.zeros(3),
        u0=lambda t: np.full(np.shape(t) + (2,), np.pi / 5),
        desired=circle(10.0),
    ),
}
"""The paper's three simulations (Sec. 4.2) in NumPy: system, task, T, γ, q0, u0, y_d."""


# --- One θ-step. ----------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class PaperStep:
    """One θ-step of (19) on the grid.

    Attributes:
        errors: ``e_T``, ``(s,)`` (s = 1 for K1, r for K2).
        alpha: ``α(t_k)``, ``(N + 1, m, s)``.
        gram: ``Γ = ∫ αᵀ α dt`` (``‖α1‖²`` for K1), ``(s, s)``.
        direction: ``du/dθ(t_k) = -γ α Γ⁻¹ e_T``, ``(N + 1, m)``.
        states: ``q(t_k)``, ``(N + 1, n)``.
    """

    errors: np.ndarray
    alpha: np.ndarray
    gram: np.ndarray
    direction: np.ndarray
    states: np.ndarray


def _trapezoid_weights(ts: np.ndarray) -> np.ndarray:
    dt = np.diff(ts)
    w = np.zeros_like(ts)
    w[:-1] += dt / 2
    w[1:] += dt / 2
    return w


def paper_step(
    system_name: str,
    ts: np.ndarray,
    u_samples: np.ndarray,
    q0: np.ndarray,
    desired_fn: Callable[[np.ndarray], np.ndarray],
    task: str = "K1",
    gamma: float = 1.0,
    weights: np.ndarray | None = None,
    rtol: float = 1e-10,
    atol: float = 1e-12,
) -> PaperStep:
    """One θ-step of the paper's DAE (19) (or its K2 form), in NumPy/SciPy.

    Args:
        system_name: ``"unicycle"`` or ``"rrbar"`` (see :data:`SYSTEMS`).
        ts: the grid ``t_0 = 0 < ... < t_N = T``, ``(N + 1,)``.
        u_samples: the control at the grid nodes, ``(N + 1, m)``; linear in between.
        q0: the initial state ``(n,)``.
        desired_fn: ``y_d``, vectorised: ``(N + 1,) -> (N + 1, r)``.
        task: ``"K1"`` (scalar error (6), α1 of (17)) or ``"K2"`` (vector error, α2).
        gamma: the decay rate of (11), only scales ``direction``.
        weights: the constant diagonal of ``W``, ``(r,)`` (default ones).
        rtol, atol: RK45 tolerances for both the state and the fundamental matrix.
    """
    sysm = SYSTEMS[system_name]
    n, m, r = sysm.state_dim, sysm.control_dim, sysm.output_dim
    ts = np.asarray(ts, dtype=float)
    us = np.asarray(u_samples, dtype=float).reshape(ts.shape[0], m)
    w_out = np.ones(r) if weights is None else np.broadcast_to(np.asarray(weights, float), (r,))
    T = ts[-1]

    def u_at(t):
        return np.array([np.interp(t, ts, us[:, j]) for j in range(m)])

    # (19), first line: the state, forward. Dense output feeds A(t) to the Φ equation.
    fwd = solve_ivp(
        lambda t, q: sysm.field(q, u_at(t)),
        (0.0, T),
        np.asarray(q0, dtype=float),
        method="RK45",
        rtol=rtol,
        atol=atol,
        dense_output=True,
    )
    if not fwd.success:
        raise RuntimeError(f"state integration failed: {fwd.message}")
    qs = fwd.sol(ts).T  # (N + 1, n)

    # (19), second line: dΦ(T, t)/dt = -Φ(T, t) A(t), Φ(T, T) = I, integrated from T to 0.
    def phi_rhs(t, x):
        return -(x.reshape(n, n) @ sysm.A(fwd.sol(t), u_at(t))).ravel()

    bwd = solve_ivp(
        phi_rhs, (T, 0.0), np.eye(n).ravel(), method="RK45", rtol=rtol, atol=atol, t_eval=ts[::-1]
    )
    if not bwd.success:
        raise RuntimeError(f"fundamental-matrix integration failed: {bwd.message}")
    phis = bwd.y.T[::-1].reshape(-1, n, n)  # Φ(T, t_k)

    ys = np.stack([sysm.output(q) for q in qs])
    Cs = np.stack([sysm.C(q) for q in qs])  # (N + 1, r, n)
    Bs = np.stack([sysm.B(q) for q in qs])  # (N + 1, n, m)
    res = w_out * (ys - desired_fn(ts))  # W (y - y_d), (N + 1, r)
    tw = _trapezoid_weights(ts)

    if task == "K1":
        e = np.array([0.5 * np.sum(tw * np.sum((ys - desired_fn(ts)) * res, axis=1))])
        rhs = np.einsum("krn,kr->kn", Cs, res)[:, :, None]  # Cᵀ W (y - y_d), (N+1, n, 1)
    elif task == "K2":
        e = 0.5 * np.einsum("k,kr->r", tw, (ys - desired_fn(ts)) * res)
        # Column i: Cᵀ e_i w_i (y_i - y_d,i), the K2 form of (17).
        rhs = np.einsum("krn,kr->knr", Cs, res)  # (N+1, n, r)
    else:
        raise ValueError(f"task must be 'K1' or 'K2'; got {task!r}")

    # Φᵀ(s, t) = Φ(T, t)ᵀ Φ(T, s)⁻ᵀ: g(s) = Φ(T, s)⁻ᵀ Cᵀ W (y - y_d), then ∫_t^T g ds
    # by a reverse cumulative trapezoid sum, then α(t) = Bᵀ Φ(T, t)ᵀ ∫_t^T g.
    g = np.linalg.solve(np.swapaxes(phis, 1, 2), rhs)  # (N+1, n, s)
    seg = 0.5 * np.diff(ts)[:, None, None] * (g[:-1] + g[1:])
    tail = np.zeros_like(g)
    tail[:-1] = np.cumsum(seg[::-1], axis=0)[::-1]
    alpha = np.einsum("knm,kjn,kjs->kms", Bs, phis, tail)  # (N+1, m, s)

    gram = np.einsum("k,kmi,kmj->ij", tw, alpha, alpha)  # ‖α‖² (K1) or Γ (K2)
    direction = -gamma * np.einsum("kms,s->km", alpha, np.linalg.solve(gram, e))
    return PaperStep(e, alpha, gram, direction, qs)


def paper_alpha(
    system_name: str,
    ts: np.ndarray,
    u_samples: np.ndarray,
    q0: np.ndarray,
    desired_fn: Callable[[np.ndarray], np.ndarray],
    task: str = "K1",
    **options,
) -> tuple[np.ndarray, np.ndarray]:
    """``(e_T, α)`` of the paper's (17)-(18): shapes ``(s,)`` and ``(N + 1, m, s)``.

    See :func:`paper_step` for the arguments; ``options`` go there.
    """
    step = paper_step(system_name, ts, u_samples, q0, desired_fn, task, **options)
    return step.errors, step.alpha
