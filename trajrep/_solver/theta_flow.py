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
  ``γ e_T λ_max(H) / ||alpha||^2``), on reproduction problems too through the
  conditioning of the Gauss-Newton matrix. An explicit adaptive solver
  (Tsit5) follows the exponential stretch with few steps, then needs ever
  smaller ``Δθ``. An implicit θ solver would need the Jacobian of the flow
  field (dim p squared, or a Krylov solve per stage); we stop instead.

So the solve ends as ``SATURATED`` when the error has stopped falling at a
useful rate: ``rho < saturation`` (reason ``RATE``), or ``e_T`` lags the
decay law by more than ``law_tolerance`` in log units (``LAW``); as
``STALLED`` when the adaptive ``Δθ`` must fall below ``dtheta_min / γ`` (one
step would lower ``e_T`` by less than ``dtheta_min``: ``STEP_FLOOR``). It
ends as ``CONVERGED`` at ``target_atol + target_rtol e_T(0)`` (``TARGET``);
as ``DIVERGED`` on non-finite values (``NONFINITE``) or an error above
``divergence * e_T(0)`` (``GROWTH``, also when the smallest allowed step
blows up); as ``MAX_STEPS`` on the step budget (``BUDGET``) and
``THETA_MAX`` at the θ horizon (``HORIZON``). The well-posed alternative that
reaches the optimum is a penalised task map with :class:`trajrep.GaussNewton`
or :class:`trajrep.OptaxMinimiser`.
"""

from __future__ import annotations

import math

import diffrax
import equinox as eqx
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


def _stages(solver) -> int:
    """Vector-field evaluations per attempted step (FSAL counted once)."""
    tableau = getattr(solver, "tableau", None)
    if tableau is None:
        return 1
    n = len(tableau.c) + 1
    return n - 1 if tableau.fsal else n


class ThetaFlow(AbstractSolver):
    """The Jacobian pseudo-inverse θ-flow (13), the paper's algorithm.

    The four computation classes of the paper (Sec. 4) are: explicit Euler
    with a fixed ``dtheta`` (``theta_solver=diffrax.Euler()``) or an adaptive
    higher-order solver (default ``diffrax.Tsit5()``, like MATLAB's ode45),
    each on a parametric or non-parametric control (the problem's ``control``).

    Attributes:
        gamma: decay rate ``γ > 0`` of the error along θ, eq. (11).
        theta_solver: the diffrax solver over θ.
        dtheta: fixed Δθ; ``None`` means adaptive (a ``PIDController``).
        rtol, atol: tolerances of the adaptive θ integrator.
        dtheta_min: with an adaptive θ integrator, the solve ends as
            saturated when the step ``Δθ`` must fall below ``dtheta_min / γ``,
            i.e. when one step can lower ``e_T`` by less than a fraction
            ``dtheta_min`` (the flow has turned stiff). ``None`` disables it.
        damping: ``eps^2 / (kappa_0 e_T)``, the singularity-robust damping
            relative to the initial ratio ``kappa_0`` of ``mean eig Gamma`` to ``e_T``.
        saturation: the ``rho`` below which the solve ends as saturated.
        law_tolerance: the solve also ends as saturated when
            ``log(e_T / (e_T(0) exp(-γθ))) > law_tolerance``: the error no
            longer follows the decay law (11).
        target_rtol, target_atol: the solve ends as converged when
            ``sum(e_T) <= target_atol + target_rtol * sum(e_T(0))``.
        theta_max: the θ horizon; ``None`` means ``2 ln(1/target_rtol) / γ``.
        divergence: ``sum(e_T) > divergence * sum(e_T(0))`` counts as diverged.
        max_steps: the θ-step budget (also the history length).
        integrator: the rollout/adjoint kind (default :class:`RK4`).
        stop_rules: ``False`` integrates to ``theta_max`` exactly, with no
            early stop (and no ``dtheta_min``): the flow map at a fixed θ, the
            form to differentiate through with ``jax.grad``.
    """

    gamma: float | Array = 1.0
    theta_solver: diffrax.AbstractSolver = diffrax.Tsit5()
    dtheta: float | None = None
    rtol: float = 1e-6
    atol: float = 1e-9
    dtheta_min: float | None = 0.01
    damping: float | Array = 1e-6
    saturation: float = 0.5
    law_tolerance: float = 0.5
    target_rtol: float = 1e-10
    target_atol: float = 0.0
    theta_max: float | None = None
    divergence: float = 1e3
    max_steps: int = eqx.field(static=True, default=2048)
    stop_rules: bool = eqx.field(static=True, default=True)
    integrator: AbstractIntegrator = RK4()

    def __check_init__(self):
        check_positive("gamma", self.gamma)
        check_positive("rtol", self.rtol)
        check_positive("atol", self.atol)
        check_positive("dtheta", self.dtheta, optional="adaptive")
        check_positive("dtheta_min", self.dtheta_min, optional="no stiffness stop")
        check_nonnegative("damping", self.damping)
        check_fraction("saturation", self.saturation)
        check_positive("law_tolerance", self.law_tolerance)
        check_fraction("target_rtol", self.target_rtol)
        check_nonnegative("target_atol", self.target_atol)
        check_positive("theta_max", self.theta_max, optional="2 ln(1/target_rtol) / gamma")
        check_number("divergence", self.divergence, low=1.0, expect="a finite number > 1")
        check_int("max_steps", self.max_steps)
        check_instance("theta_solver", self.theta_solver, diffrax.AbstractSolver,
                       "a diffrax solver (e.g. diffrax.Tsit5())")  # fmt: skip
        check_instance("integrator", self.integrator, AbstractIntegrator, INTEGRATOR)

    def _eps2_per_error(self, lin0: Linearisation):
        # eps^2 = damping * kappa_0 * sum(e_T), kappa_0 = mean eig(Gamma_0) / sum(e_T(0)):
        # scale-free, and it stays in proportion on a zero-residual problem
        # (where ||alpha||^2 ~ e_T) but dominates as ||alpha|| -> 0 at e* > 0.
        s = lin0.gram.shape[0]
        return self.damping * jnp.trace(lin0.gram) / (s * jnp.sum(lin0.errors))

    def realised_rate(self, lin: Linearisation, eps2) -> Array:
        """``rho``: the fraction of ``γ`` that the damped flow realises at ``lin``."""
        s = lin.gram.shape[0]
        e = lin.errors
        fall = lin.gram @ jnp.linalg.solve(lin.gram + eps2 * jnp.eye(s, dtype=e.dtype), e)
        return jnp.sum(fall) / jnp.sum(e)

    def run(self, problem: Problem, p0: Array) -> Solution:
        integ = self.integrator
        shape = p0.shape
        lin0 = linearise(problem, integ, p0)
        e0 = jnp.sum(lin0.errors)
        c_eps = self._eps2_per_error(lin0)
        target = self.target_atol + self.target_rtol * e0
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

        if self.theta_max is None:
            theta_max = 2.0 * math.log(1.0 / self.target_rtol) / gamma
        else:
            theta_max = self.theta_max
        if self.dtheta is None:
            # dtmin without force_dtmin ends the solve (dt_min_reached) once the
            # flow has turned so stiff that a step lowers e_T by < γ dtheta_min.
            controller = diffrax.PIDController(
                rtol=self.rtol,
                atol=self.atol,
                dtmin=self.dtheta_min / gamma if self.dtheta_min and self.stop_rules else None,
                force_dtmin=False,
            )
            dt0 = 0.05 / gamma
        else:
            controller, dt0 = diffrax.ConstantStepSize(), self.dtheta
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(field),
            self.theta_solver,
            t0=0.0,
            t1=theta_max,
            dt0=dt0,
            y0=p0.ravel(),
            saveat=diffrax.SaveAt(
                subs=[
                    diffrax.SubSaveAt(t0=True, steps=True, fn=save),
                    diffrax.SubSaveAt(t1=True),
                ]
            ),
            stepsize_controller=controller,
            event=diffrax.Event(stop) if self.stop_rules else None,
            max_steps=self.max_steps,
            throw=False,
        )
        theta_hist, theta_end = sol.ts
        error_hist, x_end = sol.ys
        p = x_end[0].reshape(shape)
        lin, e, rate, saturated, bad = verdict(theta_end[0], p)
        # At dt_min: stiff (the smallest step is fine) or blowing up (it is not)?
        probe = p.ravel() + (self.dtheta_min or 0.0) / gamma * direction(lin)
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
        stats = sol.stats
        accepted = stats["num_accepted_steps"]
        rejected = stats["num_rejected_steps"]
        evals = _stages(self.theta_solver) * stats["num_steps"] + 2
        return build_solution(
            problem,
            p,
            lin.errors,
            lin.states,
            progress=theta_hist,
            error_history=error_hist,
            error_initial=lin0.errors,
            progress_final=theta_end[0],
            reason=reason,
            num_steps=accepted,
            num_rejected=rejected,
            num_evaluations=evals,
            progress_label="theta",
        )
