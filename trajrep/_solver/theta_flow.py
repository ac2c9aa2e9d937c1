"""The paper's θ-flow (13): ``dp/dθ = -γ J#(p) e_T(p)``, as a diffrax ODE.

Along the flow ``de_T/dθ = J dp/dθ = -γ e_T`` exactly (the decay law (11)),
because ``J`` is the exact derivative of the discrete error and ``J#`` an
exact right inverse in the control's own L2 geometry; only the θ
integrator's error remains.

Why the stop rules. Along its path the flow is the L2 steepest-descent curve
of ``e_T`` (K1: ``dp/dθ ∝ -alpha``), run at the speed ``γ e_T / ||alpha||^2``
that makes the decay law hold. That speed is what makes its end hard:

* On a tracking problem (non-admissible ``y_d``) the error saturates at
  ``e* > 0`` while ``||alpha|| -> 0``; the undamped speed blows up in finite
  θ. We use the singularity-robust inverse ``alpha (Gamma + eps^2 I)^{-1}``
  with ``eps^2 = damping * kappa_0 * e_T``, ``kappa_0 = mean eig Gamma(u_0) /
  e_T(0)``: scale-free, in proportion on a zero-residual problem (where
  ``||alpha||^2 ~ e_T``) and dominant as ``||alpha||^2 / e_T -> 0``. It
  realises the rate ``γ rho``, ``rho = 1^T Gamma (Gamma + eps^2)^{-1} e /
  1^T e`` in ``(0, 1]``.
* The flow turns stiff as ``||alpha||^2 / e_T`` falls (its stiffness is about
  ``γ e_T λ_max(H) / ||alpha||^2``, ``H`` the Gauss-Newton Hessian), on
  reproduction problems too through the conditioning of ``H``. An explicit
  adaptive solver (Tsit5, the paper's ode45) follows the exponential stretch
  with few steps, then needs ever smaller ``Δθ``. The linearly implicit θ
  integrator (:class:`~trajrep.RosenbrockW`, module
  :mod:`trajrep._solver.rosenbrock`) takes exactly that stiff part as its ``W``,
  solved in O(N) by the Riccati recursion, and follows the flow to its end.

Stops, each with its own status and reason (:class:`~trajrep.StopReason`):
``CONVERGED`` at ``target_atol + target_rtol e_T(0)`` (``TARGET``);
``SATURATED`` when the error no longer follows the decay law (11): the damped
flow's rate ``rho < saturation`` (``RATE``), the last step's realised rate below
``saturation`` times the law's (``STEP_RATE``), or a lag behind the law of more
than ``law_tolerance`` in log units (``LAW``) -- unless the Gauss-Newton model at the end
still removes ``reachable_fraction`` of the error (a lower error is reachable to first
order: the flow slowed down on the way there, it is not at a plateau), which is
``STALLED`` (``STOPPED_SHORT``); ``UNRESOLVED`` when the discrete
error and a finer re-integration of the same control part by more than
``grid_tolerance`` (``GRID``: lower discrete errors would come from a control
that exploits the grid; checked every ``grid_check_every`` accepted steps);
``STALLED`` when an explicit solver's adaptive ``Δθ`` must fall below
``dtheta_min / γ`` (``STEP_FLOOR``); ``DIVERGED`` on non-finite values
(``NONFINITE``) or an error above ``divergence * e_T(0)`` (``GROWTH``);
``MAX_STEPS`` on the step budget (``BUDGET``) and ``THETA_MAX`` at the θ
horizon (``HORIZON``). The explicit path has the paper's rules only (no grid or
step-rate rule), so that its runs stay as they were. The well-posed alternative
that reaches the optimum of a tracking problem is a penalised task map with
:class:`trajrep.GaussNewton` or :class:`trajrep.MultipleShooting`.
"""

from __future__ import annotations

import math

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array

from .._checks import (
    INTEGRATOR,
    check_fraction,
    check_instance,
    check_int,
    check_nonnegative,
    check_number,
    check_positive,
)
from .._integrate import RK4, AbstractIntegrator
from .._jacobian import Linearisation, linearise, pseudo_inverse
from .._problem import Problem
from .._solution import Solution, StopReason, build_solution
from ._base import AbstractSolver
from .gauss_newton import GaussNewton
from .rosenbrock import FlowModel, RosenbrockW, fraction_realised, output_error_norm

_SOLVER = "a diffrax solver (e.g. trajrep.RosenbrockW() or diffrax.Tsit5())"

_MODEL_DAMPING = 1e-8
"""The damping of the Gauss-Newton step that tests a saturation stop, relative to the model's
curvature along the gradient: enough to keep the step finite where a sample barely moves the
output, small against every direction the target needs."""

_SATURATION_RULES = (StopReason.RATE, StopReason.LAW, StopReason.STEP_RATE)


def _stages(solver) -> int:
    """Vector-field evaluations per attempted step (FSAL counted once)."""
    tableau = getattr(solver, "tableau", None)
    if tableau is None:
        return 1
    n = len(tableau.c) + 1
    return n - 1 if tableau.fsal else n


class _Integration(eqx.Module):
    """What the θ-flow keeps of a diffrax solve: the saved ``ts`` / ``ys`` (history
    first, the end last), the step counts and the integrator's result."""

    ts: tuple
    ys: tuple
    stats: dict
    result: diffrax.RESULTS

    @classmethod
    def of(cls, sol: diffrax.Solution) -> _Integration:
        stats = {k: jnp.asarray(sol.stats[k], jnp.int32) for k in _STAT_KEYS}
        return cls(tuple(sol.ts), tuple(sol.ys), stats, sol.result)

    @classmethod
    def at_start(cls, errors0: Array, y0: dict, max_steps: int, dtype) -> _Integration:
        """No step taken (the start already meets the target): the history holds
        θ = 0 only, padded with ``inf`` as diffrax pads unused saves."""
        hist_t = jnp.full((max_steps + 1,), jnp.inf, dtype).at[0].set(0.0)
        hist_e = jnp.full((max_steps + 1, errors0.shape[0]), jnp.inf, dtype).at[0].set(errors0)
        end = jax.tree_util.tree_map(lambda a: a[None], y0)
        stats = {k: jnp.zeros((), jnp.int32) for k in _STAT_KEYS}
        ts = (hist_t, jnp.zeros((1,), dtype))
        return cls(ts, (hist_e, end), stats, diffrax.RESULTS.successful)


_STAT_KEYS = ("num_steps", "num_accepted_steps", "num_rejected_steps")


def _flow_solution(problem, p, lin, lin0, sol, theta_end, reason, stages, extra) -> Solution:
    """The :class:`Solution` of a θ integration ``sol`` (its history first, its end last)
    ending at ``p``, with ``lin`` / ``lin0`` the final and initial linearisations.

    Evaluations count rollout + adjoint: ``stages`` per attempted step, plus the initial
    and final linearisations and ``extra`` (the test of a saturation stop).
    """
    theta_hist, _ = sol.ts
    error_hist, _ = sol.ys
    stats = sol.stats
    return build_solution(
        problem,
        p,
        lin.errors,
        lin.states,
        progress=theta_hist,
        error_history=error_hist,
        error_initial=lin0.errors,
        progress_final=theta_end,
        reason=reason,
        num_steps=stats["num_accepted_steps"],
        num_rejected=stats["num_rejected_steps"],
        num_evaluations=stages * stats["num_steps"] + 2 + extra,
        progress_label="theta",
    )


class ThetaFlow(AbstractSolver):
    """The Jacobian pseudo-inverse θ-flow (13), the paper's algorithm.

    The θ integrator is a diffrax solver over the flattened control: by default
    :class:`~trajrep.RosenbrockW` (ROS34PW2, adaptive), linearly implicit, which runs
    the flow to its end; or the paper's explicit ``diffrax.Tsit5()`` (like MATLAB's
    ode45), which stops where the flow turns stiff. The paper's four computation
    classes (Sec. 4) are a fixed ``dtheta`` (classes 1 and 2: ``RosenbrockW("euler")``
    or the explicit ``diffrax.Euler()``) or an adaptive solver (classes 3 and 4), each
    on a parametric or non-parametric control (the problem's ``control``).

    Attributes:
        gamma: decay rate ``γ > 0`` of the error along θ, eq. (11). The flow depends on
            ``γθ`` alone, so γ only sets the unit of θ (and of ``dtheta``,
            ``theta_max``): the default 1 counts θ in e-folds of ``e_T``; the paper's
            simulations use 3 and 4 (``trajrep.paper.simulation(k).solver()``).
        theta_solver: the θ integrator: :class:`~trajrep.RosenbrockW` (default) or an
            explicit diffrax solver (the paper's: ``diffrax.Tsit5()``, ``diffrax.Euler()``).
        dtheta: fixed Δθ; ``None`` means adaptive (a ``PIDController``).
        rtol, atol: tolerances of the adaptive θ integrator; ``None``: ``3e-3`` on the
            output-space error of :class:`~trajrep.RosenbrockW` (relative to the
            residual; no ``atol``), ``1e-6`` with ``stop_rules=False`` (the form to
            differentiate: see Gradients), ``1e-6`` / ``1e-9`` for an explicit solver.
        dtheta_min: the solve ends as stalled when the adaptive ``Δθ`` must fall below
            ``dtheta_min / γ`` (one step would lower ``e_T`` by less than a fraction
            ``dtheta_min``). ``"auto"`` (default): ``0.01`` for an explicit solver,
            none for a linearly implicit one; ``None``: none.
        damping: ``eps^2 / (kappa_0 e_T)``, the singularity-robust damping
            relative to the initial ratio ``kappa_0`` of ``mean eig Gamma`` to ``e_T``.
        saturation: the ``rho`` (and, for a linearly implicit step, the last step's
            realised fraction of the law's rate) below which the solve ends as saturated.
        reachable_fraction: a saturation stop (``rate``, ``step_rate``, ``law``) is tested:
            when the Gauss-Newton step at the final control is predicted to remove at least
            this fraction of ``sum(e_T)``, the target is reachable to first order and the
            flow only slowed down on its way (stiffness, too much damping): the solve ends
            ``STALLED`` (``STOPPED_SHORT``), not saturated. At a plateau of a non-admissible
            task the model removes a small part of the error. ``None``: no test. (The model's
            products come from forward-mode autodiff of the rollout: the test needs
            :class:`~trajrep.RK4`; with another integrator a saturation stop is not tested.)
        law_tolerance: the solve also ends as saturated when
            ``log(e_T / (e_T(0) exp(-γθ))) > law_tolerance``: the error no longer
            follows the decay law (11) (not used by a linearly implicit step with a
            fixed ``dtheta``, which follows its own discrete law).
        target_rtol, target_atol: the solve ends as converged when
            ``sum(e_T) <= target_atol + target_rtol * sum(e_T(0))``; ``target_atol``
            ``None`` (default) means ``1e-20 * max(1/2 ∫ y_d^T W y_d dt, e_T(0))``, a
            residual of ``1e-10`` on the task's own scale (so that a start at the
            exact solution ends converged).
        grid_tolerance: a linearly implicit flow ends as unresolved before the discrete
            tracking error and a re-integration with ``grid_substeps`` RK4 steps per
            interval part by more than this fraction (``None``: never): it stops once
            they part by half of it, checked every ``grid_check_every`` accepted steps
            and at the end.
        theta_max: the θ horizon; ``None`` means ``2 ln(1/target_rtol) / γ``.
        divergence: ``sum(e_T) > divergence * sum(e_T(0))`` counts as diverged.
        max_steps: the θ-step budget (also the history length).
        integrator: the rollout/adjoint kind (default :class:`RK4`).
        stop_rules: ``False`` integrates to ``theta_max`` exactly, with no
            early stop (and no ``dtheta_min``): the flow map at a fixed θ, the
            form to differentiate through with ``jax.grad``.

    Gradients. ``jax.grad`` through ``ThetaFlow(..., theta_max=θ, stop_rules=False)`` is
    the reverse pass of the discrete computation. With a fixed ``dtheta`` it is the exact
    derivative of that computation (central differences agree to rounding). With an
    adaptive ``Δθ`` the step sizes are held as constants (diffrax does not differentiate
    its step-size controller), while finite differences of the same flow also move them:
    both approximate the derivative of the flow map to about the integration error, so
    the tolerance sets the gradient's accuracy. RosenbrockW's stop-rule tolerance
    (``3e-3`` per step) is too loose for that: the local errors add up over the steps, and
    a small gradient component can come out with the wrong sign. Hence the tighter
    ``1e-6`` by default without stop rules (many more steps; give ``rtol`` to trade
    accuracy for steps), and check that ``sol.status`` is ``THETA_MAX``: a flow that ran
    out of ``max_steps`` stopped short of ``theta_max``.
    """

    gamma: float | Array = 1.0
    theta_solver: diffrax.AbstractSolver = RosenbrockW()
    dtheta: float | None = None
    rtol: float | None = None
    atol: float | None = None
    dtheta_min: float | str | None = "auto"
    damping: float | Array = 1e-6
    saturation: float = 0.5
    reachable_fraction: float | None = 0.9
    law_tolerance: float = 0.5
    target_rtol: float = 1e-10
    target_atol: float | None = None
    grid_tolerance: float | None = 0.01
    grid_check_every: int = eqx.field(static=True, default=10)
    grid_substeps: int = eqx.field(static=True, default=4)
    theta_max: float | None = None
    divergence: float = 1e3
    max_steps: int = eqx.field(static=True, default=2048)
    stop_rules: bool = eqx.field(static=True, default=True)
    integrator: AbstractIntegrator = RK4()

    def __check_init__(self):
        check_positive("gamma", self.gamma)
        check_positive("rtol", self.rtol, optional="the θ integrator's default")
        check_positive("atol", self.atol, optional="the θ integrator's default")
        check_positive("dtheta", self.dtheta, optional="adaptive")
        if not (isinstance(self.dtheta_min, str) and self.dtheta_min == "auto"):
            check_positive("dtheta_min", self.dtheta_min, optional="no stiffness stop")
        check_nonnegative("damping", self.damping)
        check_fraction("saturation", self.saturation)
        if self.reachable_fraction is not None:
            check_fraction("reachable_fraction", self.reachable_fraction)
        check_positive("law_tolerance", self.law_tolerance)
        check_fraction("target_rtol", self.target_rtol)
        if self.target_atol is not None:
            check_nonnegative("target_atol", self.target_atol)
        check_positive("grid_tolerance", self.grid_tolerance, optional="no grid check")
        check_int("grid_check_every", self.grid_check_every)
        check_int("grid_substeps", self.grid_substeps, low=2)
        check_positive("theta_max", self.theta_max, optional="2 ln(1/target_rtol) / gamma")
        check_number("divergence", self.divergence, low=1.0, expect="a finite number > 1")
        check_int("max_steps", self.max_steps)
        check_instance("theta_solver", self.theta_solver, diffrax.AbstractSolver, _SOLVER)
        check_instance("integrator", self.integrator, AbstractIntegrator, INTEGRATOR)
        if self.linearly_implicit and self.dtheta is None and not self.theta_solver.adaptive:
            raise ValueError(
                f"RosenbrockW({self.theta_solver.method!r}) has no error estimate: give a "
                "fixed dtheta (or use the adaptive 'ros34pw2')"
            )

    @property
    def linearly_implicit(self) -> bool:
        """Whether the θ integrator is linearly implicit (its W is the flow's stiff part)."""
        return isinstance(self.theta_solver, RosenbrockW)

    def _floor(self) -> float | None:
        if isinstance(self.dtheta_min, str):  # "auto"
            return None if self.linearly_implicit else 0.01
        return self.dtheta_min

    def check(self, problem: Problem) -> None:
        sampled = hasattr(problem.control, "interval_jacobians")
        if self.linearly_implicit and sampled and not self.integrator.has_structured_adjoint:
            raise TypeError(
                "RosenbrockW on a sampled control needs the per-step Jacobians of "
                f"RK4 (adjoint='auto' or 'structured'); got {self.integrator!r}. Use "
                "theta_solver=diffrax.Tsit5() with this integrator."
            )

    def _solve_options(self, save, stop, controller) -> dict:
        """What both θ integrations pass to ``diffeqsolve``: the saved history (``save`` at
        θ = 0 and after every accepted step, the state at the end), the stop event, the
        step-size controller and the budget."""
        saveat = diffrax.SaveAt(
            subs=[diffrax.SubSaveAt(t0=True, steps=True, fn=save), diffrax.SubSaveAt(t1=True)]
        )
        return dict(
            saveat=saveat,
            stepsize_controller=controller,
            event=diffrax.Event(stop) if self.stop_rules else None,
            max_steps=self.max_steps,
            throw=False,
        )

    def _horizon(self):
        """``theta_max``, or ``2 ln(1/target_rtol) / γ``: from the options as given, so that
        Python numbers stay Python numbers (a traced θ interval makes diffrax check it by a
        runtime error, a host callback that keeps the program out of the compilation cache)."""
        if self.theta_max is not None:
            return self.theta_max
        return 2.0 * math.log(1.0 / self.target_rtol) / self.gamma

    def target(self, problem: Problem, e0: Array) -> Array:
        """The converged threshold ``target_atol + target_rtol * e_T(0)``."""
        if self.target_atol is not None:
            atol = jnp.asarray(self.target_atol, e0.dtype)
        else:
            grid, r = problem.grid, problem.system.output_dim
            zeros = jnp.zeros((grid.num_steps + 1, r), e0.dtype)
            scale = jnp.sum(problem.task.errors(grid.ts, grid.trapezoid_weights, zeros))
            atol = 1e-20 * jnp.maximum(scale, e0)
        return atol + self.target_rtol * e0

    def _eps2_per_error(self, lin0: Linearisation):
        # eps^2 = damping * kappa_0 * sum(e_T), kappa_0 = mean eig(Gamma_0) / sum(e_T(0)):
        # scale-free, and it stays in proportion on a zero-residual problem
        # (where ||alpha||^2 ~ e_T) but dominates as ||alpha|| -> 0 at e* > 0.
        s = lin0.gram.shape[0]
        c_eps = self.damping * jnp.trace(lin0.gram) / (s * jnp.sum(lin0.errors))
        # A start at an exact solution (e_T(0) = 0 exactly) has no scale: no damping.
        return jnp.where(jnp.isfinite(c_eps), c_eps, 0.0)

    def realised_rate(self, lin: Linearisation, eps2) -> Array:
        """``rho``: the fraction of ``γ`` that the damped flow realises at ``lin``."""
        s = lin.gram.shape[0]
        e = lin.errors
        fall = lin.gram @ jnp.linalg.solve(lin.gram + eps2 * jnp.eye(s, dtype=e.dtype), e)
        return fraction_realised(fall, e)

    def stopped_short(self, problem: Problem, p: Array, reason: Array) -> tuple[Array, Array]:
        """``(reason, evaluations)``: a saturation stop at ``p`` becomes ``STOPPED_SHORT`` when
        the Gauss-Newton model there removes at least ``reachable_fraction`` of the error."""
        saturated = jnp.isin(reason, jnp.asarray(_SATURATION_RULES, jnp.int32))
        if self.reachable_fraction is None or not self.stop_rules:
            return reason, jnp.zeros((), jnp.int32)
        if not isinstance(self.integrator, RK4):  # e.g. diffrax's rollout: reverse mode only
            return reason, jnp.zeros((), jnp.int32)
        model = GaussNewton(integrator=self.integrator)

        def test():
            f, pred = model.model_decrease(problem, p, _MODEL_DAMPING)
            short = pred >= self.reachable_fraction * f
            return jnp.where(short, StopReason.STOPPED_SHORT, reason).astype(jnp.int32)

        reason = jax.lax.cond(saturated, test, lambda: reason)
        # The model: a linearisation and a Gauss-Newton step (a Riccati solve or CG).
        return reason, jnp.where(saturated, 2, 0).astype(jnp.int32)

    def run(self, problem: Problem, p0: Array) -> Solution:
        if self.linearly_implicit:
            return self._run_linearly_implicit(problem, p0)
        return self._run_explicit(problem, p0)

    def _run_explicit(self, problem: Problem, p0: Array) -> Solution:
        integ = self.integrator
        shape = p0.shape
        lin0 = linearise(problem, integ, p0)
        e0 = jnp.sum(lin0.errors)
        c_eps = self._eps2_per_error(lin0)
        target = self.target(problem, e0)
        gamma = jnp.asarray(self.gamma, dtype=p0.dtype)

        def direction(lin):
            # dp/dθ of (13) with the singularity-robust inverse.
            eps2 = c_eps * jnp.sum(lin.errors)
            return -gamma * pseudo_inverse(lin, lin.errors, eps2).ravel()

        def field(theta, x, args):
            return direction(linearise(problem, integ, x.reshape(shape)))

        def lagging(theta, e):
            # How far e_T lags behind the decay law (11), e_T(0) exp(-γθ), in log units.
            return jnp.log(e / e0) + gamma * theta > self.law_tolerance

        def verdict(theta, x):
            lin = linearise(problem, integ, x.reshape(shape))
            e = jnp.sum(lin.errors)
            rho = self.realised_rate(lin, c_eps * e)
            bad = ~jnp.isfinite(e) | ~jnp.isfinite(rho) | (e > self.divergence * e0)
            bad = bad | ~jnp.all(jnp.isfinite(lin.alpha))
            saturated = (rho < self.saturation) | lagging(theta, e)
            return lin, e, rho, saturated, bad

        def stop(theta, x, args, **kwargs):
            # Only a rollout per accepted step: a falling rho shows up as a lag.
            e = jnp.sum(integ.errors(problem, x.reshape(shape))[0])
            bad = ~jnp.isfinite(e) | (e > self.divergence * e0)
            return bad | (e <= target) | lagging(theta, e)

        def save(theta, x, args):
            return integ.errors(problem, x.reshape(shape))[0]

        theta_max = self._horizon()
        if self.dtheta is None:
            # dtmin without force_dtmin ends the solve (dt_min_reached) once the
            # flow has turned so stiff that a step lowers e_T by < γ dtheta_min.
            controller = diffrax.PIDController(
                rtol=1e-6 if self.rtol is None else self.rtol,
                atol=1e-9 if self.atol is None else self.atol,
                dtmin=self._floor() / gamma if self._floor() and self.stop_rules else None,
                force_dtmin=False,
            )
            dt0 = 0.05 / self.gamma
        else:
            controller, dt0 = diffrax.ConstantStepSize(), self.dtheta
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(field),
            self.theta_solver,
            t0=0.0,
            t1=theta_max,
            dt0=dt0,
            y0=p0.ravel(),
            **self._solve_options(save, stop, controller),
        )
        _, theta_end = sol.ts
        _, x_end = sol.ys
        p = x_end[0].reshape(shape)
        lin, e, rate, saturated, bad = verdict(theta_end[0], p)
        # At dt_min: stiff (the smallest step is fine) or blowing up (it is not)?
        probe = p.ravel() + (self._floor() or 0.0) / gamma * direction(lin)
        e_probe = jnp.sum(integ.errors(problem, probe.reshape(shape))[0])
        blows_up = ~jnp.isfinite(e_probe) | (e_probe > self.divergence * e0)
        result = sol.result
        dt_min = result == diffrax.RESULTS.dt_min_reached
        reason = jnp.select(
            [
                bad & (e > self.divergence * e0),
                bad,
                e <= target,
                saturated & (rate < self.saturation),
                saturated,
                result == diffrax.RESULTS.max_steps_reached,
                result == diffrax.RESULTS.successful,
                dt_min & ~blows_up,
                dt_min & jnp.isfinite(e_probe),
                dt_min,
            ],
            [
                StopReason.GROWTH,
                StopReason.NONFINITE,
                StopReason.TARGET,
                StopReason.RATE,
                StopReason.LAW,
                StopReason.BUDGET,
                StopReason.HORIZON,
                StopReason.STEP_FLOOR,
                StopReason.GROWTH,
                StopReason.NONFINITE,
            ],
            default=StopReason.INTEGRATOR,
        ).astype(jnp.int32)
        reason, extra = self.stopped_short(problem, p, reason)
        return _flow_solution(
            problem, p, lin, lin0, sol, theta_end[0], reason, _stages(self.theta_solver), extra
        )

    def _run_linearly_implicit(self, problem: Problem, p0: Array) -> Solution:
        """The flow by :class:`~trajrep.RosenbrockW`, with the grid and step-rate rules."""
        integ = self.integrator
        shape, dtype = p0.shape, p0.dtype
        gamma = jnp.asarray(self.gamma, dtype)
        lin0 = linearise(problem, integ, p0)
        e0 = jnp.sum(lin0.errors)
        target = self.target(problem, e0)
        done0 = e0 <= target  # e.g. a start at the exact solution: no step to take
        c_eps = self._eps2_per_error(lin0)
        checking = self.grid_tolerance is not None and self.stop_rules
        model = FlowModel(
            problem,
            gamma,
            c_eps,
            integ,
            grid_substeps=self.grid_substeps,
            grid_check_every=self.grid_check_every if checking else None,
        )
        solver = eqx.tree_at(
            lambda s: s.model, self.theta_solver, model, is_leaf=lambda x: x is None
        )
        fixed = self.dtheta is not None
        # The law a step is judged against: e_T(0) exp(-γθ); a fixed linearly implicit
        # Euler step follows its own discrete law e_T(0) (1 + γΔθ)^-k instead.
        if fixed and self.theta_solver.method == "euler":
            rate_ref = jnp.log1p(gamma * self.dtheta) / self.dtheta
        else:
            rate_ref = gamma
        # Fixed steps: no cumulative-lag rule (their first, nonlinear steps fall behind any
        # fixed law while the iteration converges) and a lower step-rate floor.
        law_tol = jnp.inf if fixed else self.law_tolerance
        step_floor_rate = 0.1 if fixed else self.saturation

        def lag(theta, e):
            return jnp.log(e / e0) + rate_ref * theta

        def step_rate(theta, y, e):
            # The last accepted step's -Δ log e_T / (rate Δθ): 1 on the law.
            dth = theta - y["t0"]
            ok = dth > 0
            return jnp.where(ok, jnp.log(y["e"] / e) / (rate_ref * jnp.where(ok, dth, 1.0)), 1.0)

        def unresolved(gap):
            # Half the tolerance: the gap grows between two checks, and the control
            # reported must still be resolved to grid_tolerance.
            return gap > 0.5 * self.grid_tolerance

        # The stop rules and the history read the errors (and the grid gap) that the step
        # computed at its end point: no rollout of their own.
        def stop(theta, y, args, **kwargs):
            e = jnp.sum(y["errors"])
            bad = ~jnp.isfinite(e) | (e > self.divergence * e0)
            saturated = (lag(theta, e) > law_tol) | (y["rho"] < self.saturation)
            saturated = saturated | (step_rate(theta, y, e) < step_floor_rate)
            out = bad | (e <= target) | saturated
            if checking:
                out = out | unresolved(y["gap"])
            return out

        def field(theta, y, args):
            zero = jnp.zeros((), dtype)
            errors = jnp.zeros_like(y["errors"])
            f = model.field(y["p"])
            return dict(p=f, n=zero, rho=zero, e=zero, t0=zero, r=zero, errors=errors, gap=zero)

        def save(theta, y, args):
            return y["errors"]

        theta_max = self._horizon()
        if fixed:
            controller, dt0 = diffrax.ConstantStepSize(), self.dtheta
        else:
            # Without stop rules (the form to differentiate) a tighter default: the
            # gradient is only as accurate as the integration (see Gradients).
            default_rtol = 3e-3 if self.stop_rules else 1e-6
            controller = diffrax.PIDController(
                rtol=default_rtol if self.rtol is None else self.rtol,
                atol=0.0 if self.atol is None else self.atol,
                pcoeff=0.3,
                icoeff=0.4,
                dtmin=self._floor() / gamma if self._floor() and self.stop_rules else None,
                force_dtmin=False,
                norm=output_error_norm,
            )
            dt0 = 0.05 / self.gamma
        zero, one = jnp.zeros((), dtype), jnp.ones((), dtype)
        y0 = dict(p=p0.ravel(), n=zero, rho=one, e=e0, t0=zero, r=one, errors=lin0.errors, gap=zero)

        def integrate():
            # t0, t1 and dt0 stay Python numbers where they can: with traced ones diffrax
            # checks the interval by a runtime error, a host callback, and JAX's
            # persistent compilation cache never stores a program that holds one.
            sol = diffrax.diffeqsolve(
                diffrax.ODETerm(field),
                solver,
                t0=0.0,
                t1=theta_max,
                dt0=dt0,
                y0=y0,
                **self._solve_options(save, stop, controller),
            )
            return _Integration.of(sol)

        def at_start():
            return _Integration.at_start(lin0.errors, y0, self.max_steps, dtype)

        sol = jax.lax.cond(done0, at_start, integrate)
        _, theta_end = sol.ts
        _, y_end = sol.ys
        theta_end = theta_end[0]
        y_last = jax.tree_util.tree_map(lambda a: a[0], y_end)
        p = y_last["p"].reshape(shape)
        # The verdict, from a fresh linearisation at the end.
        lin = linearise(problem, integ, p)
        e = jnp.sum(lin.errors)
        rho = jnp.where(done0, 1.0, model.realised_rate(lin.errors, lin.jacobian))
        finite = jnp.isfinite(e) & jnp.all(jnp.isfinite(p)) & jnp.isfinite(rho)
        if self.grid_tolerance is None:
            grid_bad = jnp.asarray(False)
        else:
            grid_bad = unresolved(model.grid_gap(p.ravel(), lin.errors))
        grid_bad = grid_bad & ~done0 & self.stop_rules
        rate_low = (rho < self.saturation) | (y_last["rho"] < self.saturation)
        step_low = jnp.where(done0, False, step_rate(theta_end, y_last, e) < step_floor_rate)
        lagging = jnp.where(done0, False, lag(theta_end, e) > law_tol)
        saturated = (rate_low | step_low | lagging) & self.stop_rules
        result = sol.result
        reason = jnp.select(
            [
                ~finite,
                e > self.divergence * e0,
                e <= target,
                grid_bad,
                saturated & rate_low,
                saturated & step_low,
                saturated,
                result == diffrax.RESULTS.dt_min_reached,
                result == diffrax.RESULTS.max_steps_reached,
                result == diffrax.RESULTS.successful,
            ],
            [
                StopReason.NONFINITE,
                StopReason.GROWTH,
                StopReason.TARGET,
                StopReason.GRID,
                StopReason.RATE,
                StopReason.STEP_RATE,
                StopReason.LAW,
                StopReason.STEP_FLOOR,
                StopReason.BUDGET,
                StopReason.HORIZON,
            ],
            default=StopReason.INTEGRATOR,
        ).astype(jnp.int32)
        reason, extra = self.stopped_short(problem, p, reason)
        return _flow_solution(problem, p, lin, lin0, sol, theta_end, reason, solver.stages, extra)
