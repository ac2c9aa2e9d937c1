"""Gauss-Newton and Levenberg-Marquardt on the instantaneous map (paper, (2)-(3)).

The objective is the discrete K1 (6) with its control penalty,
``1/2 ||R(p)||^2 + P(p)`` (see :mod:`trajrep._solver._lq_model`). Each
iteration solves the linearised least-squares problem in the L2 norm of the
control representation (mass matrix ``M``),

    (J_R^T J_R + H_P + mu M) delta = -(J_R^T R + grad P),

either exactly in O(N) by the Riccati recursion (a sampled control with the
RK4 integrator's per-step Jacobians: the linearised problem is a discrete
time-varying LQ problem, one backward and one forward sweep whatever the
conditioning), or matrix-free: ``J_R v`` a ``jax.jvp`` and ``J_R^T w`` a
``jax.vjp`` of the rollout (the linearised system (3)-(4) and its adjoint),
solved by conjugate gradients preconditioned by ``M^{-1}``, the Riesz map of
the L2 geometry (so CG measures residuals in the dual L2 norm, independent of
the grid). ``mu`` is adapted by the gain ratio of the actual to the
predicted decrease (Nielsen's rule), with accept/reject; ``mu = 0``
throughout gives the plain Gauss-Newton step, quadratically convergent on
zero-residual (reproduction) problems.

A stop by a rule that notices no optimum (the damping's limit, the step budget)
is tested for one (:func:`optimality_at_stop`): a point where the objective is
at round-off level or the Gauss-Newton model promises almost nothing more is
reported converged, whatever rule noticed it.
"""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Int

from .._checks import (
    INTEGRATOR,
    check_choice,
    check_fraction,
    check_instance,
    check_int,
    check_nonnegative,
    check_number,
    check_positive,
)
from .._integrate import RK4, AbstractIntegrator
from .._linalg import conjugate_gradient, vdot
from .._problem import Problem
from .._riccati import solve_lq
from .._solution import RUNNING, StopReason
from ._iterate import AbstractIterativeSolver, Report
from ._lq_model import (
    RiccatiModel,
    damping_update,
    model_curvature,
    penalty_quadratic,
    residuals,
    riccati_model,
)


def optimality_at_stop(f: Array, f0: Array, pred: Array, stationary_tol, reason: Array) -> Array:
    """The reason to report for a stall or budget stop at a point with objective ``f``
    (``f0`` at the start) whose Gauss-Newton model promises the decrease ``pred``:
    ``TARGET`` when ``f <= eps f0`` (a residual of ``sqrt(eps)`` of the initial one, eps
    the dtype's: round-off, where no step can lower it), ``STATIONARY`` when ``pred <=
    stationary_tol f`` (first-order optimal, at a nonzero residual), else ``reason``."""
    eps = jnp.finfo(f.dtype).eps
    return jnp.select(
        [f <= eps * f0, jnp.isfinite(pred) & (pred <= stationary_tol * f)],
        [StopReason.TARGET, StopReason.STATIONARY],
        default=reason,
    ).astype(jnp.int32)


def check_scalar_task(solver, problem: Problem) -> None:
    """The solver minimises K1's sum of squares: the task map must be scalar."""
    if not problem.task.is_sum_of_squares:
        raise TypeError(
            f"{type(solver).__name__} minimises the scalar task map K1 (ScalarTaskMap); "
            f"got {type(problem.task).__name__}"
        )


class _GaussNewtonState(eqx.Module):
    f: Array  # the objective at the current control
    f0: Array  # ... and at p0
    mu: Array  # the LM parameter (absolute)
    factor: Array  # its growth factor after a rejection
    scale: Array  # curvature scale of the model along the L2 gradient at p0
    gnorm0: Array  # dual L2 norm of the gradient at p0
    iteration: Int[Array, ""]  # iterations done (accepted plus rejected)
    reason: Int[Array, ""]  # RUNNING until a stop rule fires


class GaussNewton(AbstractIterativeSolver[_GaussNewtonState]):
    """Gauss-Newton / Levenberg-Marquardt on K1 (6), in the L2 control norm.

    The objective is ``e_T`` of a :class:`~trajrep.ScalarTaskMap` including
    its control penalty (``control_penalty``/``rate_penalty``), which makes
    the tracking problem well posed.

    Attributes:
        damping: initial LM parameter ``mu``, relative to the curvature of the
            Gauss-Newton model along the L2 gradient at ``p0`` (a Rayleigh
            quotient, so it is scale-free). ``0`` (the default here) starts
            with plain Gauss-Newton steps; ``mu`` only grows after a rejected
            step and is reset to 0 after a very successful one.
        gtol: converged when the dual L2 norm of the gradient,
            ``||g||_{M^{-1}}``, falls below ``gtol`` times its initial value.
        ftol: converged when an accepted step lowers the objective by less
            than ``ftol`` times its value.
        xtol: converged when an accepted step is shorter than
            ``xtol (||p||_M + xtol)`` in the L2 norm.
        target_atol: converged when the objective falls below it.
        stationary_tol: a stop by ``max_damping`` or by the budget is converged after all
            when the Gauss-Newton model (with the ``riccati_floor`` damping) promises less
            than ``stationary_tol`` times the objective (``STATIONARY``), or the objective is
            below ``eps`` times its initial value (``TARGET``; ``eps`` of the dtype).
        max_steps: iteration budget (accepted plus rejected; the history keeps up to
            max_steps + 1 entries, at most 4096).
        cg_rtol, cg_rtol_min: the inner CG solve stops at the relative
            residual ``clip((||g|| / ||g_0||)^2, cg_rtol_min, cg_rtol)`` (an
            Eisenstat-Walker forcing term: cheap steps while far from the
            optimum, exact ones, for the quadratic rate, near it).
        cg_max_iter: iteration budget of one CG solve.
        accept: minimal gain ratio for accepting a step.
        max_damping: the solve ends as stalled when ``mu`` (relative)
            exceeds it: no step can lower the objective any more (round-off).
        integrator: the rollout of (1) (default :class:`~trajrep.RK4`).
        linear_solver: how each step's linear system is solved. ``"riccati"``:
            exactly, by the O(N) Riccati recursion (sampled controls with the
            RK4 integrator's structured adjoint); ``"cg"``: matrix-free
            conjugate gradients (any control and integrator); ``"auto"``
            (default): Riccati where it applies, else CG.
        riccati_floor: the Riccati steps' damping is at least
            ``riccati_floor * sqrt(e_T / e_T(0))`` (relative, like ``damping``):
            CG regularises a nearly singular ``J^T J`` by stopping early, an
            exact solve needs this floor (it vanishes with a zero residual).
    """

    damping: float = 0.0
    gtol: float = 1e-10
    ftol: float = 1e-13
    xtol: float = 1e-12
    target_atol: float = 0.0
    stationary_tol: float = 1e-10
    max_steps: int = eqx.field(static=True, default=100)
    cg_rtol: float = 1e-2
    cg_rtol_min: float = 1e-12
    cg_max_iter: int = eqx.field(static=True, default=500)
    accept: float = 1e-4
    max_damping: float = 1e12
    integrator: AbstractIntegrator = RK4()
    linear_solver: Literal["auto", "cg", "riccati"] = eqx.field(static=True, default="auto")
    riccati_floor: float = 1e-4

    def __check_init__(self):
        check_nonnegative("damping", self.damping)
        for name in ("gtol", "ftol", "xtol", "target_atol", "stationary_tol", "riccati_floor"):
            check_nonnegative(name, getattr(self, name))
        check_int("max_steps", self.max_steps)
        check_fraction("cg_rtol", self.cg_rtol)
        check_fraction("cg_rtol_min", self.cg_rtol_min)
        check_int("cg_max_iter", self.cg_max_iter)
        check_number("accept", self.accept, low=0.0, high=1.0, low_open=False,
                     expect="a number in [0, 1)")  # fmt: skip
        check_positive("max_damping", self.max_damping)
        check_choice("linear_solver", self.linear_solver, ("auto", "cg", "riccati"))
        check_instance("integrator", self.integrator, AbstractIntegrator, INTEGRATOR)

    def check(self, problem: Problem) -> None:
        check_scalar_task(self, problem)
        self.uses_riccati(problem)

    def uses_riccati(self, problem: Problem) -> bool:
        """Whether steps are solved by the Riccati recursion on ``problem``."""
        applies = self.integrator.has_structured_adjoint and hasattr(
            problem.control, "interval_jacobians"
        )
        if self.linear_solver == "riccati" and not applies:
            raise ValueError(
                "linear_solver='riccati' needs a SampledControl and the RK4 integrator with "
                f"adjoint='auto' or 'structured'; got {type(problem.control).__name__} and "
                f"{self.integrator!r}. Use linear_solver='cg'."
            )
        return applies and self.linear_solver != "cg"

    def riccati_step(self, problem: Problem, model: RiccatiModel, mu: Array | float):
        """The exact LM step from ``model``: ``(delta, predicted decrease)``; ``mu`` absolute."""
        mass = problem.control.mass_diagonal(problem.grid)
        m = model.H.shape[-1]
        H = model.H + (mu * mass)[:, None, None] * jnp.eye(m, dtype=model.H.dtype)
        n = model.F.shape[-1]
        zeros_n = jnp.zeros((model.F.shape[0], n), model.F.dtype)
        dq, delta, _ = solve_lq(
            model.F, model.P, model.Q, zeros_n, model.D, model.R, H, model.O,
            model.grad_penalty, jnp.zeros((n,), model.F.dtype),
        )  # fmt: skip
        Jd = jnp.einsum("kri,ki->kr", model.D, dq)
        quad = vdot(Jd, Jd) + penalty_quadratic(model.H, model.O, delta)
        pred = -(vdot(model.grad, delta) + 0.5 * quad)
        return delta, pred

    def objective(self, problem: Problem, p: Array) -> Array:
        """``1/2 ||R(p)||^2 + penalty(p)``: the K1 error ``e_T`` with its penalty, a scalar."""
        R = residuals(problem, p, self.integrator)
        return 0.5 * vdot(R, R) + problem.task.penalty(p, problem.control, problem.grid)

    def model_decrease(self, problem: Problem, p: Array, damping: Array | float) -> tuple:
        """``(objective, predicted decrease)`` at ``p``: what the Gauss-Newton model promises
        for its step damped by ``damping``, relative to the model's curvature along the L2
        gradient at ``p`` (as ``damping`` is relative at ``p0``). Near an optimum with a
        nonzero residual the decrease is a vanishing fraction of the objective; while the
        linearised problem still reaches a much lower error it is most of it."""
        mass = problem.control.mass_diagonal(problem.grid)[:, None]
        if self.uses_riccati(problem):
            model = riccati_model(problem, self.integrator, p)
            a = model.grad / mass
            curvature = model_curvature(model, a)
        else:
            _, jvp, vjp, g, hess_pen = self._pieces(problem, p)
            a = g / mass
            Ja = jvp(a)
            curvature = vdot(Ja, Ja) + vdot(a, hess_pen(a))
        scale = curvature / vdot(a, mass * a)
        mu = damping * jnp.where(jnp.isfinite(scale) & (scale > 0), scale, 1.0)
        if self.uses_riccati(problem):
            _, pred = self.riccati_step(problem, model, mu)
        else:
            _, pred, _ = self._cg_step(problem, jvp, vjp, g, hess_pen, mu, self.cg_rtol_min)
        return self.objective(problem, p), pred

    def _pieces(self, problem, p):
        """Residual, its linearisation and transpose, the gradient and the penalty Hessian."""
        control, grid = problem.control, problem.grid
        R, jvp = jax.linearize(lambda p_: residuals(problem, p_, self.integrator), p)
        vjp = jax.linear_transpose(jvp, p)
        grad_pen = jax.grad(problem.task.penalty)

        def hess_pen(v):
            return jax.jvp(lambda p_: grad_pen(p_, control, grid), (p,), (v,))[1]

        g = vjp(R)[0] + grad_pen(p, control, grid)
        return R, jvp, vjp, g, hess_pen

    def direction(self, problem: Problem, p: Array, mu: Array | float = 0.0, rtol=None):
        """The LM step at ``p`` by CG: ``(delta, predicted decrease, CG iterations)``.

        ``delta`` solves ``(J_R^T J_R + H_P + mu M) delta = -g`` by
        ``M^{-1}``-preconditioned CG to the relative tolerance ``rtol``
        (default ``cg_rtol``); ``mu`` is absolute here.
        """
        R, jvp, vjp, g, hess_pen = self._pieces(problem, p)
        rtol = self.cg_rtol if rtol is None else rtol
        return self._cg_step(problem, jvp, vjp, g, hess_pen, mu, rtol)

    def _cg_step(self, problem, jvp, vjp, g, hess_pen, mu, rtol):
        mass = problem.control.mass_diagonal(problem.grid)[:, None]

        def normal(v):
            return vjp(jvp(v))[0] + hess_pen(v) + mu * mass * v

        delta, iters = conjugate_gradient(normal, -g, lambda r: r / mass, rtol, self.cg_max_iter)
        Jd = jvp(delta)
        # Decrease predicted by the quadratic model (without mu).
        pred = -(vdot(g, delta) + 0.5 * (vdot(Jd, Jd) + vdot(delta, hess_pen(delta))))
        return delta, pred, iters

    def init(self, problem, p0):
        mass = problem.control.mass_diagonal(problem.grid)[:, None]
        dtype = p0.dtype
        f0 = self.objective(problem, p0)
        # Curvature scale of the model along the L2 gradient alpha = M^{-1} g.
        if self.uses_riccati(problem):
            model0 = riccati_model(problem, self.integrator, p0)
            g0 = model0.grad
            curv0 = model_curvature(model0, g0 / mass)
        else:
            _, jvp0, _, g0, hess0 = self._pieces(problem, p0)
            Ja = jvp0(g0 / mass)
            curv0 = vdot(Ja, Ja) + vdot(g0 / mass, hess0(g0 / mass))
        a0 = g0 / mass
        scale = curv0 / vdot(a0, mass * a0)
        scale = jnp.where(jnp.isfinite(scale) & (scale > 0), scale, 1.0)
        state = _GaussNewtonState(
            f=f0,
            f0=f0,
            mu=jnp.asarray(self.damping, dtype) * scale,
            factor=jnp.asarray(2.0, dtype),
            scale=scale,
            gnorm0=jnp.sqrt(vdot(g0, a0)),
            iteration=jnp.asarray(0, jnp.int32),
            reason=jnp.asarray(RUNNING, jnp.int32),
        )
        # f0, the linearisation, the gradient and the scale's jvp.
        return state, Report(f0, True, 4)

    def step(self, problem, p, state):
        mass = problem.control.mass_diagonal(problem.grid)[:, None]
        f, mu, scale = state.f, state.mu, state.scale
        if self.uses_riccati(problem):
            model = riccati_model(problem, self.integrator, p)
            g = model.grad
            gnorm = jnp.sqrt(vdot(g, g / mass))
            # Exact steps are ill-conditioned where a sample barely moves the output
            # (the last one: alpha(T) = 0); a floor that vanishes with the residual
            # keeps them bounded and the rate quadratic (Yamashita-Fukushima).
            floor = self.riccati_floor * scale * jnp.sqrt(f / state.f0)
            delta, pred = self.riccati_step(problem, model, mu + floor)
            evaluations = 2
        else:
            R, jvp, vjp, g, hess_pen = self._pieces(problem, p)
            gnorm = jnp.sqrt(vdot(g, g / mass))
            # Forcing term ~ ||g||^2 (J_R is nearly rank deficient near a zero residual):
            # inexact steps far away, exact (quadratic) ones near the end.
            rtol = jnp.clip((gnorm / state.gnorm0) ** 2, self.cg_rtol_min, self.cg_rtol)
            delta, pred, iters = self._cg_step(problem, jvp, vjp, g, hess_pen, mu, rtol)
            evaluations = 4 + 2 * iters
        p_new = p + delta
        f_new = self.objective(problem, p_new)
        ratio = (f - f_new) / pred
        # A gradient test at the current p means that no step is needed.
        small_gradient = gnorm <= self.gtol * state.gnorm0
        done = small_gradient | (f <= self.target_atol)
        good = jnp.isfinite(f_new) & (pred > 0) & (ratio > self.accept) & ~done
        mu_next, factor_next = damping_update(good, ratio, mu, state.factor, self.damping, scale)
        p_next = jnp.where(good, p_new, p)
        f_next = jnp.where(good, f_new, f)
        step = jnp.sqrt(vdot(delta, mass * delta))
        size = jnp.sqrt(vdot(p, mass * p))
        reason = jnp.select(
            [
                (f <= self.target_atol) | (f_next <= self.target_atol),
                small_gradient,
                good & (f - f_new <= self.ftol * f),
                good & (step <= self.xtol * (size + self.xtol)),
                ~jnp.isfinite(gnorm),
                mu_next > self.max_damping * scale,
            ],
            [
                StopReason.TARGET,
                StopReason.GRADIENT,
                StopReason.DECREASE,
                StopReason.STEP,
                StopReason.NONFINITE,
                StopReason.DAMPING,
            ],
            default=RUNNING,
        ).astype(jnp.int32)
        # A stall, or the budget's last iteration: is p_next an optimum after all?
        iteration = state.iteration + 1
        ending = (reason == StopReason.DAMPING) | (
            (reason == RUNNING) & (iteration >= self.max_steps)
        )

        def optimal():
            floor = self.riccati_floor * jnp.sqrt(f_next / state.f0)
            _, pred_next = self.model_decrease(problem, p_next, floor)
            return optimality_at_stop(f_next, state.f0, pred_next, self.stationary_tol, reason)

        reason = jax.lax.cond(ending, optimal, lambda: reason)
        evaluations = evaluations + jnp.where(ending, 3, 0)
        state = _GaussNewtonState(
            f_next, state.f0, mu_next, factor_next, scale, state.gnorm0, iteration, reason
        )
        return p_next, state, Report(f_next, good, evaluations)

    def terminate(self, problem, p, state):
        return state.reason != RUNNING, state.reason


class LevenbergMarquardt(GaussNewton):
    """:class:`GaussNewton` with Levenberg-Marquardt damping from the start.

    Attributes:
        damping: initial ``mu`` relative to the model's curvature along the
            L2 gradient (default ``1e-3``); adapted by the gain ratio.
    """

    damping: float = 1e-3
