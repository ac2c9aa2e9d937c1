"""The Gauss-Newton model of the discrete tracking problem, shared by the Riccati solvers.

The discrete K1 (6) is a sum of squares: with the trapezoid weights ``w_k``
and ``W = diag(w_1..w_r)``,

    e_T(p) = 1/2 ||R(p)||^2 + P(p),   R_k(p) = sqrt(w_k W(t_k)) (y(t_k) - y_d(t_k)),

(the terminal cost ``1/2 W_f |y(T) - y_d(T)|^2``, when the task map has one,
adds ``W_f`` to the last node's weight), where ``y(t_k)`` comes from the RK4
rollout of (1) under the control ``p`` (the instantaneous map (2), sampled)
and ``P`` is the task map's quadratic control penalty. Linearised at a
control (and, for multiple shooting, at shooting states) it is the time-varying LQ problem that
:func:`trajrep._riccati.solve_lq` solves in O(N). The per-step linearisation
comes from the integrator and the control (:meth:`~trajrep.RK4.sample_jacobians`):
this module only adds the residuals and the penalty.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from .._checks import is_concrete
from .._integrate import RK4, AbstractIntegrator, stage_gradients
from .._linalg import vdot
from .._problem import Problem
from .._riccati import linear_response


def residual_weights(problem: Problem, states: Array) -> tuple[Array, Array]:
    """``(sqrt(w_k W(t_k)), R)``: residual weights ``(N + 1, r)`` and residuals at ``states``."""
    task, grid = problem.task, problem.grid
    ys = jax.vmap(problem.system.output)(states)
    w = jax.vmap(lambda t: task.weight(t, ys.shape[-1]))(grid.ts)
    w = grid.trapezoid_weights[:, None] * w
    if not (is_concrete(task.terminal_weights) and not np.any(np.asarray(task.terminal_weights))):
        # The terminal cost 1/2 W_f |r_N|^2 joins the last node's weight (both are diagonal).
        w = w.at[-1].add(task.terminal_weight(ys.shape[-1]))
    sw = jnp.sqrt(w)
    return sw, sw * jax.vmap(task.residual)(grid.ts, ys)


def residuals(problem: Problem, p: Array, integrator: AbstractIntegrator | None = None) -> Array:
    """``R(p)``, shape ``(N + 1, r)``: ``e_T = 1/2 ||R||^2 + penalty`` for K1 (6)."""
    integrator = RK4() if integrator is None else integrator
    return residual_weights(problem, integrator.rollout(problem, p))[1]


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


def model_curvature(model: RiccatiModel, v: Array) -> Array:
    """``v^T (J_R^T J_R + H_P) v``: the Gauss-Newton model's curvature along ``v``."""
    Jv = jnp.einsum("kri,ki->kr", model.D, linear_response(model.F, model.P, model.Q, v))
    return vdot(Jv, Jv) + penalty_quadratic(model.H, model.O, v)


def penalty_quadratic(H: Array, O: Array, v: Array) -> Array:
    """``v^T H_P v`` from the penalty Hessian's blocks."""
    quad = vdot(v, jnp.einsum("kij,kj->ki", H, v))
    return quad + 2.0 * vdot(v[:-1], jnp.einsum("kij,kj->ki", O, v[1:]))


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


def output_jacobians(problem: Problem, states: Array, sw: Array) -> Array:
    """``D_k = sqrt(w_k W) C(q_k)``, ``(N + 1, r, n)``: the residuals' state derivative."""
    return sw[:, :, None] * jax.vmap(jax.jacfwd(problem.system.output))(states)


def riccati_model(problem: Problem, integrator: RK4, p: Array) -> RiccatiModel:
    """Linearise the rollout, the residuals and the penalty at ``p`` for :func:`solve_lq`."""
    task, grid = problem.task, problem.grid
    a, pullback = problem.control.stage_controls_vjp(p, grid)
    states = integrator.rollout(problem, p)
    Fq, Fa = integrator.step_jacobians(problem, states, a)
    sw, R = residual_weights(problem, states)
    D = output_jacobians(problem, states, sw)
    # Gradient of 1/2 |R|^2 by the discrete costate, as in RK4's structured adjoint.
    ga = stage_gradients(Fq, Fa, jnp.einsum("kri,kr->ki", D, R)[:, None, :])[:, 0]
    g_track = pullback(ga)
    g_pen = jax.grad(task.penalty)(p, problem.control, grid)
    H, O = penalty_blocks(problem, p)
    P, Q = problem.control.interval_jacobians(Fa)
    return RiccatiModel(Fq, P, Q, D, R, H, O, g_pen, g_track + g_pen)


def damping_update(good, ratio, mu, factor, damping, scale):
    """Nielsen's update of the LM parameter ``mu`` (and its growth factor) after a trial step.

    An accepted step shrinks ``mu`` by a factor in [1/3, 1) set by the gain ratio
    (to 0, plain Gauss-Newton, when ``damping`` is 0 and the model is good); a
    rejected one grows it by ``factor``, which doubles on every rejection in a row.
    """
    shrink = jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * ratio - 1.0) ** 3)
    mu_good = jnp.where((damping == 0.0) & (ratio > 0.75), 0.0, mu * shrink)
    mu_bad = jnp.where(mu > 0, mu * factor, 1e-3 * scale)
    return jnp.where(good, mu_good, mu_bad), jnp.where(good, 2.0, 2.0 * factor)


def lagrangian_curvature(
    problem: Problem, integrator: RK4, S: Array, U: Array, lam: Array, R: Array
) -> Array:
    """Second-order terms of the lifted Lagrangian, ``(N+1, n+2m, n+2m)``.

    Over ``(s_k, u_k, u_{k+1})`` (the variables of a Riccati stage): the second
    derivatives of the RK4 steps weighted by the multipliers ``lam`` ``(N, n)``
    of the defects, plus those of the outputs weighted by the residuals ``R``
    (what the Gauss-Newton model leaves out; the curvature argument of
    :func:`trajrep._riccati.solve_lq`).
    """
    n, m = S.shape[1], U.shape[1]
    step = integrator.step_function(problem)
    control, grid = problem.control, problem.grid

    def weighted_step(x, lk):
        # lam_{k+1} . phi(s_k, a_k) over x = (s_k, u_k, u_{k+1}): the Hessian comes
        # out in the variables of the Riccati recursion, (n + 2m)^2 entries per step.
        s_, u0, u1 = x[:n], x[n : n + m], x[n + m :]
        return vdot(lk, step(s_, control.interval_stages(u0, u1)))

    X = jnp.concatenate([S[:-1], U[:-1], U[1:]], axis=1)
    Hstep = jax.vmap(jax.hessian(weighted_step))(X, lam)
    sw, _ = residual_weights(problem, S)

    def weighted_residual(s, t, swk, rk):
        return vdot(rk, swk * problem.task.residual(t, problem.system.output(s)))

    Hout = jax.vmap(jax.hessian(weighted_residual))(S, grid.ts, sw, R)
    Hstep = jnp.concatenate([Hstep, jnp.zeros_like(Hstep[:1])], axis=0)
    return Hstep.at[:, :n, :n].add(Hout)
