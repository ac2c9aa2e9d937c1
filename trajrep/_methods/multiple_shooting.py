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
solution is reported from a rollout.
"""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array

from .._base import AbstractSolver
from .._control import SampledControl
from .._integrate import RK4, _rk4_step
from .._problem import Problem
from .._riccati import solve_lq
from .._solution import Solution, Status
from .._task import ScalarTaskMap
from ._loop import RUNNING as _RUNNING
from ._loop import damping_update, iteration_status, loop_solution
from ._loop import vdot as _vdot
from .gauss_newton import model_curvature, penalty_blocks, riccati_model


class MultipleShooting(AbstractSolver):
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
        max_damping: ends as saturated when the relative damping exceeds it.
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
            Measured on the paper's Simulation 1 with rho = 1e-4 (N = 1000):
            28 iterations against 52 for ``"exact"``.
    """

    damping: float = 1e-3
    ftol: float = 1e-13
    xtol: float = 1e-12
    ctol: float = 1e-10
    max_steps: int = eqx.field(static=True, default=100)
    accept: float = 1e-4
    max_damping: float = 1e12
    filter_margin: float = 1e-5
    hessian: Literal["gauss-newton", "exact", "auto"] = eqx.field(static=True, default="auto")
    prefer_feasible: bool = eqx.field(static=True, default=True)
    integrator: RK4 = RK4()

    def _check(self, problem):
        if not isinstance(problem.task, ScalarTaskMap):
            raise TypeError(
                f"{type(self).__name__} minimises the scalar task map K1 (ScalarTaskMap); "
                f"got {type(problem.task).__name__}"
            )
        if not isinstance(problem.control, SampledControl):
            raise TypeError(
                f"{type(self).__name__} needs a SampledControl (its states live on the "
                f"sample grid); got {type(problem.control).__name__}"
            )
        if not (isinstance(self.integrator, RK4) and self.integrator.adjoint == "structured"):
            raise TypeError(f"{type(self).__name__} needs RK4(adjoint='structured')")

    def _stage(self, problem, U):
        nodes, mids = problem.control.stage_values(U, problem.grid)
        return jnp.stack([nodes[:-1], mids, nodes[1:]], axis=1)

    def defects(self, problem: Problem, S: Array, U: Array) -> Array:
        """``d_k = phi(s_k, a_k) - s_{k+1}``, shape ``(N, n)``."""
        step = jax.tree_util.Partial(_rk4_step, problem.system, problem.grid.step)
        return jax.vmap(step)(S[:-1], self._stage(problem, U)) - S[1:]

    def _residuals(self, problem, S):
        task, grid = problem.task, problem.grid
        ys = jax.vmap(problem.system.output)(S)
        w = jax.vmap(lambda t: task.weight(t, ys.shape[-1]))(grid.ts)
        sw = jnp.sqrt(grid.trapezoid_weights[:, None] * w)
        return sw, sw * jax.vmap(task.residual)(grid.ts, ys)

    def objective(self, problem: Problem, S: Array, U: Array) -> Array:
        """``1/2 sum |R_k(s_k)|^2 + P(u)``; the single-shooting K1 where the defects vanish."""
        _, R = self._residuals(problem, S)
        return 0.5 * _vdot(R, R) + problem.task.penalty(U, problem.control, problem.grid)

    def run(self, problem: Problem, p0: Array) -> Solution:
        self._check(problem)
        grid, control = problem.grid, problem.control
        dtype = p0.dtype
        mass = control.mass_diagonal(grid)
        m = p0.shape[1]
        S0 = self.integrator.rollout(problem, p0)
        f0 = self.objective(problem, S0, p0)
        # Damping scale: the single-shooting GN model's curvature along the L2 gradient.
        model0 = riccati_model(problem, self.integrator, p0)
        a0 = model0.grad / mass[:, None]
        scale = model_curvature(problem, model0, a0) / _vdot(a0, mass[:, None] * a0)
        scale = jnp.where(jnp.isfinite(scale) & (scale > 0), scale, 1.0)

        def model(S, U):
            a = self._stage(problem, U)
            Fq, Fa = self.integrator.step_jacobians(problem, S, a)
            sw, R = self._residuals(problem, S)
            D = sw[:, :, None] * jax.vmap(jax.jacfwd(problem.system.output))(S)
            H, O = penalty_blocks(problem, U)
            g_pen = jax.grad(problem.task.penalty)(U, control, grid)
            P = Fa[:, :, 0] + 0.5 * Fa[:, :, 1]
            Q = Fa[:, :, 2] + 0.5 * Fa[:, :, 1]
            return Fq, P, Q, D, R, H, O, g_pen

        step = jax.tree_util.Partial(_rk4_step, problem.system, grid.step)
        n = S0.shape[1]

        def weighted_step(x, lk):
            # lam_{k+1} . phi(s_k, a_k) over x = (s_k, u_k, u_{k+1}), with the stage
            # controls of linear interpolation: the Hessian comes out in the
            # variables of the Riccati recursion, (n + 2m)^2 entries per step.
            s_, u0, u1 = x[:n], x[n : n + m], x[n + m :]
            return _vdot(lk, step(s_, jnp.stack([u0, 0.5 * (u0 + u1), u1])))

        def curvature(S, U, lam, R):
            """Second-order terms of the Lagrangian, ``(N+1, n+2m, n+2m)``."""
            X = jnp.concatenate([S[:-1], U[:-1], U[1:]], axis=1)
            Hstep = jax.vmap(jax.hessian(weighted_step))(X, lam)
            sw, _ = self._residuals(problem, S)

            def weighted_residual(s, t, swk, rk):
                return _vdot(rk, swk * problem.task.residual(t, problem.system.output(s)))

            Hout = jax.vmap(jax.hessian(weighted_residual))(S, grid.ts, sw, R)
            Hstep = jnp.concatenate([Hstep, jnp.zeros_like(Hstep[:1])], axis=0)
            return Hstep.at[:, :n, :n].add(Hout)

        gam = self.filter_margin
        H_hist = self.max_steps + 1
        hist_t = jnp.full((H_hist,), jnp.inf, dtype).at[0].set(0.0)
        hist_e = jnp.full((H_hist, 1), jnp.inf, dtype).at[0, 0].set(f0)
        # Filter entries (theta_j, f_j); +inf entries are inert. Entry 0 bounds theta.
        theta_max = 1e2 * (1.0 + jnp.sum(jnp.abs(S0)))
        filt_t = jnp.full((H_hist,), jnp.inf, dtype).at[0].set(theta_max)
        filt_f = jnp.full((H_hist,), jnp.inf, dtype).at[0].set(-jnp.inf)
        status0 = jnp.where(jnp.isfinite(f0), _RUNNING, Status.DIVERGED).astype(jnp.int32)
        zero = jnp.asarray(0, jnp.int32)
        init = (
            S0,
            p0,
            jnp.zeros_like(S0[1:]),  # multipliers of the defects
            jnp.asarray(False),  # Newton (exact Hessian) steps: from the second on
            jnp.asarray(jnp.inf, dtype),  # length of the last accepted step
            f0,
            jnp.zeros_like(S0[1:]),  # defects
            jnp.asarray(self.damping, dtype) * scale,
            jnp.asarray(2.0, dtype),
            zero,
            zero,
            jnp.asarray(3, jnp.int32),
            hist_t,
            hist_e,
            filt_t,
            filt_f,
            status0,
        )

        def cond(c):
            return c[-1] == _RUNNING

        def body(c):
            S, U, lam, newton, last, f, d, mu, fac, k, acc, evals = c[:12]
            hist_t, hist_e, filt_t, filt_f = c[12:16]
            Fq, P, Q, D, R, H, O, g_pen = model(S, U)
            Hd = H + (mu * mass)[:, None, None] * jnp.eye(m, dtype=dtype)
            e0 = jnp.zeros_like(S[0])

            def newton_step(curv):
                dS, dU, lam_new = solve_lq(Fq, P, Q, d, D, R, Hd, O, g_pen, e0, curv)
                Jd = jnp.einsum("kri,ki->kr", D, dS)
                quad = _vdot(dU, jnp.einsum("kij,kj->ki", H, dU)) + _vdot(Jd, Jd)
                quad = quad + 2.0 * _vdot(dU[:-1], jnp.einsum("kij,kj->ki", O, dU[1:]))
                if curv is not None:
                    nxt = jnp.concatenate([dU[1:], jnp.zeros_like(dU[:1])])
                    w = jnp.concatenate([dS, dU, nxt], axis=1)
                    quad = quad + jnp.einsum("ki,kij,kj->", w, curv, w)
                pred = -(_vdot(R, Jd) + _vdot(g_pen, dU) + 0.5 * quad)
                return dS, dU, lam_new, pred

            def gauss_newton_step():
                return newton_step(None)

            if self.hessian != "gauss-newton":
                # The exact model needs multipliers (none before the first step) and
                # may be non-convex far from a solution: then the Gauss-Newton step.
                def exact_step():
                    out = newton_step(curvature(S, U, lam, R))
                    ok = jnp.all(jnp.isfinite(out[1])) & (out[3] > 0)
                    return jax.lax.cond(ok, lambda: out, gauss_newton_step)

                dS, dU, lam_new, pred = jax.lax.cond(newton, exact_step, gauss_newton_step)
            else:
                dS, dU, lam_new, pred = gauss_newton_step()
            U_new = U + dU
            theta = jnp.sum(jnp.abs(d))
            # f-type step: the model promises a decrease large against the infeasibility.
            f_type = (pred > 0) & (pred >= theta)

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
            mu_next, fac_next = damping_update(good, ratio, mu, fac, self.damping, scale)
            # An accepted h-type step enters the current point into the filter.
            grow = good & ~f_type
            filt_t = jnp.where(grow, filt_t.at[k + 1].set(theta), filt_t)
            filt_f = jnp.where(grow, filt_f.at[k + 1].set(f), filt_f)
            S_next = jnp.where(good, S_new, S)
            lam_next = jnp.where(good, lam_new, lam)
            U_next = jnp.where(good, U_new, U)
            f_next = jnp.where(good, f_new, f)
            d_next = jnp.where(good, d_new, d)
            acc_next = acc + good.astype(jnp.int32)
            k_next = k + 1
            hist_t = jnp.where(good, hist_t.at[acc_next].set(k_next.astype(dtype)), hist_t)
            hist_e = jnp.where(good, hist_e.at[acc_next, 0].set(f_new), hist_e)
            feasible = jnp.max(jnp.abs(d_next)) <= self.ctol * (1.0 + jnp.max(jnp.abs(S_next)))
            step = jnp.sqrt(_vdot(dU, mass[:, None] * dU) + _vdot(dS, dS))
            size = jnp.sqrt(_vdot(U, mass[:, None] * U) + _vdot(S, S))
            small = (jnp.abs(f - f_new) <= self.ftol * f) | (step <= self.xtol * (size + self.xtol))
            converged = good & small & feasible
            status = iteration_status(
                converged,
                jnp.isfinite(f_next),
                mu_next > self.max_damping * scale,
                k_next >= self.max_steps,
            )
            # "auto": Gauss-Newton while it contracts fast, Newton once it slows down.
            newton_next = jnp.asarray(self.hessian == "exact")
            if self.hessian == "auto":
                newton_next = newton | (good & (step > 0.2 * last))
            last_next = jnp.where(good, step, last)
            return (
                S_next,
                U_next,
                lam_next,
                newton_next,
                last_next,
                f_next,
                d_next,
                mu_next,
                fac_next,
                k_next,
                acc_next,
                evals + 2,
                hist_t,
                hist_e,
                filt_t,
                filt_f,
                status,
            )

        out = jax.lax.while_loop(cond, body, init)
        U, k, acc, evals, hist_t, hist_e, status = (out[i] for i in (1, 9, 10, 11, 12, 13, 16))
        return loop_solution(
            problem,
            self.integrator,
            U,
            value0=f0,
            iterations=k,
            accepted=acc,
            evaluations=evals,
            history_iterations=hist_t,
            history_values=hist_e,
            status=status,
        )
