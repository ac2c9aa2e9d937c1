"""Multiple shooting: Gauss-Newton on the lifted problem, each step by the O(N) Riccati recursion.

Single shooting (the paper's setting, and :class:`~trajrep.GaussNewton`)
optimises the control alone, the states following from a rollout; the
nonlinearity of the rollout compounds along the horizon. Multiple shooting
lifts the states at every grid node to variables ``s_k`` and imposes the
rollout as constraints, the defects

    d_k = phi(s_k, a_k) - s_{k+1} = 0,    s_0 = q_0,

(``phi`` the RK4 step of (1), ``a_k`` the step's stage controls). The
objective is the discrete K1 (6) with its control penalty,
``1/2 sum_k |R_k(s_k)|^2 + P(u)``. Each iteration linearises the steps at
the current ``(s, u)``, all intervals at once (no rollout), and solves the
Gauss-Newton model subject to the linearised defects exactly by the Riccati
recursion of :func:`trajrep._riccati.solve_lq`, whose defect terms make the
lifted step O(N) as well.

Steps are accepted by a filter (Fletcher and Leyffer; the variant of Wächter
and Biegler's IPOPT line search): a trial point is taken if it lowers either
the objective or the infeasibility ``theta = sum_k ||d_k||_1`` enough
against every point in the filter, with an Armijo test on the objective when
the model predicts a decrease large against ``theta``. An l1 merit function
would reject the full Gauss-Newton steps here: after the first step the
defects' first-order cost ``lam . d`` is as large as the objective's fall,
though the undamped iteration converges. Rejected steps raise the
Levenberg-Marquardt damping instead of backtracking. At convergence the
defects vanish and the control is that of the single-shooting problem; its
solution is reported from a rollout (by the driver, :func:`~trajrep._solver._iterate.iterate`).
A stall or the budget's end is tested there as Gauss-Newton's is
(:func:`~trajrep._solver.gauss_newton.optimality_at_stop`): at an optimum of the
single-shooting problem the solve is converged, whatever rule noticed it.
"""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Int

from .._checks import (
    check_choice,
    check_fraction,
    check_instance,
    check_int,
    check_nonnegative,
    check_number,
    check_positive,
)
from .._integrate import RK4
from .._linalg import vdot
from .._problem import Problem
from .._riccati import solve_lq
from .._solution import RUNNING, StopReason
from ._iterate import AbstractIterativeSolver, Report
from ._lq_model import (
    damping_update,
    lagrangian_curvature,
    model_curvature,
    output_jacobians,
    penalty_blocks,
    residual_weights,
    riccati_model,
)
from .gauss_newton import GaussNewton, check_scalar_task, optimality_at_stop


def check_shooting_problem(solver, problem: Problem) -> None:
    """What a lifted (multiple-shooting) solver needs: K1, a control whose steps depend on
    their interval's two samples (its states live on the sample grid), the RK4 step
    Jacobians."""
    check_scalar_task(solver, problem)
    if not hasattr(problem.control, "interval_jacobians"):
        raise TypeError(
            f"{type(solver).__name__} needs a SampledControl (its states live on the "
            f"sample grid); got {type(problem.control).__name__}"
        )
    if not solver.integrator.has_structured_adjoint:
        raise TypeError(
            f"{type(solver).__name__} needs RK4 with adjoint='auto' or 'structured'; "
            f"got {solver.integrator!r}"
        )


class _ShootingState(eqx.Module):
    S: Array  # shooting states (N + 1, n)
    lam: Array  # multipliers of the defects (N, n)
    d: Array  # defects at (S, U)
    f: Array  # objective at (S, U)
    f0: Array  # ... at the start
    newton: Bool[Array, ""]  # take exact-Hessian (SQP) steps
    last: Array  # length of the last accepted step
    mu: Array  # LM parameter (absolute)
    factor: Array  # its growth factor after a rejection
    scale: Array  # curvature scale at p0
    filter_theta: Array  # filter entries (theta_j, f_j); +inf entries are inert
    filter_f: Array
    iteration: Int[Array, ""]
    reason: Int[Array, ""]


class MultipleShooting(AbstractIterativeSolver[_ShootingState]):
    """Lifted (multiple-shooting) Gauss-Newton / LM on K1 with a sampled control.

    Attributes:
        damping: initial LM parameter, relative to the curvature of the
            single-shooting Gauss-Newton model along the L2 gradient at ``p0``;
            lowered after accepted steps, raised after rejected ones. ``0``
            starts with full Gauss-Newton steps.
        ftol: converged when an accepted step changes the objective by less than
            ``ftol`` times its value and the defects are below ``ctol``.
        xtol: converged when an accepted step is shorter than ``xtol`` (relative,
            L2 norm of the control plus the Euclidean norm of the states) and
            the defects are below ``ctol``.
        ctol: tolerance on the largest defect, relative to ``1 + max |s|``.
        max_steps: iteration budget (accepted plus rejected).
        accept: minimal gain ratio for accepting a step.
        max_damping: ends as stalled when the relative damping exceeds it (unless the
            rollout of the control is optimal: see ``stationary_tol``).
        stationary_tol: a stop by ``max_damping`` or by the budget is converged after all
            when, at the rollout of the control, the single-shooting Gauss-Newton model
            promises less than ``stationary_tol`` times the objective (``STATIONARY``), or
            the objective is below ``eps`` times its initial value (``TARGET``).
        filter_margin: the filter's margins ``gamma`` on ``theta`` and the
            objective, and the Armijo fraction.
        integrator: the RK4 integrator whose step defines the defects.
        hessian: ``"exact"``: the Hessian of the Lagrangian, with the second
            derivatives of the RK4 steps weighted by the multipliers of the
            previous iteration and of the outputs weighted by the residuals (an
            SQP/Newton step, quadratically convergent, ~4x the cost of a
            Gauss-Newton iteration here); ``"gauss-newton"``: without those
            terms (linearly convergent when the optimal residual is not zero);
            ``"auto"`` (default): Gauss-Newton while accepted steps shrink by
            more than 5x per iteration, exact from the first one that does not.
        prefer_feasible: when both the lifted trial point and its rollout pass
            the filter, take the rollout (the feasible one).
    """

    damping: float = 1e-3
    ftol: float = 1e-13
    xtol: float = 1e-12
    ctol: float = 1e-10
    max_steps: int = eqx.field(static=True, default=100)
    accept: float = 1e-4
    max_damping: float = 1e12
    stationary_tol: float = 1e-10
    filter_margin: float = 1e-5
    hessian: Literal["gauss-newton", "exact", "auto"] = eqx.field(static=True, default="auto")
    prefer_feasible: bool = eqx.field(static=True, default=True)
    integrator: RK4 = RK4()

    def __check_init__(self):
        check_nonnegative("damping", self.damping)
        for name in ("ftol", "xtol", "stationary_tol"):
            check_nonnegative(name, getattr(self, name))
        check_positive("ctol", self.ctol)
        check_int("max_steps", self.max_steps)
        check_number("accept", self.accept, low=0.0, high=1.0, low_open=False,
                     expect="a number in [0, 1)")  # fmt: skip
        check_positive("max_damping", self.max_damping)
        check_fraction("filter_margin", self.filter_margin)
        check_choice("hessian", self.hessian, ("gauss-newton", "exact", "auto"))
        check_instance("integrator", self.integrator, RK4, "trajrep.RK4")

    def check(self, problem: Problem) -> None:
        check_shooting_problem(self, problem)

    def defects(self, problem: Problem, S: Array, U: Array) -> Array:
        """``d_k = phi(s_k, a_k) - s_{k+1}``, shape ``(N, n)``."""
        step = self.integrator.step_function(problem)
        a = problem.control.stage_controls(U, problem.grid)
        return jax.vmap(step)(S[:-1], a) - S[1:]

    def objective(self, problem: Problem, S: Array, U: Array) -> Array:
        """``1/2 sum |R_k(s_k)|^2 + P(u)``; the single-shooting K1 where the defects vanish."""
        _, R = residual_weights(problem, S)
        return 0.5 * vdot(R, R) + problem.task.penalty(U, problem.control, problem.grid)

    def _model(self, problem, S, U):
        """The Gauss-Newton model at the lifted point: steps, residuals, penalty."""
        Fq, P, Q = self.integrator.sample_jacobians(problem, S, U)
        sw, R = residual_weights(problem, S)
        D = output_jacobians(problem, S, sw)
        H, O = penalty_blocks(problem, U)
        g_pen = jax.grad(problem.task.penalty)(U, problem.control, problem.grid)
        return Fq, P, Q, D, R, H, O, g_pen

    def _curvature(self, problem, S, U, lam, R):
        """Second-order terms of the Lagrangian, ``(N+1, n+2m, n+2m)``."""
        return lagrangian_curvature(problem, self.integrator, S, U, lam, R)

    def init(self, problem, p0):
        dtype = p0.dtype
        mass = problem.control.mass_diagonal(problem.grid)
        S0 = self.integrator.rollout(problem, p0)
        f0 = self.objective(problem, S0, p0)
        # Damping scale: the single-shooting GN model's curvature along the L2 gradient.
        model0 = riccati_model(problem, self.integrator, p0)
        a0 = model0.grad / mass[:, None]
        scale = model_curvature(model0, a0) / vdot(a0, mass[:, None] * a0)
        scale = jnp.where(jnp.isfinite(scale) & (scale > 0), scale, 1.0)
        size = min(self.max_steps + 1, _FILTER_SIZE)
        # Entry 0 bounds theta.
        theta_max = 1e2 * (1.0 + jnp.sum(jnp.abs(S0)))
        state = _ShootingState(
            S=S0,
            lam=jnp.zeros_like(S0[1:]),
            d=jnp.zeros_like(S0[1:]),
            f=f0,
            f0=f0,
            newton=jnp.asarray(False),  # exact (Newton) steps: from the second on
            last=jnp.asarray(jnp.inf, dtype),
            mu=jnp.asarray(self.damping, dtype) * scale,
            factor=jnp.asarray(2.0, dtype),
            scale=scale,
            filter_theta=jnp.full((size,), jnp.inf, dtype).at[0].set(theta_max),
            filter_f=jnp.full((size,), jnp.inf, dtype).at[0].set(-jnp.inf),
            iteration=jnp.asarray(0, jnp.int32),
            reason=jnp.asarray(RUNNING, jnp.int32),
        )
        return state, Report(f0, True, 2)

    def step(self, problem, U, state):
        dtype = U.dtype
        m = U.shape[1]
        mass = problem.control.mass_diagonal(problem.grid)
        S, lam, f, d, mu = state.S, state.lam, state.f, state.d, state.mu
        filt_t, filt_f, k = state.filter_theta, state.filter_f, state.iteration
        Fq, P, Q, D, R, H, O, g_pen = self._model(problem, S, U)
        Hd = H + (mu * mass)[:, None, None] * jnp.eye(m, dtype=dtype)
        e0 = jnp.zeros_like(S[0])

        def newton_step(curv):
            dS, dU, lam_new = solve_lq(Fq, P, Q, d, D, R, Hd, O, g_pen, e0, curv)
            Jd = jnp.einsum("kri,ki->kr", D, dS)
            quad = vdot(dU, jnp.einsum("kij,kj->ki", H, dU)) + vdot(Jd, Jd)
            quad = quad + 2.0 * vdot(dU[:-1], jnp.einsum("kij,kj->ki", O, dU[1:]))
            if curv is not None:
                nxt = jnp.concatenate([dU[1:], jnp.zeros_like(dU[:1])])
                w = jnp.concatenate([dS, dU, nxt], axis=1)
                quad = quad + jnp.einsum("ki,kij,kj->", w, curv, w)
            pred = -(vdot(R, Jd) + vdot(g_pen, dU) + 0.5 * quad)
            return dS, dU, lam_new, pred

        def gauss_newton_step():
            return newton_step(None)

        if self.hessian != "gauss-newton":
            # The exact model needs multipliers (none before the first step) and
            # may be non-convex far from a solution: then the Gauss-Newton step.
            def exact_step():
                out = newton_step(self._curvature(problem, S, U, lam, R))
                ok = jnp.all(jnp.isfinite(out[1])) & (out[3] > 0)
                return jax.lax.cond(ok, lambda: out, gauss_newton_step)

            dS, dU, lam_new, pred = jax.lax.cond(state.newton, exact_step, gauss_newton_step)
        else:
            dS, dU, lam_new, pred = gauss_newton_step()
        U_new = U + dU
        theta = jnp.sum(jnp.abs(d))
        # f-type step: the model promises a decrease large against the infeasibility.
        f_type = (pred > 0) & (pred >= theta)
        gam = self.filter_margin

        def trial(S_t):
            f_t = self.objective(problem, S_t, U_new)
            d_t = self.defects(problem, S_t, U_new)
            theta_t = jnp.sum(jnp.abs(d_t))
            finite = jnp.isfinite(f_t) & jnp.isfinite(theta_t)
            below = (theta_t <= (1 - gam) * filt_t) | (f_t <= filt_f - gam * filt_t)
            armijo = f_t <= f - gam * pred
            versus_current = (theta_t <= (1 - gam) * theta) | (f_t <= f - gam * theta)
            ok = finite & jnp.all(below) & jnp.where(f_type, armijo, versus_current)
            return ok, S_t, f_t, d_t

        # The lifted trial point, and its feasible projection (the rollout of U_new).
        ok_l, S_l, f_l, d_l = trial(S + dS)
        ok_r, S_r, f_r, d_r = trial(self.integrator.rollout(problem, U_new))
        use_r = ok_r & (~ok_l | self.prefer_feasible)
        good = ok_l | ok_r
        S_new = jnp.where(use_r, S_r, S_l)
        f_new = jnp.where(use_r, f_r, f_l)
        d_new = jnp.where(use_r, d_r, d_l)
        ratio = jnp.where(f_type, (f - f_new) / jnp.where(pred > 0, pred, 1.0), 1.0)
        mu_next, factor_next = damping_update(
            good, ratio, mu, state.factor, self.damping, state.scale
        )
        # An accepted h-type step enters the current point into the filter.
        grow = good & ~f_type
        # Entry k + 1; past the filter's size the oldest entries are reused in turn.
        slot = 1 + k % (filt_t.shape[0] - 1)
        filt_t = jnp.where(grow, filt_t.at[slot].set(theta), filt_t)
        filt_f = jnp.where(grow, filt_f.at[slot].set(f), filt_f)
        S_next = jnp.where(good, S_new, S)
        U_next = jnp.where(good, U_new, U)
        f_next = jnp.where(good, f_new, f)
        d_next = jnp.where(good, d_new, d)
        feasible = jnp.max(jnp.abs(d_next)) <= self.ctol * (1.0 + jnp.max(jnp.abs(S_next)))
        step = jnp.sqrt(vdot(dU, mass[:, None] * dU) + vdot(dS, dS))
        size = jnp.sqrt(vdot(U, mass[:, None] * U) + vdot(S, S))
        converged = good & feasible
        reason = jnp.select(
            [
                converged & (jnp.abs(f - f_new) <= self.ftol * f),
                converged & (step <= self.xtol * (size + self.xtol)),
                ~jnp.isfinite(f_next),
                mu_next > self.max_damping * state.scale,
            ],
            [StopReason.DECREASE, StopReason.STEP, StopReason.NONFINITE, StopReason.DAMPING],
            default=RUNNING,
        ).astype(jnp.int32)
        # A stall, or the budget's last iteration: is the control an optimum after all?
        ending = (reason == StopReason.DAMPING) | ((reason == RUNNING) & (k + 1 >= self.max_steps))

        def optimal():
            single = GaussNewton(integrator=self.integrator)
            floor = single.riccati_floor * jnp.sqrt(f_next / state.f0)
            f_ss, pred = single.model_decrease(problem, U_next, floor)
            return optimality_at_stop(f_ss, state.f0, pred, self.stationary_tol, reason)

        reason = jax.lax.cond(ending, optimal, lambda: reason)
        # "auto": Gauss-Newton while it contracts fast, Newton once it slows down.
        newton_next = jnp.asarray(self.hessian == "exact")
        if self.hessian == "auto":
            newton_next = state.newton | (good & (step > 0.2 * state.last))
        state = _ShootingState(
            S=S_next,
            lam=jnp.where(good, lam_new, lam),
            d=d_next,
            f=f_next,
            f0=state.f0,
            newton=newton_next,
            last=jnp.where(good, step, state.last),
            mu=mu_next,
            factor=factor_next,
            scale=state.scale,
            filter_theta=filt_t,
            filter_f=filt_f,
            iteration=k + 1,
            reason=reason,
        )
        return U_next, state, Report(f_next, good, 2 + jnp.where(ending, 3, 0))

    def terminate(self, problem, p, state):
        return state.reason != RUNNING, state.reason


_FILTER_SIZE = 1024
"""The filter's entries at most (a budget beyond them reuses the oldest): memory that does
not grow with ``max_steps``."""
