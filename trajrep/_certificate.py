"""An accuracy certificate: the solver's error against an accurate re-integration.

Every solver in trajrep minimises the *discrete* error: RK4 on the sample grid.
A control can exploit that grid (for instance by alternating in sign from
sample to sample, which the RK4 stage averages hide) and reach a discrete error
far below what the same control achieves on the true system (1). The
certificate re-integrates the control with an adaptive diffrax solver at tight
tolerances and recomputes the tracking part of the task map (6) from those
states.

The re-integration is one adaptive solve per sample interval, each in the
interval's own unit time: the sampled control's kinks are the interval ends,
so no solve steps across one, and every time diffrax checks (the interval, the
saved time) is a constant of the program. One solve over ``[0, T]`` would need
the saved times and the kinks as traced arrays, diffrax checks those by
runtime errors (host callbacks), and JAX's persistent compilation cache never
stores a program that holds one.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from ._checks import check_int, check_nonnegative, check_positive
from ._integrate import RK4, AbstractIntegrator
from ._problem import Problem


class Certificate(eqx.Module):
    """The result of :func:`certify`.

    Attributes:
        error_solver: the tracking error ``e_T`` (no penalty) the solver sees,
            RK4 on the sample grid, shape ``(s,)``.
        error_certified: the same quantity from the accurate re-integration.
        gap: ``|sum(certified) - sum(solver)|``.
        relative_gap: ``gap / max(sum(certified), atol)``.
        ok: ``gap <= gap_atol + gap_rtol * sum(solver)`` (and everything finite).
        gap_rtol, gap_atol: the tolerances ``ok`` was judged against (``gap_atol``
            resolved to a number).
    """

    error_solver: Float[Array, " s"]
    error_certified: Float[Array, " s"]
    gap: Float[Array, ""]
    relative_gap: Float[Array, ""]
    ok: Bool[Array, ""]
    gap_rtol: Float[Array, ""]
    gap_atol: Float[Array, ""]

    def __repr__(self) -> str:
        try:
            if jnp.ndim(self.ok) == 0:
                verdict = "ok" if bool(self.ok) else "FAIL"
                return (
                    f"Certificate({verdict}: e_T {float(jnp.sum(self.error_solver)):.6g} on the "
                    f"grid, {float(jnp.sum(self.error_certified)):.6g} re-integrated, gap "
                    f"{float(self.gap):.2g}, relative gap {float(self.relative_gap):.2g} "
                    f"(tolerance {float(self.gap_atol):.2g} + {float(self.gap_rtol):.2g} e_T))"
                )
        except Exception:  # traced or abstract: equinox's field view
            pass
        return super().__repr__()


class _IntervalByInterval(AbstractIntegrator):
    """Tsit5 under a PID controller, one ``diffeqsolve`` per sample interval ``[t_k, t_k+1]``
    (integrated in ``s = (t - t_k) / h`` on ``[0, 1]``); ``max_steps`` is per interval."""

    rtol: float = eqx.field(static=True)
    atol: float = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)

    def rollout(self, problem, p):
        system, control, grid = problem.system, problem.control, problem.grid
        h = grid.step
        controller = diffrax.PIDController(rtol=self.rtol, atol=self.atol)

        def interval(q, t_k):
            def field(s, q, args):
                return h * system.vector_field(q, control.evaluate(p, t_k + s * h, grid))

            sol = diffrax.diffeqsolve(
                diffrax.ODETerm(field),
                diffrax.Tsit5(),
                t0=0.0,
                t1=1.0,
                dt0=None,  # diffrax's initial step selection
                y0=q,
                saveat=diffrax.SaveAt(t1=True),
                stepsize_controller=controller,
                max_steps=self.max_steps,
                throw=False,
            )
            q_next = sol.ys[-1]
            return q_next, (q_next, sol.result == diffrax.RESULTS.successful)

        _, (qs, ok) = jax.lax.scan(interval, problem.q0, grid.ts[:-1])
        states = jnp.concatenate([problem.q0[None], qs])
        # A failed interval (step budget, dt underflow) must not pass for a good rollout.
        return jnp.where(jnp.all(ok), states, jnp.nan)


# One compiled program per problem structure and options (op by op, a first call compiles
# and dispatches every operation around diffrax's solve separately).
@eqx.filter_jit
def certify(
    problem: Problem,
    p: Array,
    *,
    rtol: float = 1e-10,
    atol: float = 1e-12,
    gap_rtol: float = 1e-3,
    gap_atol: float | None = None,
    integrator: AbstractIntegrator | None = None,
    max_steps: int = 4096,
) -> Certificate:
    """Check the tracking error of the control ``p`` against an accurate re-integration.

    The states of (1) are recomputed with ``diffrax.Tsit5`` under a PID
    controller at ``rtol``/``atol``, one solve per sample interval (the
    control's kinks are the interval ends), at the grid nodes; the
    tracking error (the trapezoid sum of (6) over those nodes, the same
    quadrature the solver uses) is compared with the solver's RK4 one. Both
    sides use the same quadrature on purpose: what is certified is the state
    integration, the part a grid-exploiting control abuses.

    The verdict has an absolute and a relative part, ``|e_certified - e_T| <= gap_atol +
    gap_rtol * e_T``: a control that tracks closely (a small ``e_T``) is judged against the
    task's own scale, not against its tiny error alone.

    Args:
        problem: the :class:`~trajrep.Problem`.
        p: control parameters (e.g. ``solution.control``).
        rtol, atol: tolerances of the accurate re-integration.
        gap_rtol: the relative part of the largest gap that counts as ``ok`` (default
            ``1e-3``, a thousandth of the solver's error).
        gap_atol: its absolute part, in units of ``e_T``; ``None`` (default) means
            ``1e-10 * max(1/2 ∫ y_d^T W y_d dt, e_T)``, negligible on the task's own scale
            (``1e-10`` of the error of the zero output).
        integrator: the solver's integrator (default :class:`~trajrep.RK4`).
        max_steps: step budget of the accurate re-integration, per sample interval.

    Returns:
        A :class:`Certificate`. Traceable (``jax.jit``/``jax.vmap``).
    """
    check_positive("rtol", rtol)
    check_positive("atol", atol)
    check_nonnegative("gap_rtol", gap_rtol)
    if gap_atol is not None:
        check_nonnegative("gap_atol", gap_atol)
    check_int("max_steps", max_steps)
    integrator = RK4() if integrator is None else integrator
    accurate = _IntervalByInterval(rtol=rtol, atol=atol, max_steps=max_steps)
    e_solver, _ = integrator.tracking_errors(problem, p)
    e_true, _ = accurate.tracking_errors(problem, p)
    a, b = jnp.sum(e_solver), jnp.sum(e_true)
    if gap_atol is None:
        grid = problem.grid
        zeros = jnp.zeros((grid.num_steps + 1, problem.system.output_dim), a.dtype)
        scale = jnp.sum(problem.task.errors(grid.ts, grid.trapezoid_weights, zeros))
        gap_atol = 1e-10 * jnp.maximum(scale, a)
    gap_atol = jnp.asarray(gap_atol, a.dtype)
    gap_rtol = jnp.asarray(gap_rtol, a.dtype)
    gap = jnp.abs(b - a)
    relative = gap / jnp.maximum(jnp.abs(b), atol)
    ok = jnp.isfinite(gap) & (gap <= gap_atol + gap_rtol * jnp.abs(a))
    return Certificate(e_solver, e_true, gap, relative, ok, gap_rtol, gap_atol)
