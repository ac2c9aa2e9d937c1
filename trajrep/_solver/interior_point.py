"""A primal-dual interior point for constrained problems, each step by the O(N) Riccati recursion.

The multiple-shooting problem of :class:`~trajrep.MultipleShooting` (shooting
states ``s_k`` at the nodes, the RK4 defects ``d_k = phi(s_k, a_k) - s_{k+1}``
as equalities, the objective ``f = 1/2 sum_k |R_k(s_k)|^2 + P(u)``: the discrete
K1 (6) with its control penalty and terminal cost), with the problem's
:class:`~trajrep.Constraints`: the inequality rows ``c_k(s_k, u_k) <= 0`` at
every node, made equalities ``c_k + sigma_k = 0`` by slacks ``sigma > 0``, and
the goal ``h(s_N) = 0``.

Each iteration is a Newton step on the perturbed KKT conditions of the barrier
problem ``min f - mu sum log sigma`` (the primal-dual system of IPOPT, Wächter
and Biegler 2006, Sec. 2):

    grad f + A^T lam + C^T z = 0,   sigma z = mu,   c + sigma = 0,   d = 0, h = 0.

Eliminating ``d sigma`` and ``d z`` stage by stage (``Sigma = z / sigma``)
leaves an LQ problem in ``(ds, du)`` with the stage curvature
``W_k + C_k^T Sigma_k C_k`` and the linear term ``C_k^T (mu / sigma_k +
Sigma_k (c_k + sigma_k))``: exactly the model that
:func:`trajrep._riccati.solve_lq_kkt` solves in O(N) (bounds and constraint
curvature enter the stage blocks, as in HPIPM or FATROP), the goal as its
terminal equality. ``W`` is the Hessian of the Lagrangian (RK4 steps weighted
by the defects' multipliers, outputs by the residuals, constraints by ``z``),
or its Gauss-Newton part when the exact stage blocks are not positive definite
(the Riccati equivalent of IPOPT's inertia correction) or ``hessian`` says so.

Globalisation as in IPOPT: the fraction-to-the-boundary rule keeps
``sigma, z > 0``; a backtracking line search on a filter of the
infeasibility ``theta`` and the barrier objective, with Armijo's test where the
step is a descent step large against ``theta``; the monotone
(Fiacco-McCormick) barrier update ``mu <- max(tol / 10, min(0.2 mu, mu^1.5))``
once the barrier problem is solved to ``10 mu``. When no trial point passes,
an LM damping on the controls grows (instead of IPOPT's restoration phase); if
it grows past ``max_damping`` with the constraints still violated, or the elastic
goal's problem is solved at the smallest barrier with the goal missed, the solve
ends :attr:`~trajrep.Status.INFEASIBLE`. The control is then reported from a
rollout, as for every iterative method.

Scaling: the variables are measured in units of the problem's own size (:class:`Scaling`:
per state component, how far the start or the goal moves from ``q0``; per control, the
half-width of its bounds), in which the KKT tests, the filter's infeasibility, the LM damping
and the goal switch are taken (the Newton direction itself does not depend on units); and,
as IPOPT's gradient-based scaling, each inequality row is multiplied, once at the start, by
``min(1, 100 / |grad c_k|_inf)`` (the gradient in those units), so that rows in other units
(an obstacle's ``r^2 - |p - c|^2`` at a kilometre's scale) weigh alike; the barrier
problem's solution does not change (``log(w sigma) = log w + log sigma``).

Warm start: a solve can begin at a previous solve's primal-dual point (:class:`PrimalDual`,
``trajrep.solve(..., warm_start=sol)``), for a neighbouring problem (a goal or an obstacle
moved, a new start state).
"""

from __future__ import annotations

from typing import ClassVar, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Int

from .._checks import (
    check_choice,
    check_fraction,
    check_instance,
    check_int,
    check_nonnegative,
    check_positive,
)
from .._constraints import Constraints
from .._integrate import RK4
from .._linalg import vdot
from .._problem import Problem
from .._riccati import solve_lq_kkt
from .._solution import RUNNING, StopReason
from ._iterate import AbstractIterativeSolver, Report
from ._lq_model import (
    lagrangian_curvature,
    output_jacobians,
    penalty_blocks,
    residual_weights,
)
from .multiple_shooting import check_shooting_problem


class Direction(eqx.Module):
    """A primal-dual Newton direction and the multipliers it leads to.

    Attributes:
        dS, dU: the step of the shooting states and the control samples.
        dsigma, dz: the step of the slacks and of the inequality multipliers.
        lam, nu: the new multipliers of the defects and of the goal (full values).
        exact: whether the exact Hessian of the Lagrangian was used.
    """

    dS: Array
    dU: Array
    dsigma: Array
    dz: Array
    lam: Array
    nu: Array
    exact: Bool[Array, ""]


class KKT(eqx.Module):
    """The KKT residuals at a primal-dual point (the infinity norms IPOPT's test uses).

    Attributes:
        stationarity: ``|grad_x L|`` over the states ``s_1..s_N`` and the controls.
        feasibility: the largest of the defects, the goal residual and ``|c + sigma|``.
        complementarity: ``|sigma z - mu|`` (for the ``mu`` it was evaluated at).
        dual_scale: IPOPT's ``s_d >= 1``, large when the multipliers are.
    """

    stationarity: Array
    feasibility: Array
    complementarity: Array
    dual_scale: Array

    def error(self) -> Array:
        return jnp.maximum(
            jnp.maximum(self.stationarity / self.dual_scale, self.feasibility),
            self.complementarity / self.dual_scale,
        )


class Scaling(eqx.Module):
    """The units the interior point measures the variables in (a diagonal change of variables
    ``q = D_q q~``, ``u = D_u u~``, as IPOPT's user scaling).

    The Newton direction does not depend on them; what does is everything that compares
    sizes: the LM damping on the controls, the KKT tests, the filter's infeasibility, the
    elastic goal's penalty and switch. Measured in these units, a problem written in
    kilometres is solved as the same problem in metres.

    Attributes:
        state: ``D_q``, ``(n,)``: per component, how far the start guess's rollout and the
            goal move from ``q0``; where neither moves, the half-width of a finite state
            bound, else 1.
        control: ``D_u``, ``(m,)``: the half-width of a finite control bound; else the
            start guess's largest magnitude; else 1.

    Each is rounded to a power of two, so that scaling is exact in floating point.
    """

    state: Array
    control: Array

    @staticmethod
    def ones(n: int, m: int, dtype) -> Scaling:
        return Scaling(jnp.ones((n,), dtype), jnp.ones((m,), dtype))

    @staticmethod
    def of(cons: Constraints, S0: Array, U0: Array) -> Scaling:
        """The units of a problem with constraints ``cons``, from the start guess's control
        samples ``U0`` and their rollout ``S0``."""
        q0 = S0[0]
        move = jnp.max(jnp.abs(S0 - q0), axis=0)
        if cons.goal_indices:
            idx = np.asarray(cons.goal_indices)
            move = move.at[idx].max(jnp.abs(cons.terminal(q0)))
        tiny = 1e-8 * (1.0 + jnp.abs(q0))
        box = 0.5 * (cons.q_upper - cons.q_lower).astype(S0.dtype)
        box = jnp.where(jnp.isfinite(box) & (box > 0), box, 1.0)
        state = jnp.where(move > tiny, move, box)
        width = 0.5 * (cons.u_upper - cons.u_lower).astype(U0.dtype)
        size = jnp.max(jnp.abs(U0), axis=0)
        control = jnp.where(
            jnp.isfinite(width) & (width > 0), width, jnp.where(size > 0, size, 1.0)
        )
        return Scaling(_power_of_two(state), _power_of_two(control))


def _power_of_two(x: Array) -> Array:
    return jnp.exp2(jnp.round(jnp.log2(x)))


class PrimalDual(eqx.Module):
    """An interior-point solve's primal-dual point: what a later solve of a neighbouring
    problem starts from (:attr:`~trajrep.Solution.solver_state`, and
    ``trajrep.solve(..., warm_start=sol)``).

    Attributes:
        states: the shooting states ``s_k``, ``(N + 1, n)``.
        slacks: ``sigma > 0`` of the inequality rows, ``(N + 1, nc)`` (rows scaled by
            ``row_scale``).
        multipliers: ``z > 0`` of the inequality rows, ``(N + 1, nc)``.
        defect_multipliers: ``lam`` of the defects ``d_k``, ``(N, n)``.
        goal_multipliers: ``nu`` of the goal ``h(s_N) = 0``, ``(ne,)``.
        barrier: the barrier parameter ``mu``.
        row_scale: the inequality rows' scale factors, ``(N + 1, nc)``.
        scaling: the variables' units (:class:`Scaling`).
    """

    states: Array
    slacks: Array
    multipliers: Array
    defect_multipliers: Array
    goal_multipliers: Array
    barrier: Array
    row_scale: Array
    scaling: Scaling


class _IPState(eqx.Module):
    S: Array  # shooting states (N + 1, n)
    sigma: Array  # slacks (N + 1, nc)
    z: Array  # inequality multipliers (N + 1, nc)
    lam: Array  # defect multipliers (N, n)
    nu: Array  # goal multipliers (ne,)
    barrier: Array  # mu of the barrier problem
    f: Array  # objective at (S, U)
    damping: Array  # LM parameter on the controls (absolute)
    scale: Array  # curvature scale of the damping
    filter_theta: Array  # filter entries; +inf entries are inert
    filter_phi: Array
    filter_count: Int[Array, ""]  # entries added since the last reset
    acceptable_count: Int[Array, ""]  # iterations in a row at the acceptable level
    error: Array  # the KKT error E_0 at the current point
    infeasibility: Array  # theta at the current point
    hard: Bool[Array, ""]  # the goal is an equality (else elastic)
    majorise: Bool[Array, ""]  # the elastic goal's model curvature is the majoriser's
    row_scale: Array  # the inequality rows' scale factors (N + 1, nc), fixed at the start
    scaling: Scaling  # the variables' units, fixed at the start
    switch_at: Array  # the goal residual below which the elastic goal becomes hard
    penalty_H: Array  # the quadratic control penalty's Hessian blocks (constant)
    penalty_O: Array
    iteration: Int[Array, ""]
    reason: Int[Array, ""]


class InteriorPoint(AbstractIterativeSolver[_IPState]):
    """Primal-dual interior point on the lifted (multiple-shooting) problem with constraints.

    Solves problems with :class:`~trajrep.Constraints` (and without: then it is
    a multiple-shooting Newton method with a line search). Needs the scalar
    task map K1 and a :class:`~trajrep.SampledControl`.

    Attributes:
        tol: converged when the scaled KKT error (stationarity, feasibility,
            complementarity, as IPOPT's ``tol``) is below it.
        acceptable_tol, acceptable_iter: IPOPT's acceptable level: converged (reason
            ``acceptable``) when the scaled KKT error has stayed below ``acceptable_tol``
            (and the goal met) for ``acceptable_iter`` accepted iterations in a row, or is
            below it at the last iteration of the budget or where the solve stalls: an
            optimum whose last digits the Riccati sweeps' rounding keeps from ``tol`` is an
            optimum, not a budget stop.
        max_steps: iteration budget (accepted plus rejected).
        barrier_init: the initial barrier parameter ``mu_0``.
        barrier_decrease: ``kappa_mu`` of the barrier update ``min(kappa_mu mu, mu^1.5)``.
        boundary_fraction: ``tau`` of the fraction-to-the-boundary rule
            ``sigma + alpha dsigma >= (1 - tau) sigma`` (and for ``z``). Fixed, not
            IPOPT's ``max(tau_min, 1 - mu)``: slacks that shrink by ``1 - mu`` in one
            step make ``z / sigma`` too large for the Riccati sweep's precision.
        slack_push: slacks start at ``max(-c, slack_push max(1, |c|))``.
        hessian: ``"exact"`` (default): the Hessian of the Lagrangian, falling
            back to Gauss-Newton where its stage blocks are not positive
            definite; ``"gauss-newton"``: without the second derivatives of the
            steps, outputs and constraints (cheaper steps, linear convergence).
        damping: initial LM parameter on the controls, relative to the Gauss-Newton
            curvature scale at the start; divided by 3 after accepted steps,
            multiplied by 10 (from at least ``1e-4`` of the scale) when the line
            search fails.
        max_damping: ends (stalled, or infeasible when the constraints are still
            violated) when the relative damping exceeds it.
        short_step: while the goal is elastic, a step that the boundary rule cuts below
            this fraction makes the next direction's model of the goal term the ``l1``
            majoriser (curvature ``goal_penalty / |h|``), so that it heads for the
            linearised goal as the equality's Newton step does, instead of an LP's step
            that the boundary rule cuts again; a longer step goes back to the penalty's own
            curvature.
        max_backtracks: line-search halvings before the step counts as rejected.
        filter_margin: the filter's margins ``gamma`` and Armijo's fraction.
        goal: how the goal ``h(s_N) = 0`` enters. ``"elastic"`` (default): as the
            exact penalty ``goal_penalty * |h|_1``, each component split as
            ``h = p - n`` with ``p, n > 0`` under the barrier and eliminated in
            closed form (the formulation of IPOPT's restoration phase): a smooth
            terminal cost, so that every linearised subproblem is feasible and a
            damped step is a short one, from any start. The solution is the
            constrained one where the goal multipliers are below the penalty
            (then ``h -> 0`` with ``mu``); if it ends with the goal missed, the
            status is infeasible. ``"equality"``: a hard terminal equality of
            every Riccati solve (Newton's method on the goal, which needs a start
            from which the linearised goal is reachable).
        goal_penalty: the ``l1`` penalty weight of the elastic goal; must exceed the
            goal multipliers' size at the solution.
        goal_switch: the elastic goal becomes an equality once the goal residual's
            largest component is below this, relative to the goal's scale (the state
            units of :class:`Scaling`: how far the start moves from ``q0`` or the goal is
            from it, so that the switch comes at the same stage of a solve in millimetres
            or in kilometres) (Newton's method
            on the equality converges fast once the linearised goal is reachable; the
            elastic penalty's curvature grows as ``1 / mu`` near the goal). A start
            already this close begins with the equality; when no step passes with the
            equality, the goal is elastic again until 100 times closer.
        integrator: the RK4 integrator whose step defines the defects.
        warm_barrier: the smallest barrier parameter a warm start
            (``trajrep.solve(..., warm_start=sol)``) begins with; the previous solve's
            ``mu`` if larger (see :meth:`warm_init`).
        verbose: print one line per iteration, in the columns of IPOPT's log (the
            objective, the primal and dual infeasibility, the complementarity, ``mu``, the
            step, the damping, the step sizes, the backtracks; see ``_log_iteration``), as
            the solve runs (a host callback: a verbose solve is not kept by a persistent
            compilation cache).
    """

    tol: float = 1e-9
    acceptable_tol: float = 1e-6
    acceptable_iter: int = eqx.field(static=True, default=15)
    max_steps: int = eqx.field(static=True, default=1000)
    barrier_init: float = 0.1
    barrier_decrease: float = 0.2
    boundary_fraction: float = 0.995
    slack_push: float = 1e-2
    hessian: Literal["exact", "gauss-newton"] = eqx.field(static=True, default="exact")
    damping: float = 1e-8
    max_damping: float = 1e10
    short_step: float = 1e-2
    max_backtracks: int = eqx.field(static=True, default=12)
    filter_margin: float = 1e-5
    goal: Literal["elastic", "equality"] = eqx.field(static=True, default="elastic")
    goal_penalty: float = 1e3
    goal_switch: float = 0.1
    integrator: RK4 = RK4()
    verbose: bool = eqx.field(static=True, default=False)
    warm_barrier: float = 1e-9

    supports_constraints: ClassVar[bool] = True
    supports_warm_start: ClassVar[bool] = True

    def __check_init__(self):
        check_positive("tol", self.tol)
        check_positive("acceptable_tol", self.acceptable_tol)
        check_int("acceptable_iter", self.acceptable_iter)
        check_int("max_steps", self.max_steps)
        check_positive("barrier_init", self.barrier_init)
        check_fraction("barrier_decrease", self.barrier_decrease)
        check_fraction("boundary_fraction", self.boundary_fraction)
        check_positive("slack_push", self.slack_push)
        check_choice("hessian", self.hessian, ("exact", "gauss-newton"))
        check_nonnegative("damping", self.damping)
        check_positive("max_damping", self.max_damping)
        check_int("max_backtracks", self.max_backtracks)
        check_fraction("filter_margin", self.filter_margin)
        check_choice("goal", self.goal, ("elastic", "equality"))
        check_positive("goal_penalty", self.goal_penalty)
        check_nonnegative("goal_switch", self.goal_switch)
        check_positive("warm_barrier", self.warm_barrier)
        check_instance("integrator", self.integrator, RK4, "trajrep.RK4")

    def check(self, problem: Problem) -> None:
        check_shooting_problem(self, problem)

    # --- the problem's functions on the lifted variables ---------------------------------

    @staticmethod
    def _constraints(problem: Problem) -> Constraints:
        if problem.constraints is not None:
            return problem.constraints
        system = problem.system
        return Constraints(state_dim=system.state_dim, control_dim=system.control_dim)

    def objective(self, problem: Problem, S: Array, U: Array) -> Array:
        """``f = 1/2 sum |R_k(s_k)|^2 + P(u)``: the single-shooting objective where the
        defects vanish."""
        _, R = residual_weights(problem, S)
        return 0.5 * vdot(R, R) + problem.task.penalty(U, problem.control, problem.grid)

    def defects(self, problem: Problem, S: Array, U: Array) -> Array:
        """``d_k = phi(s_k, a_k) - s_{k+1}``, ``(N, n)``."""
        step = self.integrator.step_function(problem)
        a = problem.control.stage_controls(U, problem.grid)
        return jax.vmap(step)(S[:-1], a) - S[1:]

    def inequalities(self, problem: Problem, S: Array, U: Array, row_scale=None) -> Array:
        """``c_k(s_k, u_k)``, ``(N + 1, nc)`` (``<= 0`` feasible), each row times its
        ``row_scale`` if given."""
        c = self._constraints(problem).values(S, U, problem.grid.ts)
        return c if row_scale is None else c * row_scale

    def goal_residual(self, problem: Problem, S: Array) -> Array:
        return self._constraints(problem).terminal(S[-1])

    def lagrangian(self, problem, S, U, lam, nu, z, row_scale=None) -> Array:
        """``L = f + lam . d + nu . h + z . c`` (``c`` scaled by ``row_scale``)."""
        return (
            self.objective(problem, S, U)
            + vdot(lam, self.defects(problem, S, U))
            + vdot(nu, self.goal_residual(problem, S))
            + vdot(z, self.inequalities(problem, S, U, row_scale))
        )

    def kkt(
        self, problem, S, U, sigma, z, lam, nu, barrier=0.0, goal=True, row_scale=None,
        scaling=None,
    ) -> KKT:  # fmt: skip
        """The KKT residuals of the barrier problem with parameter ``barrier`` (0: the
        original problem's); ``goal=False`` leaves the goal residual out of the
        feasibility (the elastic goal's own problem). Measured in the units ``scaling``
        (:class:`Scaling`; default: the problem's own)."""
        if scaling is None:
            scaling = Scaling.ones(S.shape[1], U.shape[1], U.dtype)
        gS, gU = jax.grad(self.lagrangian, argnums=(1, 2))(problem, S, U, lam, nu, z, row_scale)
        stat = jnp.maximum(
            jnp.max(jnp.abs(gS[1:] * scaling.state)), jnp.max(jnp.abs(gU * scaling.control))
        )
        feas = jnp.max(jnp.abs(self.defects(problem, S, U) / scaling.state))
        goal_miss = _max_abs(self._scaled_goal(problem, S, scaling))
        feas = jnp.maximum(feas, jnp.where(goal, goal_miss, 0.0))
        feas = jnp.maximum(feas, _max_abs(self.inequalities(problem, S, U, row_scale) + sigma))
        live = (
            jnp.ones(sigma.shape, bool)
            .at[0]
            .set(jnp.asarray(self._constraints(problem).node_mask(sigma.shape[1])))
        )
        comp = _max_abs(jnp.where(live, sigma * z - barrier, 0.0))
        # IPOPT's s_d: large multipliers make an absolute stationarity test too strict.
        count = lam.size + nu.size + z.size
        s_max = 100.0
        total = (
            jnp.sum(jnp.abs(lam * scaling.state))
            + jnp.sum(jnp.abs(nu * self._goal_scale(problem, scaling)))
            + jnp.sum(jnp.abs(z))
        )
        s_d = jnp.maximum(s_max, total / max(count, 1)) / s_max
        return KKT(stat, feas, comp, s_d)

    def _infeasibility(self, d, h, r, hard, scaling: Scaling):
        """The filter's ``theta``: the l1 norm of the equalities, in the units ``scaling``
        (``h`` already in them; the elastic goal is in the barrier objective instead, while
        ``hard`` is false)."""
        theta = jnp.sum(jnp.abs(d / scaling.state)) + jnp.sum(jnp.abs(r))
        return theta + jnp.where(hard, jnp.sum(jnp.abs(h)), 0.0)

    def _goal_scale(self, problem: Problem, scaling: Scaling) -> Array:
        idx = np.asarray(self._constraints(problem).goal_indices, dtype=int)
        return scaling.state[idx]

    def _scaled_goal(self, problem: Problem, S: Array, scaling: Scaling) -> Array:
        """The goal residual ``h(s_N)`` in the units ``scaling``."""
        return self.goal_residual(problem, S) / self._goal_scale(problem, scaling)

    # --- the Newton direction ------------------------------------------------------------

    def direction(
        self, problem: Problem, S: Array, U: Array, sigma, z, lam, nu, barrier, damping,
        exact: bool | Array = True, hard: bool | Array = True, penalty_hessian=None,
        majorise: bool | Array = False, row_scale=None, scaling=None,
    ) -> Direction:  # fmt: skip
        """The primal-dual Newton direction at ``(S, U, sigma, z, lam, nu)`` for the barrier
        parameter ``barrier``, with the LM ``damping`` on the controls, by one Riccati solve.
        ``exact``: try the exact Hessian of the Lagrangian first; ``hard``: the goal as an
        equality of the Riccati solve (else elastic); ``penalty_hessian``: the control
        penalty's Hessian blocks ``(H, O)`` if known (the penalty is quadratic: its Hessian
        is the same at every point); ``scaling``: the units (:class:`Scaling`) of the
        damping and the elastic goal."""
        dtype = U.dtype
        n, m = S.shape[1], U.shape[1]
        if scaling is None:
            scaling = Scaling.ones(n, m, dtype)
        cons = self._constraints(problem)
        grid = problem.grid
        mass = problem.control.mass_diagonal(grid)
        Fq, P, Q = self.integrator.sample_jacobians(problem, S, U)
        sw, R = residual_weights(problem, S)
        D = output_jacobians(problem, S, sw)
        H, O = penalty_blocks(problem, U) if penalty_hessian is None else penalty_hessian
        g_pen = jax.grad(problem.task.penalty)(U, problem.control, grid)
        d = self.defects(problem, S, U)
        c = cons.values(S, U, grid.ts)
        Cq, Cu = jax.vmap(jax.jacfwd(cons.node_values, argnums=(0, 1)))(S, U, grid.ts)
        w = jnp.ones_like(c) if row_scale is None else row_scale
        c, Cq, Cu = c * w, Cq * w[..., None], Cu * w[..., None]
        mask = jnp.asarray(cons.node_mask(c.shape[1]), dtype)
        Cq = Cq.at[0].multiply(mask[:, None])
        Cu = Cu.at[0].multiply(mask[:, None])
        r = c + sigma
        Sig = z / sigma
        b = barrier / sigma + Sig * r  # the condensed linear term's multiplier
        Cx = jnp.concatenate([Cq, Cu], axis=2)  # (N+1, nc, n+m)
        barrier_curv = jnp.einsum("kci,kc,kcj->kij", Cx, Sig, Cx)
        gq = jnp.einsum("kci,kc->ki", Cq, b)
        gu = g_pen + jnp.einsum("kci,kc->ki", Cu, b)
        # The LM term damping |du~|^2 in the scaled controls u~ = u / D_u.
        Hd = H + (damping * mass)[:, None, None] * jnp.diag(1.0 / scaling.control**2)
        e0 = jnp.zeros_like(S[0])
        ne = len(cons.goal_indices)
        zeros_curv = jnp.zeros((S.shape[0], n + 2 * m, n + 2 * m), dtype)
        base_curv = zeros_curv.at[:, : n + m, : n + m].add(barrier_curv)

        def solve(curv):
            def riccati(gq_, curv_, terminal):
                out = solve_lq_kkt(
                    Fq, P, Q, d, D, R, Hd, O, gu, e0, curv_, gq=gq_, terminal=terminal
                )
                return out

            if not ne:
                dS, dU, lam_new, nu_new = riccati(gq, curv, None)
            else:
                E = jnp.eye(n, dtype=dtype)[np.asarray(cons.goal_indices)]
                h = cons.terminal(S[-1])
                sg = self._goal_scale(problem, scaling)

                def equality():
                    return riccati(gq, curv, (E, h))

                def elastic():
                    # A smooth terminal cost of the last shooting state.
                    _, nu_h, curv_h = elastic_goal(h, barrier, self.goal_penalty)
                    # With ``majorise``, the model's curvature of the goal term is at least
                    # the majoriser's rho / |h| (|h| <= h^2 / (2 |h_0|) + |h_0| / 2): far
                    # from the goal the penalty's own, mu / h^2, is nearly none, and the step
                    # is an LP's, as long as the boundary rule allows; with it, the step
                    # heads for the linearised goal, as the equality's does.
                    major = self.goal_penalty / jnp.maximum(jnp.abs(h), self.goal_switch * sg)
                    model = jnp.where(majorise, jnp.maximum(curv_h, major), curv_h)
                    curv_e = curv.at[-1, :n, :n].add(E.T @ (model[:, None] * E))
                    dS, dU, lam_new, _ = riccati(gq.at[-1].add(E.T @ nu_h), curv_e, None)
                    return dS, dU, lam_new, nu_h + curv_h * (E @ dS[-1])

                dS, dU, lam_new, nu_new = jax.lax.cond(jnp.asarray(hard), equality, elastic)
            ok = jnp.all(jnp.isfinite(dU)) & jnp.all(jnp.isfinite(dS))
            return dS, dU, lam_new, nu_new, ok

        def gauss_newton():
            return solve(base_curv)

        if self.hessian == "exact":

            def exact_step():
                curv = base_curv + lagrangian_curvature(problem, self.integrator, S, U, lam, R)
                Hc = jax.vmap(
                    jax.hessian(lambda q, u, t, zk: vdot(zk, cons.node_values(q, u, t)), (0, 1))
                )(S, U, grid.ts, (z * w).at[0].multiply(mask))
                Hqq, Hqu = Hc[0]
                _, Huu = Hc[1]
                block = jnp.concatenate(
                    [jnp.concatenate([Hqq, Hqu], 2), jnp.concatenate([Hqu.swapaxes(1, 2), Huu], 2)],
                    1,
                )
                curv = curv.at[:, : n + m, : n + m].add(block)
                out = solve(curv)
                return jax.lax.cond(out[-1], lambda: out, gauss_newton), out[-1]

            (dS, dU, lam_new, nu_new, ok), used_exact = jax.lax.cond(
                jnp.asarray(exact), exact_step, lambda: (gauss_newton(), jnp.asarray(False))
            )
        else:
            dS, dU, lam_new, nu_new, ok = gauss_newton()
            used_exact = jnp.asarray(False)
        Cdx = jnp.einsum("kci,ki->kc", Cq, dS) + jnp.einsum("kci,ki->kc", Cu, dU)
        dsigma = -r - Cdx
        dz = barrier / sigma - z + Sig * r + Sig * Cdx
        # Rows that do not exist (node 0's state rows): sigma = 1, z = mu stay put there.
        live = jnp.ones_like(c).at[0].set(mask)
        return Direction(dS, dU, dsigma * live, dz * live, lam_new, nu_new, used_exact)

    # --- the protocol --------------------------------------------------------------------

    def _slacks(self, c, mask):
        push = self.slack_push * jnp.maximum(1.0, jnp.abs(c))
        sigma = jnp.maximum(-c, push)
        return sigma.at[0].set(jnp.where(mask, sigma[0], 1.0))

    def init(self, problem, p0):
        dtype = p0.dtype
        cons = self._constraints(problem)
        S0 = self.integrator.rollout(problem, p0)
        scaling = Scaling.of(cons, S0, p0)
        # IPOPT's gradient-based scaling: each inequality row (per node) times
        # min(1, 100 / |grad c|_inf) at the start, so that rows in other units (an obstacle's
        # r^2 - |p - c|^2 at a kilometre's scale) enter the KKT tests and the filter alike.
        # The barrier problem's solution is the same (log(w sigma) = log w + log sigma).
        Cq0, Cu0 = jax.vmap(jax.jacfwd(cons.node_values, argnums=(0, 1)))(S0, p0, problem.grid.ts)
        # (The gradient with respect to the scaled variables.)
        gmax = jnp.maximum(
            jnp.max(jnp.abs(Cq0 * scaling.state), axis=-1, initial=0.0),
            jnp.max(jnp.abs(Cu0 * scaling.control), axis=-1, initial=0.0),
        )
        row_scale = jnp.where(gmax > 100.0, 100.0 / jnp.where(gmax > 100.0, gmax, 1.0), 1.0)
        mask = jnp.asarray(cons.node_mask(row_scale.shape[1]))
        # Node 0's state rows do not exist (q0 is given): their value -1, slack 1, stay so.
        row_scale = row_scale.at[0].set(jnp.where(mask, row_scale[0], 1.0))
        c0 = cons.values(S0, p0, problem.grid.ts) * row_scale
        sigma0 = self._slacks(c0, mask)
        mu0 = jnp.asarray(self.barrier_init, dtype)
        point = PrimalDual(
            states=S0,
            slacks=sigma0,
            multipliers=mu0 / sigma0,
            defect_multipliers=jnp.zeros_like(S0[1:]),
            goal_multipliers=jnp.zeros((len(cons.goal_indices),), dtype),
            barrier=mu0,
            row_scale=row_scale,
            scaling=scaling,
        )
        return self._start(problem, p0, point)

    def warm_init(self, problem, p0, previous: PrimalDual):
        """``init`` from a previous solve's primal-dual point (:attr:`Solution.solver_state`):
        its shooting states (``s_0`` set to this problem's ``q0``), slacks, multipliers, row
        scale and units; the barrier parameter at least ``warm_barrier``, the multipliers
        ``z`` at least ``warm_barrier / sigma`` (so that a constraint that the change makes
        active can take its multiplier without the boundary rule cutting the step), the
        filter and the damping new."""
        dtype = p0.dtype
        mu0 = jnp.maximum(jnp.asarray(previous.barrier, dtype), self.warm_barrier)
        sigma = jnp.asarray(previous.slacks, dtype)
        point = PrimalDual(
            states=jnp.asarray(previous.states, dtype).at[0].set(problem.q0.astype(dtype)),
            slacks=sigma,
            multipliers=jnp.maximum(jnp.asarray(previous.multipliers, dtype), mu0 / sigma),
            defect_multipliers=jnp.asarray(previous.defect_multipliers, dtype),
            goal_multipliers=jnp.asarray(previous.goal_multipliers, dtype),
            barrier=mu0,
            row_scale=jnp.asarray(previous.row_scale, dtype),
            scaling=jax.tree.map(lambda x: jnp.asarray(x, dtype), previous.scaling),
        )
        # The previous solution met its goal, so the linearised goal is reachable from it:
        # Newton's method on the goal equality from the start (elastic again if no step
        # passes, as after any switch).
        return self._start(problem, p0, point, hard=True)

    def check_warm_start(self, problem: Problem, previous) -> None:
        """``previous`` is a :class:`PrimalDual` of this problem's shapes."""
        if not isinstance(previous, PrimalDual):
            raise TypeError(
                "trajrep.solve: warm_start's solver_state must come from an InteriorPoint "
                f"solve (a PrimalDual); got {type(previous).__name__}"
            )
        cons = self._constraints(problem)
        S = jax.ShapeDtypeStruct((problem.grid.num_steps + 1, problem.system.state_dim), float)
        rows = jax.eval_shape(cons.values, S, problem.u0, problem.grid.ts).shape
        want = {
            "states": S.shape,
            "slacks": rows,
            "multipliers": rows,
            "goal_multipliers": (len(cons.goal_indices),),
        }
        for name, shape in want.items():
            got = tuple(jnp.shape(getattr(previous, name)))
            if got != shape:
                raise ValueError(
                    f"trajrep.solve: warm_start does not fit this problem: its solver_state."
                    f"{name} has shape {got}, this problem needs {shape} (the same system, "
                    "number of steps, constraint rows and goal components)"
                )

    def solver_state(self, problem, p, state) -> PrimalDual:
        return PrimalDual(
            states=state.S,
            slacks=state.sigma,
            multipliers=state.z,
            defect_multipliers=state.lam,
            goal_multipliers=state.nu,
            barrier=state.barrier,
            row_scale=state.row_scale,
            scaling=state.scaling,
        )

    def _start(self, problem, p0, point: PrimalDual, hard: bool = False):
        """The state at the primal-dual ``point`` (a cold or a warm start); ``hard``: the
        goal an equality from the start."""
        dtype = p0.dtype
        cons = self._constraints(problem)
        S0, sigma0, z0 = point.states, point.slacks, point.multipliers
        lam0, nu0, mu0 = point.defect_multipliers, point.goal_multipliers, point.barrier
        row_scale, scaling = point.row_scale, point.scaling
        f0 = self.objective(problem, S0, p0)
        c0 = cons.values(S0, p0, problem.grid.ts) * row_scale
        # Damping scale: the Gauss-Newton curvature of the objective per unit (scaled)
        # control.
        D = output_jacobians(problem, S0, residual_weights(problem, S0)[0])
        H, O = penalty_blocks(problem, p0)
        mass = problem.control.mass_diagonal(problem.grid)
        su = scaling.control
        scale = jnp.sum((D * scaling.state) ** 2) + jnp.sum(jnp.abs(H * su[:, None] * su))
        scale = scale / jnp.sum(mass) / p0.shape[1]
        scale = jnp.where(jnp.isfinite(scale) & (scale > 0), scale, 1.0)
        h0 = self._scaled_goal(problem, S0, scaling)
        hard0 = jnp.asarray(self.goal == "equality" or hard) | (_max_abs(h0) <= self.goal_switch)
        d0 = self.defects(problem, S0, p0)
        mask = jnp.asarray(cons.node_mask(sigma0.shape[1]))
        live = jnp.ones_like(sigma0, dtype=bool).at[0].set(mask)
        theta0 = self._infeasibility(d0, h0, jnp.where(live, c0 + sigma0, 0.0), hard0, scaling)
        size = _FILTER_SIZE
        theta_max = 1e4 * jnp.maximum(1.0, theta0)
        kkt0 = self.kkt(
            problem, S0, p0, sigma0, z0, lam0, nu0, row_scale=row_scale, scaling=scaling
        )
        error0 = kkt0.error()
        state = _IPState(
            S=S0,
            sigma=sigma0,
            z=z0,
            lam=lam0,
            nu=nu0,
            barrier=mu0,
            f=f0,
            damping=jnp.asarray(self.damping, dtype) * scale,
            scale=scale,
            filter_theta=jnp.full((size,), jnp.inf, dtype).at[0].set(theta_max),
            filter_phi=jnp.full((size,), jnp.inf, dtype).at[0].set(-jnp.inf),
            filter_count=jnp.asarray(0, jnp.int32),
            acceptable_count=jnp.asarray(0, jnp.int32),
            error=error0,
            infeasibility=theta0,
            hard=hard0,
            majorise=jnp.asarray(False),
            row_scale=row_scale,
            scaling=scaling,
            switch_at=jnp.asarray(self.goal_switch, dtype),
            penalty_H=H,
            penalty_O=O,
            iteration=jnp.asarray(0, jnp.int32),
            reason=jnp.asarray(RUNNING, jnp.int32),
        )
        if self.verbose:
            jax.debug.callback(lambda: print(_LOG_HEADER, flush=True), ordered=True)
            _log_iteration(0, f0, kkt0, mu0)
        return state, Report(f0, True, 2)

    def step(self, problem, U, state):
        dtype = U.dtype
        cons = self._constraints(problem)
        S, sigma, z, mu = state.S, state.sigma, state.z, state.barrier
        k = state.iteration
        mask = jnp.asarray(cons.node_mask(sigma.shape[1]))
        live = jnp.ones_like(sigma, dtype=bool).at[0].set(mask)
        dirn = self.direction(
            problem, S, U, sigma, z, state.lam, state.nu, mu, state.damping, k > 0, state.hard,
            (state.penalty_H, state.penalty_O), state.majorise, state.row_scale, state.scaling,
        )  # fmt: skip
        finite = jnp.all(jnp.isfinite(dirn.dU)) & jnp.all(jnp.isfinite(dirn.dz))
        # Fraction to the boundary: sigma and z stay positive.
        tau = self.boundary_fraction
        alpha_p = _max_step(sigma, dirn.dsigma, tau, live)
        alpha_z = _max_step(z, dirn.dz, tau, live)

        hard = state.hard
        scaling = state.scaling

        def elastic_term(S_):
            h_ = self.goal_residual(problem, S_)
            return jnp.where(hard, 0.0, jnp.sum(elastic_goal(h_, mu, self.goal_penalty)[0]))

        def barrier_objective(f_, sig, S_):
            return f_ - mu * jnp.sum(jnp.where(live, jnp.log(sig), 0.0)) + elastic_term(S_)

        f, phi = state.f, barrier_objective(state.f, sigma, S)
        theta = state.infeasibility
        gS, gU = jax.grad(self.objective, argnums=(1, 2))(problem, S, U)
        gS = gS + jax.grad(elastic_term)(S)
        slope = vdot(gS, dirn.dS) + vdot(gU, dirn.dU)
        slope = slope - mu * jnp.sum(jnp.where(live, dirn.dsigma / sigma, 0.0))
        gam = self.filter_margin
        filt_t, filt_p = state.filter_theta, state.filter_phi

        def trial(alpha):
            S_t = S + alpha * dirn.dS
            U_t = U + alpha * dirn.dU
            sig_t = jnp.where(live, sigma + alpha * dirn.dsigma, 1.0)
            f_t = self.objective(problem, S_t, U_t)
            d_t = self.defects(problem, S_t, U_t)
            h_t = self._scaled_goal(problem, S_t, scaling)
            c_t = self.inequalities(problem, S_t, U_t, state.row_scale)
            r_t = jnp.where(live, c_t + sig_t, 0.0)
            theta_t = self._infeasibility(d_t, h_t, r_t, hard, scaling)
            phi_t = barrier_objective(f_t, sig_t, S_t)
            ok_finite = jnp.isfinite(phi_t) & jnp.isfinite(theta_t)
            in_filter = jnp.all((theta_t <= (1 - gam) * filt_t) | (phi_t <= filt_p - gam * filt_t))
            # f-type (switching condition): a descent step large against theta.
            f_type = (slope < 0) & (alpha * (-slope) ** 2.3 > theta**1.1)
            armijo = phi_t <= phi + 1e-4 * alpha * slope
            vs_current = (theta_t <= (1 - gam) * theta) | (phi_t <= phi - gam * theta)
            ok = ok_finite & in_filter & jnp.where(f_type, armijo, vs_current)
            return ok, f_type, (S_t, U_t, sig_t, f_t, theta_t)

        def search_cond(carry):
            j, ok = carry[0], carry[1]
            return (~ok) & (j < self.max_backtracks)

        def search_body(carry):
            j = carry[0]
            alpha = alpha_p * 0.5**j
            ok, f_type, point = trial(alpha)
            return j + 1, ok, f_type, alpha, point

        point0 = (S, U, sigma, f, theta)
        j, good, f_type, alpha, point = jax.lax.while_loop(
            search_cond,
            search_body,
            (jnp.asarray(0), jnp.asarray(False), jnp.asarray(False), alpha_p, point0),
        )
        good = good & finite
        S_t, U_t, sig_t, f_t, theta_t = point
        az = jnp.minimum(alpha_z, 1.0)
        z_t = jnp.where(live, z + az * dirn.dz, mu)
        # IPOPT's safeguard: z stays within a factor kappa_sigma = 1e10 of mu / sigma.
        z_t = jnp.clip(z_t, mu / (1e10 * sig_t), 1e10 * mu / sig_t)
        lam_t = state.lam + alpha * (dirn.lam - state.lam)
        nu_t = state.nu + alpha * (dirn.nu - state.nu)
        grow = good & ~f_type
        # Entry 0 is the fixed theta_max; the others are reused in turn once all are taken
        # (the filter is reset at every barrier update, so it rarely fills).
        slot = 1 + state.filter_count % (_FILTER_SIZE - 1)
        filt_t = jnp.where(grow, filt_t.at[slot].set((1 - gam) * theta), filt_t)
        filt_p = jnp.where(grow, filt_p.at[slot].set(phi - gam * theta), filt_p)
        filter_count = state.filter_count + grow.astype(jnp.int32)

        S_n = jnp.where(good, S_t, S)
        U_n = jnp.where(good, U_t, U)
        sig_n = jnp.where(good, sig_t, sigma)
        z_n = jnp.where(good, z_t, z)
        lam_n = jnp.where(good, lam_t, state.lam)
        nu_n = jnp.where(good, nu_t, state.nu)
        f_n = jnp.where(good, f_t, f)
        theta_n = jnp.where(good, theta_t, theta)
        damping = jnp.where(
            good,
            state.damping / 3.0,
            jnp.maximum(10.0 * state.damping, 1e-4 * state.scale),
        )
        # The barrier problem solved to 10 mu: lower mu, start a new filter.
        kkt_own = self.kkt(
            problem, S_n, U_n, sig_n, z_n, lam_n, nu_n, 0.0, goal=hard, row_scale=state.row_scale,
            scaling=scaling,
        )  # fmt: skip
        comp_mu = _max_abs(jnp.where(live, sig_n * z_n - mu, 0.0))
        kkt_mu = eqx.tree_at(lambda t: t.complementarity, kkt_own, comp_mu)
        h_n = self._scaled_goal(problem, S_n, scaling)
        goal_miss = _max_abs(h_n)
        error = jnp.maximum(kkt_own.error(), goal_miss)
        level = error <= self.acceptable_tol  # (the goal residual included, hard or elastic)
        mu_min = self.tol / 10.0
        update = good & (kkt_mu.error() <= 10.0 * mu) & (mu > mu_min)
        mu_n = jnp.where(
            update, jnp.maximum(mu_min, jnp.minimum(self.barrier_decrease * mu, mu**1.5)), mu
        )
        # Close to the goal: the goal becomes an equality (Newton's method on it converges
        # fast where the elastic penalty's curvature grows as 1 / mu). If no step passes
        # with the hard goal (its linearisation is not reachable from here), back to the
        # elastic goal, which switches again only 100 times closer.
        switch = good & ~hard & (goal_miss <= state.switch_at)
        # (Not at the acceptable level: there a rejected step is rounding's, not the goal's.)
        revert = ~good & hard & (self.goal == "elastic") & ~level
        hard_n = (hard | switch) & ~revert
        h_now = self._scaled_goal(problem, S, scaling)
        theta_n = jnp.where(switch, theta_n + jnp.sum(jnp.abs(h_n)), theta_n)
        theta_n = jnp.where(revert, theta_n - jnp.sum(jnp.abs(h_now)), theta_n)
        switch_at = jnp.where(revert, 1e-2 * state.switch_at, state.switch_at)
        size = filt_t.shape[0]
        fresh_t = jnp.full((size,), jnp.inf, dtype).at[0].set(state.filter_theta[0])
        fresh_p = jnp.full((size,), jnp.inf, dtype).at[0].set(-jnp.inf)
        reset = update | switch | revert
        filt_t = jnp.where(reset, fresh_t, filt_t)
        filt_p = jnp.where(reset, fresh_p, filt_p)
        filter_count = jnp.where(reset, 0, filter_count)
        converged = good & (error <= self.tol)
        # IPOPT's acceptable level: the KKT error below acceptable_tol (and the goal met) for
        # acceptable_iter iterations in a row, or at the last iteration of the budget.
        # A solve that stalls (the damping past max_damping) at a point of the acceptable
        # level has converged to it too: no step can improve on the rounding there.
        count = jnp.where(good & level, state.acceptable_count + 1, 0)
        last = k + 1 >= self.max_steps
        stuck = damping > self.max_damping * state.scale
        acceptable = (count >= self.acceptable_iter) | ((last | stuck) & level)
        # Infeasible: stuck while violating the constraints, or the elastic problem solved
        # with the goal missed (its multipliers reached the penalty; a goal the penalty can
        # reach has h -> 0 with mu). Solved means: the barrier problem solved to 10 mu on
        # the update to the smallest barrier, or at the smallest barrier to sqrt(tol). Not
        # to tol: with many bounds active z / sigma ~ 1 / mu, and the KKT error at the
        # smallest mu stalls above tol, by how much depends on the machine's floating-point
        # kernels; a goal missed by more than sqrt(tol) is no rounding matter.
        loose = jnp.sqrt(self.tol)
        missed = ~hard & (goal_miss > loose)
        infeasible = stuck & (jnp.maximum(kkt_own.feasibility, goal_miss) > loose)
        infeasible = infeasible | (missed & update & (mu_n <= mu_min))
        infeasible = infeasible | (missed & good & (mu <= mu_min) & (kkt_own.error() <= loose))
        reason = jnp.select(
            [converged, ~jnp.isfinite(f_n), acceptable, infeasible, stuck],
            [
                StopReason.KKT,
                StopReason.NONFINITE,
                StopReason.ACCEPTABLE,
                StopReason.INFEASIBLE,
                StopReason.DAMPING,
            ],
            default=RUNNING,
        ).astype(jnp.int32)
        if self.verbose:
            _log_iteration(
                k + 1, f_n, kkt_own, mu, jnp.max(jnp.abs(dirn.dU), initial=0.0),
                state.damping / state.scale, alpha, az, j, good, hard, dirn.exact,
            )  # fmt: skip
        state = _IPState(
            S=S_n,
            sigma=sig_n,
            z=z_n,
            lam=lam_n,
            nu=nu_n,
            barrier=mu_n,
            f=f_n,
            damping=damping,
            scale=state.scale,
            filter_theta=filt_t,
            filter_phi=filt_p,
            filter_count=filter_count,
            acceptable_count=count.astype(jnp.int32),
            error=error,
            infeasibility=theta_n,
            hard=hard_n,
            # A step the boundary rule cut to a sliver: the elastic goal's model was an
            # LP's; the next one is the majoriser's (back to the penalty's after a long step).
            majorise=jnp.where(good, alpha_p < self.short_step, state.majorise),
            row_scale=state.row_scale,
            scaling=scaling,
            switch_at=switch_at,
            penalty_H=state.penalty_H,
            penalty_O=state.penalty_O,
            iteration=k + 1,
            reason=reason,
        )
        return U_n, state, Report(f_n, good, 2 + j)

    def terminate(self, problem, p, state):
        return state.reason != RUNNING, state.reason

    def postprocess(self, problem, p, state):
        """The control, put back inside its bounds (it can overshoot them by the
        feasibility tolerance; the interior-point slacks cannot), as IPOPT does."""
        cons = self._constraints(problem)
        return jnp.clip(p, cons.u_lower.astype(p.dtype), cons.u_upper.astype(p.dtype))


_LOG_HEADER = (
    "iter    objective    inf_pr   inf_du   compl   lg(mu)  ||du||  lg(rg) alpha_pr alpha_du"
    "  ls  flags"
)


def _log_iteration(
    k, f, kkt, mu, step=jnp.nan, damping=jnp.nan, alpha=jnp.nan, alpha_z=jnp.nan, backtracks=0,
    accepted=True, hard=False, exact=False,
) -> None:  # fmt: skip
    """One line of the ``verbose`` log, in the columns of IPOPT's: the iteration, the
    objective, the primal infeasibility (defects, goal, ``c + sigma``), the scaled dual
    infeasibility, the complementarity, ``log10 mu``, the largest control step, ``log10``
    of the relative damping (IPOPT's regularisation), the step sizes, the backtracks, and
    flags: ``r`` rejected, ``g`` the goal an equality (else elastic), ``e`` the exact
    Hessian (else Gauss-Newton)."""
    jax.debug.callback(
        _print_row, k, f, kkt.feasibility, kkt.stationarity / kkt.dual_scale,
        kkt.complementarity, mu, step, damping, alpha, alpha_z, backtracks, accepted, hard,
        exact, ordered=True,
    )  # fmt: skip


def _print_row(k, f, pr, du, cp, mu, step, rg, ap, az, j, accepted, hard, exact) -> None:
    flags = ("" if accepted else "r") + ("g" if hard else "") + ("e" if exact else "")
    lg = lambda x: f"{np.log10(x):6.1f}" if np.isfinite(x) and x > 0 else "     -"  # noqa: E731
    num = lambda x: f"{float(x):8.2e}" if np.isfinite(x) else "       -"  # noqa: E731
    print(
        f"{int(k):4d} {float(f):14.7e} {num(pr)} {num(du)} {num(cp)} {lg(mu)} {num(step)} "
        f"{lg(rg)} {num(ap)} {num(az)} {int(j):3d}  {flags}",
        flush=True,
    )


_FILTER_SIZE = 64
"""Entries of the line search's filter (a fixed size, whatever ``max_steps``)."""


def elastic_goal(h: Array, barrier: Array, penalty: Array) -> tuple[Array, Array, Array]:
    """The barrier-smoothed ``l1`` penalty of a goal residual, elementwise.

    ``phi(h) = min { rho (p + n) - mu (log p + log n) : p - n = h, p, n > 0 }``; the
    minimiser in closed form (the positive root of ``2 rho n^2 + 2 (rho h - mu) n - mu h
    = 0``, written without cancellation). Returns ``(phi, phi', phi'')``: the value, the
    goal multiplier ``nu = rho - mu / p`` and its derivative; ``phi -> rho |h|`` as
    ``mu -> 0``.
    """
    a = jnp.abs(h)
    b = penalty * a - barrier
    root = jnp.sqrt(b * b + 2.0 * penalty * barrier * a)
    # The smaller of p and n (n for h > 0): mu |h| / (b + root) = (root - b) / (2 rho),
    # the first form where b > 0 (no cancellation), the second elsewhere.
    safe = jnp.where(b > 0, b + root, 1.0)
    small = jnp.where(b > 0, barrier * a / safe, (root - b) / (2.0 * penalty))
    big = small + a
    value = penalty * (small + big) - barrier * (jnp.log(small) + jnp.log(big))
    nu_abs = penalty - barrier / big  # the multiplier's size; its sign is h's
    # d nu / dh = (mu / big^2) d big / d|h|, with d small / d|h| from the quadratic
    # (its denominator is 2 root > 0).
    dsmall = (barrier - 2.0 * penalty * small) / (4.0 * penalty * small + 2.0 * b)
    curv = barrier / big**2 * (1.0 + dsmall)
    return value, jnp.sign(h) * nu_abs, curv


def _max_abs(x: Array) -> Array:
    return jnp.max(jnp.abs(x), initial=0.0) if x.size else jnp.zeros((), x.dtype)


def _max_step(x: Array, dx: Array, tau: Array, live: Array) -> Array:
    """The largest ``alpha`` in ``(0, 1]`` with ``x + alpha dx >= (1 - tau) x``."""
    ratio = jnp.where(live & (dx < 0), -tau * x / jnp.where(dx < 0, dx, -1.0), jnp.inf)
    return jnp.minimum(1.0, jnp.min(ratio, initial=jnp.inf))
