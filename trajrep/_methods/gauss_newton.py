"""Gauss-Newton and Levenberg-Marquardt on the instantaneous map (paper, (2)-(3)).

The discrete K1 (6) is a sum of squares: with the trapezoid weights ``w_k``
and ``W = diag(w_1..w_r)``,

    e_T(p) = 1/2 ||R(p)||^2 + P(p),   R_k(p) = sqrt(w_k W(t_k)) (y(t_k) - y_d(t_k)),

where ``y(t_k)`` comes from the RK4 rollout of (1) under the control ``p``
(the instantaneous map (2), sampled) and ``P`` is the task map's quadratic
control penalty ``(rho/2) p^T M p + (rho'/2) ||u'||^2``. Each iteration solves
the linearised least-squares problem in the L2 norm of the control
representation (mass matrix ``M``),

    (J_R^T J_R + H_P + mu M) delta = -(J_R^T R + grad P),

matrix-free: ``J_R v`` is a ``jax.jvp`` and ``J_R^T w`` a ``jax.vjp`` of the
rollout (the linearised system (3)-(4) and its adjoint), and the system is
solved by conjugate gradients preconditioned by ``M^{-1}``, the Riesz map of
the L2 geometry (so CG measures residuals in the dual L2 norm, independent of
the grid). Or exactly, in O(N): for a sampled control and the RK4 rollout
the linearised problem is a discrete time-varying LQ problem, solved by a
Riccati recursion (:func:`trajrep._riccati.solve_lq`), one backward and one
forward sweep per iteration, whatever the conditioning. ``mu`` is adapted
by the gain ratio of the actual to the predicted decrease (Nielsen's rule),
with accept/reject; ``mu = 0`` throughout gives the plain Gauss-Newton step,
quadratically convergent on zero-residual (reproduction) problems.
"""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array

from .._base import AbstractSolver
from .._control import SampledControl
from .._integrate import RK4, AbstractIntegrator, stage_gradients
from .._problem import Problem
from .._riccati import linear_response, solve_lq
from .._solution import Solution, Status
from .._task import ScalarTaskMap
from ._loop import RUNNING as _RUNNING
from ._loop import damping_update, iteration_status, loop_solution
from ._loop import vdot as _vdot


def residuals(problem: Problem, p: Array, integrator: AbstractIntegrator | None = None) -> Array:
    """``R(p)``, shape ``(N + 1, r)``: ``e_T = 1/2 ||R||^2 + penalty`` for K1 (6)."""
    integrator = RK4() if integrator is None else integrator
    grid, task = problem.grid, problem.task
    ys = jax.vmap(problem.system.output)(integrator.rollout(problem, p))
    r = ys.shape[-1]
    w = jax.vmap(lambda t: task.weight(t, r))(grid.ts)
    res = jax.vmap(task.residual)(grid.ts, ys)
    return jnp.sqrt(grid.trapezoid_weights[:, None] * w) * res


class RiccatiModel(eqx.Module):
    """The Gauss-Newton model at ``p`` in the form :func:`solve_lq` takes (sampled control).

    Attributes:
        F, P, Q: the linearised RK4 step ``dq_{k+1} = F dq_k + P du_k + Q du_{k+1}``.
        D, R: the residual model ``R_k + D_k dq_k`` (``D = sqrt(w W) C``).
        H, O: diagonal and off-diagonal ``m x m`` blocks of the penalty Hessian.
        grad_penalty: the penalty's gradient, shaped like ``p``.
        grad: the objective's gradient ``J_R^T R + grad P``, shaped like ``p``.
    """

    F: Array
    P: Array
    Q: Array
    D: Array
    R: Array
    H: Array
    O: Array
    grad_penalty: Array
    grad: Array


def model_curvature(problem: Problem, model: RiccatiModel, v: Array) -> Array:
    """``v^T (J_R^T J_R + H_P) v``: the Gauss-Newton model's curvature along ``v``."""
    Jv = jnp.einsum("kri,ki->kr", model.D, linear_response(model.F, model.P, model.Q, v))
    quad = _vdot(v, jnp.einsum("kij,kj->ki", model.H, v))
    quad = quad + 2.0 * _vdot(v[:-1], jnp.einsum("kij,kj->ki", model.O, v[1:]))
    return _vdot(Jv, Jv) + quad


def penalty_blocks(problem: Problem, p: Array) -> tuple[Array, Array]:
    """Blocks ``H_kk`` ``(N+1, m, m)`` and ``H_{k,k+1}`` ``(N, m, m)`` of the penalty Hessian.

    The penalty of a sampled control couples neighbouring samples at most, so
    ``3m`` Hessian-vector products with probes on every third sample recover
    the block-tridiagonal Hessian exactly.
    """
    control, grid = problem.control, problem.grid
    K, m = p.shape
    grad_pen = jax.grad(problem.task.penalty)

    def hvp(v):
        return jax.jvp(lambda p_: grad_pen(p_, control, grid), (p,), (v,))[1]

    k = jnp.arange(K)
    probes = jnp.stack(
        [
            jnp.zeros_like(p).at[:, j].set((k % 3 == c).astype(p.dtype))
            for c in range(3)
            for j in range(m)
        ]
    )  # (3m, K, m), probe (c, j) = e_j on the samples k = c (mod 3)
    Hv = jax.vmap(hvp)(probes).reshape(3, m, K, m)
    colour = k % 3
    # H_kk[:, j] = (H e_j^(k))_k ; H_{k,k+1}[j, :] = (H e_j^(k))_{k+1}.
    diag = jnp.moveaxis(Hv[colour, :, k, :], 1, 2)  # (K, m, m): [k, i, j]
    off = Hv[colour[:-1], :, k[1:], :]  # (K-1, m, m): [k, j, i]
    return diag, off


def riccati_model(problem: Problem, integrator: RK4, p: Array) -> RiccatiModel:
    """Linearise the rollout, the residuals and the penalty at ``p`` for :func:`solve_lq`."""
    system, task, grid = problem.system, problem.task, problem.grid
    (nodes, mids), pullback = jax.vjp(lambda p_: problem.control.stage_values(p_, grid), p)
    a = jnp.stack([nodes[:-1], mids, nodes[1:]], axis=1)
    states = integrator.rollout(problem, p)
    Fq, Fa = integrator.step_jacobians(problem, states, a)
    ys = jax.vmap(system.output)(states)
    r = ys.shape[-1]
    w = jax.vmap(lambda t: task.weight(t, r))(grid.ts)
    sw = jnp.sqrt(grid.trapezoid_weights[:, None] * w)
    R = sw * jax.vmap(task.residual)(grid.ts, ys)
    D = sw[:, :, None] * jax.vmap(jax.jacfwd(system.output))(states)
    # Gradient of 1/2 |R|^2 by the discrete costate, as in RK4's structured adjoint.
    ga = stage_gradients(Fq, Fa, jnp.einsum("kri,kr->ki", D, R)[:, None, :])[:, 0]
    g_nodes = jnp.zeros_like(nodes).at[:-1].add(ga[:, 0]).at[1:].add(ga[:, 2])
    (g_track,) = pullback((g_nodes, ga[:, 1]))
    g_pen = jax.grad(task.penalty)(p, problem.control, grid)
    H, O = penalty_blocks(problem, p)
    # Linear interpolation: u_{k+1/2} = (u_k + u_{k+1}) / 2.
    P = Fa[:, :, 0] + 0.5 * Fa[:, :, 1]
    Q = Fa[:, :, 2] + 0.5 * Fa[:, :, 1]
    return RiccatiModel(Fq, P, Q, D, R, H, O, g_pen, g_track + g_pen)


def conjugate_gradient(matvec, b, precond, rtol: float, max_iter: int):
    """Preconditioned CG for ``A x = b`` (``A`` symmetric positive semi-definite), ``x0 = 0``.

    Stops when ``r^T P r <= rtol^2 b^T P b`` (the residual in the norm of the
    preconditioner ``P``), after ``max_iter`` iterations, or on non-positive
    curvature. Returns ``(x, iterations)``.
    """
    z = precond(b)
    rz = _vdot(b, z)
    tol2 = rtol**2 * rz

    def cond(c):
        _, _, _, rz, k, ok = c
        return (k < max_iter) & (rz > tol2) & ok

    def body(c):
        x, r, d, rz, k, _ = c
        Ad = matvec(d)
        curv = _vdot(d, Ad)
        ok = curv > 0
        a = jnp.where(ok, rz / jnp.where(ok, curv, 1.0), 0.0)
        x = x + a * d
        r = r - a * Ad
        z = precond(r)
        rz_new = _vdot(r, z)
        d = z + (rz_new / rz) * d
        return x, r, d, rz_new, k + 1, ok

    init = (jnp.zeros_like(b), b, z, rz, jnp.asarray(0, jnp.int32), jnp.asarray(True))
    x, *_, k, _ = jax.lax.while_loop(cond, body, init)
    return x, k


class GaussNewton(AbstractSolver):
    """Gauss-Newton / Levenberg-Marquardt on K1 (6), matrix-free, in the L2 control norm.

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
        max_steps: iteration budget (accepted plus rejected; the history length - 1).
        cg_rtol, cg_rtol_min: the inner CG solve stops at the relative
            residual ``clip((||g|| / ||g_0||)^2, cg_rtol_min, cg_rtol)`` (an
            Eisenstat-Walker forcing term: cheap steps while far from the
            optimum, exact ones, for the quadratic rate, near it).
        cg_max_iter: iteration budget of one CG solve.
        accept: minimal gain ratio for accepting a step.
        max_damping: the solve ends as saturated when ``mu`` (relative)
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
    max_steps: int = eqx.field(static=True, default=100)
    cg_rtol: float = 1e-2
    cg_rtol_min: float = 1e-12
    cg_max_iter: int = eqx.field(static=True, default=500)
    accept: float = 1e-4
    max_damping: float = 1e12
    integrator: AbstractIntegrator = RK4()
    linear_solver: Literal["auto", "cg", "riccati"] = eqx.field(static=True, default="auto")
    riccati_floor: float = 1e-4

    def uses_riccati(self, problem: Problem) -> bool:
        """Whether steps are solved by the Riccati recursion on ``problem``."""
        applies = (
            isinstance(problem.control, SampledControl)
            and isinstance(self.integrator, RK4)
            and self.integrator.adjoint == "structured"
        )
        if self.linear_solver == "riccati" and not applies:
            raise ValueError(
                "linear_solver='riccati' needs a SampledControl and the RK4 integrator with "
                f"adjoint='structured'; got {type(problem.control).__name__} and "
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
        quad_pen = jnp.sum(delta * jnp.einsum("kij,kj->ki", model.H, delta))
        quad_pen = quad_pen + 2.0 * jnp.sum(
            delta[:-1] * jnp.einsum("kij,kj->ki", model.O, delta[1:])
        )
        pred = -(_vdot(model.grad, delta) + 0.5 * (_vdot(Jd, Jd) + quad_pen))
        return delta, pred

    def objective(self, problem: Problem, p: Array) -> Array:
        """``1/2 ||R(p)||^2 + penalty(p)``: the K1 error ``e_T`` with its penalty, a scalar."""
        R = residuals(problem, p, self.integrator)
        return 0.5 * _vdot(R, R) + problem.task.penalty(p, problem.control, problem.grid)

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
        """The LM step at ``p``: ``(delta, predicted decrease, CG iterations)``.

        ``delta`` solves ``(J_R^T J_R + H_P + mu M) delta = -g`` by
        ``M^{-1}``-preconditioned CG to the relative tolerance ``rtol``
        (default ``cg_rtol``); ``mu`` is absolute here.
        """
        R, jvp, vjp, g, hess_pen = self._pieces(problem, p)
        rtol = self.cg_rtol if rtol is None else rtol
        return self._step(problem, jvp, vjp, g, hess_pen, mu, rtol)

    def _step(self, problem, jvp, vjp, g, hess_pen, mu, rtol):
        mass = problem.control.mass_diagonal(problem.grid)[:, None]

        def normal(v):
            return vjp(jvp(v))[0] + hess_pen(v) + mu * mass * v

        delta, iters = conjugate_gradient(normal, -g, lambda r: r / mass, rtol, self.cg_max_iter)
        Jd = jvp(delta)
        # Decrease predicted by the quadratic model (without mu).
        pred = -(_vdot(g, delta) + 0.5 * (_vdot(Jd, Jd) + _vdot(delta, hess_pen(delta))))
        return delta, pred, iters

    def run(self, problem: Problem, p0: Array) -> Solution:
        if not isinstance(problem.task, ScalarTaskMap):
            raise TypeError(
                f"{type(self).__name__} minimises the scalar task map K1 (ScalarTaskMap); "
                f"got {type(problem.task).__name__}"
            )
        mass = problem.control.mass_diagonal(problem.grid)[:, None]
        dtype = p0.dtype
        f0 = self.objective(problem, p0)
        # Curvature scale of the model along the L2 gradient alpha = M^{-1} g.
        if self.uses_riccati(problem):
            model0 = riccati_model(problem, self.integrator, p0)
            g0 = model0.grad
            curv0 = model_curvature(problem, model0, g0 / mass)
        else:
            _, jvp0, _, g0, hess0 = self._pieces(problem, p0)
            Ja = jvp0(g0 / mass)
            curv0 = _vdot(Ja, Ja) + _vdot(g0 / mass, hess0(g0 / mass))
        a0 = g0 / mass
        scale = curv0 / _vdot(a0, mass * a0)
        scale = jnp.where(jnp.isfinite(scale) & (scale > 0), scale, 1.0)
        gnorm0 = jnp.sqrt(_vdot(g0, a0))
        H = self.max_steps + 1
        hist_t = jnp.full((H,), jnp.inf, dtype).at[0].set(0.0)
        hist_e = jnp.full((H, 1), jnp.inf, dtype).at[0, 0].set(f0)
        status0 = jnp.where(jnp.isfinite(f0), _RUNNING, Status.DIVERGED).astype(jnp.int32)
        evals0 = jnp.asarray(5, jnp.int32)  # f0, linearise, gradient, scale jvp, final
        init = (
            p0,
            f0,
            jnp.asarray(self.damping, dtype) * scale,
            jnp.asarray(2.0, dtype),
            jnp.asarray(0, jnp.int32),  # iterations
            jnp.asarray(0, jnp.int32),  # accepted
            evals0,
            hist_t,
            hist_e,
            status0,
        )

        def cond(c):
            return c[-1] == _RUNNING

        riccati = self.uses_riccati(problem)

        def body(c):
            p, f, mu, nu, k, acc, evals, hist_t, hist_e, _ = c
            if riccati:
                model = riccati_model(problem, self.integrator, p)
                g = model.grad
                gnorm = jnp.sqrt(_vdot(g, g / mass))
                # Exact steps are ill-conditioned where a sample barely moves the output
                # (the last one: alpha(T) = 0); a floor that vanishes with the residual
                # keeps them bounded and the rate quadratic (Yamashita-Fukushima).
                floor = self.riccati_floor * scale * jnp.sqrt(f / f0)
                delta, pred = self.riccati_step(problem, model, mu + floor)
                evals = evals + 2
            else:
                R, jvp, vjp, g, hess_pen = self._pieces(problem, p)
                gnorm = jnp.sqrt(_vdot(g, g / mass))
                # Forcing term ~ ||g||^2 (J_R is nearly rank deficient near a zero residual):
                # inexact steps far away, exact (quadratic) ones near the end.
                rtol = jnp.clip((gnorm / gnorm0) ** 2, self.cg_rtol_min, self.cg_rtol)
                delta, pred, iters = self._step(problem, jvp, vjp, g, hess_pen, mu, rtol)
                evals = evals + 4 + 2 * iters
            p_new = p + delta
            f_new = self.objective(problem, p_new)
            ratio = (f - f_new) / pred
            # A gradient test at the current p means that no step is needed.
            done = (gnorm <= self.gtol * gnorm0) | (f <= self.target_atol)
            good = jnp.isfinite(f_new) & (pred > 0) & (ratio > self.accept) & ~done
            mu_next, nu_next = damping_update(good, ratio, mu, nu, self.damping, scale)
            p_next = jnp.where(good, p_new, p)
            f_next = jnp.where(good, f_new, f)
            acc_next = acc + good.astype(jnp.int32)
            k_next = k + 1
            hist_t = jnp.where(good, hist_t.at[acc_next].set(k_next.astype(dtype)), hist_t)
            hist_e = jnp.where(good, hist_e.at[acc_next, 0].set(f_new), hist_e)
            step = jnp.sqrt(_vdot(delta, mass * delta))
            size = jnp.sqrt(_vdot(p, mass * p))
            converged = done | (good & (f - f_new <= self.ftol * f))
            converged = converged | (good & (step <= self.xtol * (size + self.xtol)))
            converged = converged | (f_next <= self.target_atol)
            status = iteration_status(
                converged,
                jnp.isfinite(gnorm),
                mu_next > self.max_damping * scale,
                k_next >= self.max_steps,
            )
            return (
                p_next,
                f_next,
                mu_next,
                nu_next,
                k_next,
                acc_next,
                evals,
                hist_t,
                hist_e,
                status,
            )

        p, f, mu, nu, k, acc, evals, hist_t, hist_e, status = jax.lax.while_loop(cond, body, init)
        return loop_solution(
            problem,
            self.integrator,
            p,
            value0=f0,
            iterations=k,
            accepted=acc,
            evaluations=evals,
            history_iterations=hist_t,
            history_values=hist_e,
            status=status,
        )


class LevenbergMarquardt(GaussNewton):
    """:class:`GaussNewton` with Levenberg-Marquardt damping from the start.

    Attributes:
        damping: initial ``mu`` relative to the model's curvature along the
            L2 gradient (default ``1e-3``); adapted by the gain ratio.
    """

    damping: float = 1e-3
