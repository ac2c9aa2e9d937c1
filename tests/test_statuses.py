"""Statuses that tell the truth: saturated only at a plateau, converged at any optimum.

The car is the README's ("Your own system", as a user writes it); its lane change is
admissible (a quintic lateral move from a straight, wheels-straight start), so a θ-flow
that stops on it has stopped short, and an iterative method that stalls at its zero error
has converged.
"""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import trajrep
from benchmarks.systems import NaturalCar

jax.config.update("jax_enable_x64", True)

N = 40


def Car():
    """The README's car ("Your own system"), wheelbase 2.5 m."""
    return NaturalCar(wheelbase=2.5)


def lane(t):
    """3.5 m to the left in 5 s at 2 m/s, by a quintic (zero slope and curvature at the ends)."""
    s = t / 5.0
    return jnp.stack([2.0 * t, 3.5 * (10 * s**3 - 15 * s**4 + 6 * s**5)])


@pytest.fixture(scope="module")
def lane_change():
    return trajrep.Problem(
        Car(), trajrep.ScalarTaskMap(lane), q0=jnp.zeros(4),
        u0=lambda t: jnp.array([2.0, 0.0]), horizon=5.0, num_steps=N,
    )  # fmt: skip


def penalised(problem, rho):
    return eqx.tree_at(lambda p: p.task.control_penalty, problem, rho)


@pytest.fixture(scope="module")
def sim3_penalised():
    problem = penalised(trajrep.paper.simulation(3, N).problem, 1e-2)
    optimum = trajrep.solve(problem, trajrep.MultipleShooting())
    assert optimum.status == trajrep.Status.CONVERGED, optimum.message
    return problem, optimum


# --- The θ-flow: saturated only at a plateau -----------------------------------------------


def test_flow_that_slows_down_on_an_admissible_task_is_stalled_not_saturated(lane_change):
    sol = trajrep.solve(lane_change, trajrep.ThetaFlow())
    assert sol.status == trajrep.Status.STALLED, sol.message
    assert sol.reason == trajrep.StopReason.STOPPED_SHORT
    assert not trajrep.Status(int(sol.status)).successful
    assert "smaller damping" in sol.message and "GaussNewton" in sol.message
    # It did stop short: Gauss-Newton from the flow's end goes far lower.
    e_flow = float(sol.error_final[0])
    assert e_flow < 1e-4 * float(sol.error_initial[0])
    gn = trajrep.solve(lane_change, trajrep.GaussNewton(), u0=sol.control)
    assert float(gn.error_final[0]) < 1e-3 * e_flow


def test_plateau_of_a_non_admissible_task_stays_saturated():
    # Simulation 1: the line is not admissible for the underactuated arm.
    sim = trajrep.paper.simulation(1, 50)
    sol = trajrep.solve(sim.problem, sim.solver())
    assert sol.status == trajrep.Status.SATURATED, sol.message
    assert sol.reason == trajrep.StopReason.STEP_RATE
    # Simulation 3 (the unicycle starts off the circle), without the grid rule that
    # ends it first on a coarse grid.
    sim = trajrep.paper.simulation(3, 100)
    sol = trajrep.solve(sim.problem, sim.solver(grid_tolerance=None))
    assert sol.status == trajrep.Status.SATURATED, sol.message
    assert sol.reason_name in ("rate", "step_rate", "law")


def test_flow_with_a_reverse_mode_only_integrator_still_solves():
    # diffrax's rollout has no forward mode, which the Gauss-Newton model needs: no test.
    sim = trajrep.paper.simulation(1, 20)
    explicit = sim.solver(theta_solver=diffrax.Tsit5(), integrator=trajrep.DiffraxIntegrator())
    sol = trajrep.solve(sim.problem, explicit)
    assert sol.reason == trajrep.StopReason.STEP_FLOOR, sol.message
    assert float(sol.error_final[0]) < 0.05 * float(sol.error_initial[0])


def test_reachable_fraction_is_checked():
    for bad in (0.0, 1.0, 1.5, float("nan")):
        with pytest.raises(ValueError, match=r"reachable_fraction must be a number in \(0, 1\)"):
            trajrep.ThetaFlow(reachable_fraction=bad)
    assert trajrep.ThetaFlow(reachable_fraction=None).reachable_fraction is None


# --- Iterative methods: converged wherever the optimality conditions hold -------------------


def test_multiple_shooting_stall_at_zero_error_is_converged(lane_change):
    # Without its own tests (ftol = xtol = 0) and with a low limit on the damping, the
    # damping's limit ends it: at e_T of round-off size, which is the target, not a stall.
    solver = trajrep.MultipleShooting(ftol=0.0, xtol=0.0, max_damping=1e-2)
    sol = trajrep.solve(lane_change, solver)
    assert sol.status == trajrep.Status.CONVERGED, sol.message
    assert sol.reason == trajrep.StopReason.TARGET
    assert float(sol.error_final[0]) < 1e-25 * float(sol.error_initial[0])
    assert int(sol.progress_final) < solver.max_steps  # stopped before the budget


@pytest.mark.parametrize("method", [trajrep.GaussNewton, trajrep.LevenbergMarquardt])
def test_stop_at_the_penalised_optimum_is_converged(sim3_penalised, method):
    problem, optimum = sim3_penalised
    # gtol = ftol = xtol = 0: only the damping's limit or the budget can stop it.
    sol = trajrep.solve(problem, method(gtol=0.0, ftol=0.0, xtol=0.0, max_steps=60))
    assert sol.status == trajrep.Status.CONVERGED, sol.message
    assert sol.reason == trajrep.StopReason.STATIONARY
    assert "first-order optimal" in sol.message
    # At the optimum: multiple shooting's objective, and a vanishing L2 gradient.
    np.testing.assert_allclose(sol.error_final, optimum.error_final, rtol=1e-9)
    g = jax.grad(trajrep.GaussNewton().objective, argnums=1)(problem, sol.control)
    g0 = jax.grad(trajrep.GaussNewton().objective, argnums=1)(problem, problem.u0)
    mass = problem.control.mass_diagonal(problem.grid)[:, None]
    assert float(jnp.sum(g * g / mass)) < 1e-12 * float(jnp.sum(g0 * g0 / mass))


def test_budget_far_from_the_optimum_stays_max_steps(sim3_penalised):
    problem, optimum = sim3_penalised
    sol = trajrep.solve(problem, trajrep.GaussNewton(max_steps=2))
    assert sol.status == trajrep.Status.MAX_STEPS, sol.message
    assert float(sol.error_final[0]) > 1.01 * float(optimum.error_final[0])


def test_stationary_tol_is_checked():
    for method in (trajrep.GaussNewton, trajrep.MultipleShooting):
        with pytest.raises(ValueError, match="stationary_tol must be a finite number >= 0"):
            method(stationary_tol=-1.0)


# --- The certificate: an absolute and a relative tolerance ---------------------------------


@pytest.fixture(scope="module")
def close_tracking(lane_change):
    """A control that tracks the lane change to ~1e-5 m: its relative gap is large."""
    sol = trajrep.solve(lane_change, trajrep.GaussNewton(max_steps=4))
    return lane_change, sol.control


def test_certificate_passes_close_tracking_on_the_task_scale(close_tracking):
    problem, p = close_tracking
    cert = trajrep.certify(problem, p)
    e = float(jnp.sum(cert.error_solver))
    assert float(cert.relative_gap) > 1e-3  # a relative test alone calls it a FAIL
    assert bool(cert.ok), repr(cert)
    # The default absolute part: 1e-10 of the zero output's error, by the trapezoid rule.
    ts = np.asarray(problem.grid.ts)
    y = np.asarray(jax.vmap(lane)(ts))
    w = np.full(len(ts), ts[1] - ts[0])
    w[[0, -1]] /= 2
    scale = 0.5 * np.sum(w * np.sum(y**2, axis=1))
    np.testing.assert_allclose(float(cert.gap_atol), 1e-10 * max(scale, e), rtol=1e-12)
    np.testing.assert_allclose(float(cert.gap), abs(float(cert.error_certified[0]) - e))
    assert "gap" in repr(cert) and "ok" in repr(cert)


def test_certificate_tolerances_at_both_edges(close_tracking):
    problem, p = close_tracking
    cert = trajrep.certify(problem, p)
    gap, e = float(cert.gap), float(jnp.sum(cert.error_solver))
    assert gap > 0

    def ok(rtol, atol):
        # Arrays: one compiled certificate for all the tolerances.
        c = trajrep.certify(problem, p, gap_rtol=jnp.asarray(rtol), gap_atol=jnp.asarray(atol))
        return bool(c.ok)

    assert ok(0.0, 1.001 * gap) and not ok(0.0, 0.999 * gap)  # the absolute edge
    assert ok(1.001 * gap / e, 0.0) and not ok(0.999 * gap / e, 0.0)  # the relative edge
    half = 0.5 * gap  # both parts together
    assert ok(1.001 * half / e, half) and not ok(0.999 * half / e, half)


@pytest.mark.parametrize(
    "option, value, expect",
    [
        ("gap_rtol", -1e-3, "gap_rtol must be a finite number >= 0; got -0.001"),
        ("gap_atol", float("inf"), "gap_atol must be a finite number >= 0; got inf"),
        ("rtol", 0.0, "rtol must be a finite number > 0; got 0.0"),
        ("max_steps", 0, "max_steps must be an int >= 1; got 0"),
    ],
)
def test_certificate_options_are_checked(close_tracking, option, value, expect):
    problem, p = close_tracking
    with pytest.raises(ValueError, match=expect.replace("(", r"\(").replace(")", r"\)")):
        trajrep.certify(problem, p, **{option: value})
