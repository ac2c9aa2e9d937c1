"""Linearly implicit (Rosenbrock-W) θ integration of the θ-flow (13), as a diffrax solver.

Why. With the singularity-robust inverse the flow is

    dp/dθ = f(p) = -γ M^{-1} J^T c,   c = (Γ + ε² I)^{-1} e_T,   Γ = J M^{-1} J^T

(K1: ``c = e / (||α||² + ε²)``). Its Jacobian is, to leading order,
``-γ M^{-1} Σ_i c_i H_i`` with ``H_i`` the Gauss-Newton Hessian of component
``i`` of ``e_T``: its scale ``γ c ~ γ e / ||α||²`` grows as the flow proceeds,
so an explicit θ solver needs ever smaller ``Δθ`` and stops on a step floor
long before the error has saturated. A W-method keeps its classical order for
any approximation ``W`` of that Jacobian, so we take exactly the stiff part,

    W = -γ M^{-1} H_c,   H_c = Σ_i max(c_i, 0) H_i   (frozen over a step),

and every stage solves ``(I / (h γ_r) - W) U = rhs``, i.e.
``(H_c + μ M) U = M rhs / γ`` with ``μ = 1 / (h γ_r γ)``: a Levenberg-Marquardt
system with zero residual. For a sampled control it is a discrete LQ problem
over the linearised RK4 step, solved exactly in O(N) by a Riccati recursion
factored once per step (:func:`~trajrep._riccati.lq_factor`) and swept once per
stage (:func:`~trajrep._riccati.lq_solve`); for a parametric control
(Legendre, Fourier: ``P m`` small) ``H_c`` is dense and Cholesky-factored.

The method (default ROS34PW2, Rang and Angermann 2005: 4 stages, W-order 3
with an embedded order-2 solution, L-stable, stiffly accurate) is written in
Hairer and Wanner's U form. The step-size controller sees the local error
mapped to output space relative to the residual, ``|J_R δp| / |R|``: it bounds
the relative change of ``e_T`` that the local error causes, whatever the scale
of ``p``; an RMS norm of ``p`` would let a constant absolute error lag the
decay law as ``e_T -> 0``.

The state ``y`` of the diffrax solve is a dict: the flattened control ``p``
plus book-keeping that the stop rules and the saved history read (the
accepted-step counter; ``ρ``, ``Σ e_T`` and θ at the start of the last step;
``e_T`` and, when due, the grid check at its end); the book-keeping leaves
carry no error. The step computes the end-point values once, so that the
compiled program holds no rollout of the stop rules' or the saves' own (diffrax
traces each of those twice, and XLA compiles every inlined copy).
"""

from __future__ import annotations

import math
from typing import ClassVar

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from .._checks import check_choice
from .._integrate import RK4
from .._jacobian import linearise
from .._problem import Problem
from .._riccati import LQFactor, linear_response, lq_factor, lq_solve
from ._lq_model import output_jacobians, penalty_blocks, residual_weights, residuals


class Tableau(eqx.Module):
    """A Rosenbrock(-W) method in U form:
    ``(I/(hγ) - W) U_i = f(y + Σ_j a_ij U_j) + Σ_j (c_ij / h) U_j``,
    ``y1 = y + Σ m_i U_i``, embedded ``ŷ1 = y + Σ m̂_i U_i``."""

    gamma: float = eqx.field(static=True)
    a: tuple = eqx.field(static=True)
    c: tuple = eqx.field(static=True)
    m: tuple = eqx.field(static=True)
    m_hat: tuple | None = eqx.field(static=True)
    order: int = eqx.field(static=True)


def _from_classical(gamma, alpha, Gam, b, b_hat, order) -> Tableau:
    """U-form coefficients from a method's classical ``(α_ij, γ_ij, b, b̂)`` (Hairer-Wanner IV.7)."""
    s = len(b)
    G = np.asarray(Gam, dtype=float) + gamma * np.eye(s)
    Gi = np.linalg.inv(G)
    A = np.asarray(alpha, dtype=float) @ Gi
    C = np.diag(1.0 / np.diag(G)) - Gi
    m = np.asarray(b, dtype=float) @ Gi
    mh = np.asarray(b_hat, dtype=float) @ Gi
    return Tableau(
        float(gamma),
        tuple(tuple(float(x) for x in A[i, :i]) for i in range(s)),
        tuple(tuple(float(x) for x in C[i, :i]) for i in range(s)),
        tuple(map(float, m)),
        tuple(map(float, mh)),
        order,
    )


def _ros34pw2() -> Tableau:
    g = 0.435866521508459
    alpha = np.zeros((4, 4))
    alpha[1, 0] = 0.87173304301691801
    alpha[2, 0], alpha[2, 1] = 0.84457060015369423, -0.11299064236484185
    alpha[3, 2] = 1.0
    Gam = np.zeros((4, 4))
    Gam[1, 0] = -0.87173304301691801
    Gam[2, 0], Gam[2, 1] = -0.90338057013044082, 0.054180672388095326
    Gam[3, 0], Gam[3, 1], Gam[3, 2] = 0.24212380706095346, -1.2232505839045147, 0.54526025533510214
    b = [0.24212380706095346, -1.2232505839045147, 1.5452602553351020, 0.435866521508459]
    bh = [0.37810903145819369, -0.096042292212423178, 0.5, 0.2179332607542295]
    return _from_classical(g, alpha, Gam, b, bh, 3)


def _ros2() -> Tableau:
    # Verwer et al. (1999), γ = 1 + 1/√2, order 2 for any W; embedded: linearly implicit Euler.
    g = 1.0 + 1.0 / math.sqrt(2.0)
    return Tableau(g, ((), (1.0 / g,)), ((), (-2.0 / g,)), (1.5 / g, 0.5 / g), (1.0 / g, 0.0), 2)


def _euler() -> Tableau:
    # (I - hW) U = h f(y0), y1 = y0 + U: no error estimate (fixed steps only).
    return Tableau(1.0, ((),), ((),), (1.0,), None, 1)


_TABLEAUS = {"ros34pw2": _ros34pw2, "ros2": _ros2, "euler": _euler}


class _StiffPart(eqx.Module):
    """``H_c`` at the start of a step, in the form the stage solves need."""

    F: Array | None = None  # sampled: the LQ model (linearised step, D, penalty blocks)
    P: Array | None = None
    Q: Array | None = None
    D: Array | None = None
    H: Array | None = None
    O: Array | None = None
    dense: Array | None = None  # parametric: H_c itself and the residual Jacobian
    JR: Array | None = None
    row: Array | None = None  # (r,): the weight of each output's residual rows in H_c


def safe_sqrt(x: Array) -> Array:
    """``sqrt(x)`` for ``x >= 0`` whose derivative at ``x = 0`` is 0, not ``inf``: the
    reverse pass of a plain ``sqrt`` at 0 multiplies its cotangent by ``inf`` (``NaN``
    even for a zero cotangent), which would leak into every gradient of the flow."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def fraction_realised(fall: Array, e: Array) -> Array:
    """``ρ = 1^T fall / 1^T e``: the fraction of ``γ`` a damped flow realises, where ``fall``
    is ``Γ (Γ + ε²)^{-1} e``. At ``e_T = 0`` exactly (an exact solution) it is 1, not 0/0:
    there is nothing left to reduce, and the flow is not saturated."""
    total = jnp.sum(e)
    exact = total == 0
    return jnp.where(exact, 1.0, jnp.sum(fall) / jnp.where(exact, 1.0, total))


class FlowModel(eqx.Module):
    """The θ-flow's field ``f(p)`` (flattened controls) and the stiff part of its Jacobian.

    Attributes:
        problem: the problem.
        gamma: the decay rate γ of (11).
        c_eps: ``ε² / Σ e_T``, the singularity-robust damping per unit error.
        integrator: the RK4 rollout with its structured adjoint.
        grid_substeps: RK4 steps per grid interval of the grid check's re-integration.
        grid_check_every: the grid check's period in accepted steps (``None``: no check
            along the flow).

    The methods a θ-step calls are jitted functions: diffrax traces a step several
    times, and a nested ``jit`` is traced once and reused (XLA inlines it).
    """

    problem: Problem
    gamma: Array
    c_eps: Array
    integrator: RK4 = RK4()
    grid_substeps: int = eqx.field(static=True, default=4)
    grid_check_every: int | None = eqx.field(static=True, default=None)

    @property
    def shape(self) -> tuple[int, ...]:
        return self.problem.u0.shape

    @property
    def sampled(self) -> bool:
        return hasattr(self.problem.control, "interval_jacobians")

    def _mass(self) -> Array:
        return self.problem.control.mass_diagonal(self.problem.grid)

    def coefficients(self, e: Array, J: Array) -> tuple[Array, Array, Array]:
        """``(c, alpha, Gamma)``: ``c = (Γ + ε²)^{-1} e`` and the L2 representers."""
        alpha = jax.vmap(lambda g: self.problem.control.mass_solve(g, self.problem.grid))(J)
        gram = jnp.einsum("i...,j...->ij", J, alpha)
        eps2 = self.c_eps * jnp.sum(e)
        c = jnp.linalg.solve(gram + eps2 * jnp.eye(gram.shape[0], dtype=e.dtype), e)
        return c, alpha, gram

    def direction(self, e: Array, J: Array) -> Array:
        c, alpha, _ = self.coefficients(e, J)
        return -self.gamma * jnp.tensordot(c, alpha, axes=1).ravel()

    def realised_rate(self, e: Array, J: Array) -> Array:
        """``ρ = 1^T Γ (Γ + ε²)^{-1} e / 1^T e``: the fraction of γ the damped flow realises."""
        c, _, gram = self.coefficients(e, J)
        return fraction_realised(gram @ c, e)

    @eqx.filter_jit
    def field(self, x: Array) -> Array:
        """``f(p)``: one rollout and one adjoint."""
        lin = linearise(self.problem, self.integrator, x.reshape(self.shape))
        return self.direction(lin.errors, lin.jacobian)

    @eqx.filter_jit
    def grid_gap(self, x: Array, errors: Array) -> Array:
        """``|Σ e_fine - Σ e_T| / Σ e_fine``: how far the discrete tracking error (from the
        objective's ``errors`` at ``x``) is from a re-integration on a grid
        ``grid_substeps`` times finer (:func:`fine_tracking_error`)."""
        problem, p = self.problem, x.reshape(self.shape)
        # The tracking part of the objective's errors (no rollout of its own).
        e_grid = jnp.sum(errors - problem.task.penalty(p, problem.control, problem.grid))
        e_fine = fine_tracking_error(problem, p, self.grid_substeps)
        return jnp.abs(e_fine - e_grid) / jnp.maximum(jnp.abs(e_fine), jnp.finfo(x.dtype).tiny)

    @eqx.filter_jit
    def end_of_step(self, x1: Array, n1: Array) -> tuple[Array, Array]:
        """``(e_T, gap)`` at a step's end ``x1``, the ``n1``-th accepted step if accepted:
        the errors the stop rules and the history read, and the grid gap when the check
        is due (0 otherwise)."""
        errors = self.integrator.errors(self.problem, x1.reshape(self.shape))[0]
        zero = jnp.zeros((), x1.dtype)
        if self.grid_check_every is None:
            return errors, zero
        due = n1.astype(jnp.int32) % self.grid_check_every == 0
        return errors, jax.lax.cond(due, lambda: self.grid_gap(x1, errors), lambda: zero)

    def _row_weights(self, c: Array) -> Array:
        # The weight of each output's residual rows in H_c: K1 one c for all, K2 c_i for row i.
        r = self.problem.system.output_dim
        return jnp.broadcast_to(c, (r,)) if c.shape[0] == 1 else c

    @eqx.filter_jit
    def linearise(self, x: Array) -> tuple[Array, Array, tuple | None]:
        """``(e_T, J, steps)`` at ``x``: one rollout and adjoint, plus (sampled control) the
        states and step Jacobians ``(states, (Fq, Fa))`` that the LQ model is built from."""
        problem, integ = self.problem, self.integrator
        p = x.reshape(self.shape)
        if self.sampled:
            e, J, states, steps = integ.errors_jacobian_and_steps(problem, p)
            return e, J, (states, steps)
        lin = linearise(problem, integ, p)
        return lin.errors, lin.jacobian, None

    @eqx.filter_jit
    def stiff_part(
        self, x: Array, e: Array, J: Array, steps: tuple | None
    ) -> tuple[_StiffPart, Array, Array]:
        """``(H_c, Σ e_T, ρ)`` at the start of a step, from its linearisation."""
        problem, integ = self.problem, self.integrator
        p = x.reshape(self.shape)
        c, _, gram = self.coefficients(e, J)
        rho = jnp.sum(gram @ c) / jnp.sum(e)
        cpos = jnp.maximum(c, 0.0)
        row = self._row_weights(cpos)
        if self.sampled:
            states, (Fq, Fa) = steps
            sw, _ = residual_weights(problem, states)
            D = output_jacobians(problem, states, sw)
            P, Q = problem.control.interval_jacobians(Fa)
            H, O = penalty_blocks(problem, p)
            part = _StiffPart(Fq, P, Q, D, jnp.sum(cpos) * H, jnp.sum(cpos) * O, row=row)
        else:
            JR = jax.jacfwd(lambda p_: residuals(problem, p_, integ))(p)
            JR = JR.reshape(JR.shape[0], JR.shape[1], -1)  # (N + 1, r, P m)

            def penalty(v):
                return problem.task.penalty(v.reshape(self.shape), problem.control, problem.grid)

            dense = jnp.einsum("kri,r,krj->ij", JR, row, JR)
            dense = dense + jnp.sum(cpos) * jax.hessian(penalty)(x)
            part = _StiffPart(dense=dense, JR=JR.reshape(-1, JR.shape[-1]), row=row)
        return part, jnp.sum(e), rho

    @eqx.filter_jit
    def factor(self, part: _StiffPart, mu: Array) -> LQFactor | Array:
        """Factor ``H_c + μ M`` (once per step)."""
        mass = self._mass()
        if self.sampled:
            m = self.shape[-1]
            H = part.H + (mu * mass)[:, None, None] * jnp.eye(m, dtype=part.H.dtype)
            # A component with c_i <= 0 has weight 0 (its sqrt must not carry an inf derivative).
            D = safe_sqrt(part.row)[None, :, None] * part.D
            return lq_factor(part.F, part.P, part.Q, D, H, part.O)
        flat = jnp.broadcast_to(mass[:, None], self.shape).ravel()
        # The lower factor alone (an array, as lax.cond carries it), not scipy's (c, lower).
        return jax.scipy.linalg.cho_factor(part.dense + mu * jnp.diag(flat), lower=True)[0]

    @eqx.filter_jit
    def solve(self, part: _StiffPart, factor, rhs: Array) -> Array:
        """``U`` with ``(H_c + μ M) U = M rhs / γ``, i.e. ``(I/(h γ_r) - W) U = rhs``."""
        mass = self._mass()
        if self.sampled:
            g = -(mass[:, None] * rhs.reshape(self.shape)) / self.gamma
            return lq_solve(factor, g).ravel()
        flat = jnp.broadcast_to(mass[:, None], self.shape).ravel()
        return jax.scipy.linalg.cho_solve((factor, True), flat * rhs / self.gamma)

    @eqx.filter_jit
    def output_change(self, part: _StiffPart, dx: Array) -> Array:
        """``|J_R dx|``: how far ``dx`` moves the (task-weighted) residual, linearised."""
        if self.sampled:
            dq = linear_response(part.F, part.P, part.Q, dx.reshape(self.shape))
            return safe_sqrt(jnp.sum(jnp.einsum("kri,ki->kr", part.D, dq) ** 2))
        return safe_sqrt(jnp.sum((part.JR @ dx) ** 2))


def _strict_lower(rows: tuple, s: int) -> Array:
    """A tableau's strictly lower triangular coefficients (row ``i`` has ``i`` entries) as
    an ``(s, s)`` array."""
    M = np.zeros((s, s))
    for i, row in enumerate(rows):
        M[i, : len(row)] = row
    return jnp.asarray(M)


class RosenbrockW(diffrax.AbstractAdaptiveSolver):
    """A linearly implicit θ integrator for :class:`~trajrep.ThetaFlow` (W frozen per step).

    Attributes:
        method: ``"ros34pw2"`` (default: Rang and Angermann's 4-stage W-method of
            order 3, embedded order 2, L-stable), ``"ros2"`` (Verwer's 2-stage
            order-2 method, embedded order 1) or ``"euler"`` (the linearly implicit
            Euler step, fixed ``dtheta`` only: each step is then a Levenberg-Marquardt
            step with damping ``1 / (Δθ γ c)``).
        model: the flow and its stiff part; :class:`~trajrep.ThetaFlow` sets it.

    A step costs one shared linearisation and LQ model (stage 1), one rollout and
    adjoint per further stage, one factorisation and one LQ sweep per stage.
    """

    method: str = eqx.field(static=True, default="ros34pw2")
    model: FlowModel | None = None

    term_structure: ClassVar = diffrax.AbstractTerm
    interpolation_cls: ClassVar = diffrax.LocalLinearInterpolation

    def __check_init__(self):
        check_choice("method", self.method, tuple(_TABLEAUS))

    @property
    def tableau(self) -> Tableau:
        return _TABLEAUS[self.method]()

    @property
    def adaptive(self) -> bool:
        """Whether the method has an error estimate (adaptive Δθ)."""
        return self.tableau.m_hat is not None

    @property
    def stages(self) -> int:
        return len(self.tableau.m)

    def order(self, terms):
        return self.tableau.order

    def init(self, terms, t0, t1, y0, args):
        return None

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        tab, model = self.tableau, self.model
        h = t1 - t0
        x0 = y0["p"]
        s = len(tab.m)
        mu = 1.0 / (h * tab.gamma * model.gamma)
        A, C = _strict_lower(tab.a, s), _strict_lower(tab.c, s)

        def freeze(lin):
            # Stage 1's linearisation gives the step its W (H_c), factored once.
            part, e0, rho0 = model.stiff_part(x0, *lin)
            return part, model.factor(part, mu), e0, rho0

        # All s stages in one loop, stage 1 freezing W on the way: one copy of the rollout,
        # adjoint and LQ sweep in the compiled program instead of s (compile time; the
        # run time is the same).
        def stage(i, carry):
            U, frozen = carry
            lin = model.linearise(x0 + A[i] @ U)
            frozen = jax.lax.cond(i == 0, lambda: freeze(lin), lambda: frozen)
            part, factor = frozen[:2]
            fi = model.direction(*lin[:2])
            return U.at[i].set(model.solve(part, factor, fi + (C[i] / h) @ U)), frozen

        U = jnp.zeros((s, x0.shape[0]), x0.dtype)
        placeholder = jax.tree_util.tree_map(
            lambda a: jnp.zeros(a.shape, a.dtype),
            jax.eval_shape(lambda: freeze(model.linearise(x0))),
        )
        U, (part, _, e0, rho0) = jax.lax.fori_loop(0, s, stage, (U, placeholder))
        U = list(U)
        x1 = x0 + sum(mi * Ui for mi, Ui in zip(tab.m, U, strict=True))
        zero = jnp.zeros((), x1.dtype)
        if tab.m_hat is None:
            err, err_out = jnp.zeros_like(x1), zero
        else:
            err = sum((mi - mh) * Ui for mi, mh, Ui in zip(tab.m, tab.m_hat, U, strict=True))
            # |J_R δp| / |R|: the relative change of the residual the local error causes.
            err_out = model.output_change(part, err) / jnp.sqrt(2.0 * e0)
        n1 = y0["n"] + 1.0
        # What the stop rules and the history read of the end point, computed once here
        # (one copy in the compiled program; diffrax traces its event and saves twice).
        errors1, gap1 = model.end_of_step(x1, n1)
        y1 = dict(p=x1, n=n1, rho=rho0, e=e0, t0=t0 + zero, r=y0["r"], errors=errors1, gap=gap1)
        y_err = dict(
            p=err,
            n=zero,
            rho=zero,
            e=zero,
            t0=zero,
            r=err_out,
            errors=jnp.zeros_like(errors1),
            gap=zero,
        )
        return y1, y_err, dict(y0=y0, y1=y1), None, diffrax.RESULTS.successful

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)


def output_error_norm(tree) -> Array:
    """The step controller's norm: the output-space error (the ``r`` leaf, whose ``y`` is 1)."""
    return jnp.abs(tree["r"])


@eqx.filter_jit
def fine_tracking_error(problem: Problem, p: Array, substeps: int) -> Array:
    """Tracking ``Σ e_T`` with RK4 on ``substeps`` sub-intervals per grid interval.

    The control is evaluated exactly between samples
    (``control.refined_stage_controls``), the states are sampled at the grid nodes
    and summed by the same trapezoid rule, as in :func:`trajrep.certify`; the RK4
    error falls by ``substeps^4``, so this is a cheap stand-in for the adaptive
    certificate that can run along the flow.
    """
    system, grid, control, task = problem.system, problem.grid, problem.control, problem.task
    S = substeps
    a = control.refined_stage_controls(p, grid, S)  # (N S, 3, m)
    # One RK4 step of length h / S: the same step on a grid S times finer, one scan over
    # all N S of them (one copy of the step in the program, not S), sampled every S-th.
    step = RK4().step_function(eqx.tree_at(lambda pr: pr.grid.horizon, problem, grid.horizon / S))

    def substep(q, ak):
        q = step(q, ak)
        return q, q

    _, qs = jax.lax.scan(substep, problem.q0, a)
    states = jnp.concatenate([problem.q0[None], qs[S - 1 :: S]], axis=0)
    ys = jax.vmap(system.output)(states)
    return jnp.sum(task.errors(grid.ts, grid.trapezoid_weights, ys))
