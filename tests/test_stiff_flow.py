"""The θ-flow runs to its end: the linearly implicit θ integrator and its stop rules.

The linearly implicit θ integrator (``trajrep.RosenbrockW``, ROS34PW2) takes the
flow's stiff part ``-γ M^{-1} H_c`` as its W and solves each stage by a factored
Riccati recursion; the paper's explicit Tsit5 is compared where it matters. Small N here;
the N = 1000 numbers are in ``benchmarks/flow.py``.
"""

import math

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import trajrep
from benchmarks.flow import figure_eight, lane_change
from trajrep._riccati import lq_factor, lq_solve, solve_lq
from trajrep._solver.rosenbrock import fine_tracking_error

jax.config.update("jax_enable_x64", True)

N = 100


IMPLICIT = dict(theta_solver=trajrep.RosenbrockW())


def solve(problem, solver):
    sol = trajrep.solve(problem, solver)
    cert = trajrep.certify(problem, sol.control)
    return sol, cert


@pytest.fixture(scope="module")
def sim2():
    sim = trajrep.paper.simulation(2, N)
    return (sim, *solve(sim.problem, sim.solver(**IMPLICIT)))


def test_factored_riccati_equals_the_one_shot_solve():
    rng = np.random.default_rng(0)
    K, n, m, r = 12, 3, 2, 2
    F = jnp.asarray(np.eye(n) + 0.1 * rng.standard_normal((K, n, n)))
    P, Q = (jnp.asarray(0.1 * rng.standard_normal((K, n, m))) for _ in range(2))
    D = jnp.asarray(rng.standard_normal((K + 1, r, n)))
    A = rng.standard_normal((K + 1, m, m))
    H = jnp.asarray(A @ np.swapaxes(A, 1, 2) + np.eye(m))
    O = jnp.asarray(0.1 * rng.standard_normal((K, m, m)))
    # Under jax.jit: one program each, not one small compilation per operation.
    factor = jax.jit(lq_factor)(F, P, Q, D, H, O)
    for _ in range(2):  # one factorisation, several right-hand sides
        g = jnp.asarray(rng.standard_normal((K + 1, m)))
        zeros = jnp.zeros((K + 1, r))
        _, du, _ = jax.jit(solve_lq)(F, P, Q, jnp.zeros((K, n)), D, zeros, H, O, g, jnp.zeros(n))
        np.testing.assert_allclose(jax.jit(lq_solve)(factor, g), du, rtol=1e-12, atol=1e-12)


def test_sim2_converges_on_the_decay_law(sim2):
    sim, sol, cert = sim2
    gamma = sim.gamma
    assert sol.status == trajrep.Status.CONVERGED, sol.message
    assert sol.reason == trajrep.StopReason.TARGET
    e0, e1 = float(sol.error_initial.sum()), float(sol.error_final.sum())
    assert e1 <= 1e-10 * e0
    theta, e = sol.history()
    rate = -np.polyfit(theta, np.log(e.sum(axis=1)), 1)[0]  # over the whole run
    assert rate == pytest.approx(gamma, rel=0.02)
    assert float(sol.theta_final) == pytest.approx(math.log(1e10) / gamma, rel=0.05)
    # The interior control (t <= 0.8 T) is the exact 2π/T to 1e-3 (mean).
    t = np.asarray(sol.ts)
    interior = t <= 0.8 * t[-1]
    err = np.abs(np.asarray(sol.controls)[interior] - 2 * np.pi / 5.0)
    assert err.mean() <= 1e-3
    assert bool(cert.ok)


# Simulation 3's flow runs to the resolution limit of the grid: the 1 % certificate below
# needs N = 200 there (at N = 100 the gap is 1.9 %); Simulation 1 meets it at N.
@pytest.mark.parametrize("k, num_steps", [(1, N), (3, 200)])
def test_tracking_ends_with_a_reason_and_a_certified_error(k, num_steps):
    sim = trajrep.paper.simulation(k, num_steps)
    sol, cert = solve(sim.problem, sim.solver(**IMPLICIT))
    explicit, _ = solve(sim.problem, sim.solver(theta_solver=diffrax.Tsit5()))
    assert int(sol.status) in (trajrep.Status.SATURATED, trajrep.Status.UNRESOLVED), sol.message
    assert sol.reason_name in ("rate", "step_rate", "law", "grid")
    # Further down the law than the explicit θ integrator, which stalls on its step floor.
    assert explicit.status == trajrep.Status.STALLED, explicit.message
    assert float(sol.error_final[0]) < 0.6 * float(explicit.error_final[0])
    assert float(sol.theta_final) > float(explicit.theta_final)
    # The discrete and the certified error agree within 1 % at the end.
    assert float(cert.relative_gap) <= 0.01


@pytest.mark.parametrize(
    "k, control, fixed",
    [(2, None, False), (2, None, True), (2, "legendre", False), (2, "legendre", True)],
    ids=["class4", "class2", "class3", "class1"],
)
def test_all_four_classes_converge_on_sim2(k, control, fixed):
    ctrl = trajrep.LegendreControl(12) if control == "legendre" else None
    sim = trajrep.paper.simulation(k, 100, control=ctrl)
    options = IMPLICIT
    if fixed:  # a linearly implicit Euler step with a fixed Δθ: an LM step on the flow
        options = dict(theta_solver=trajrep.RosenbrockW("euler"), dtheta=1.0 / sim.gamma)
    sol = trajrep.solve(sim.problem, sim.solver(**options))
    assert sol.status == trajrep.Status.CONVERGED, sol.message
    assert float(sol.error_final.sum()) <= 1e-10 * float(sol.error_initial.sum())


# --- A kinematic car with steering, written as a user would (benchmarks/flow.py) --------


def test_car_lane_change_ends_with_a_precise_reason_and_exact_start_converges():
    problem, exact = lane_change(100)
    # The damping as an array (the default value, then a smaller one): one compiled solve
    # serves both (a float would be a compile-time constant, a second program).
    default = jnp.asarray(trajrep.ThetaFlow().damping)
    implicit = trajrep.ThetaFlow(gamma=4.0, damping=default, **IMPLICIT)
    sol = trajrep.solve(problem, implicit)
    # Either the target, or stopped short of it: the task is admissible, never "saturated".
    reasons = (trajrep.StopReason.TARGET, trajrep.StopReason.STOPPED_SHORT)
    assert int(sol.reason) in reasons, sol.message
    assert float(sol.error_final[0]) <= 1e-5 * float(sol.error_initial[0])
    # With a smaller singularity-robust damping it reaches the target.
    small = jnp.asarray(1e-10)
    fine = trajrep.solve(problem, trajrep.ThetaFlow(gamma=4.0, damping=small, **IMPLICIT))
    assert fine.status == trajrep.Status.CONVERGED, fine.message
    # A start at the exact solution (of the discrete problem) ends converged at once, with
    # the linearly implicit and with the paper's explicit θ integrator.
    for solver in (
        implicit,
        trajrep.ThetaFlow(4.0, diffrax.Tsit5()),
    ):
        at_exact = trajrep.solve(problem, solver, u0=exact)
        assert at_exact.status == trajrep.Status.CONVERGED, at_exact.message
        assert int(at_exact.num_steps) == 0


def test_car_figure_eight_from_a_straight_line_names_why_it_stopped():
    problem = figure_eight(100)
    sol = trajrep.solve(problem, trajrep.ThetaFlow(gamma=4.0, **IMPLICIT))
    # The figure-eight is admissible: the target, the grid's limit, or stopped short of it.
    assert sol.reason_name in ("target", "grid", "stopped_short"), sol.message
    assert float(sol.error_final[0]) < 0.05 * float(sol.error_initial[0])
    assert len(sol.message) > 20


def test_fixed_step_without_dtheta_is_refused():
    with pytest.raises(ValueError, match="RosenbrockW\\('euler'\\) has no error estimate"):
        trajrep.ThetaFlow(theta_solver=trajrep.RosenbrockW("euler"))
    with pytest.raises(ValueError, match="method must be one of"):
        trajrep.RosenbrockW("ros3")


def test_batched_linearly_implicit_flow_equals_separate_solves():
    # Under vmap the kernels round differently (~1e-15); the adaptive θ-controller carries
    # that further than an explicit one does, but not past 1e-4.
    sim = trajrep.paper.simulation(3, N)
    solver = sim.solver(**IMPLICIT)
    u0 = jnp.stack([sim.problem.u0, 1.1 * sim.problem.u0])
    sols = trajrep.solve_batch(sim.problem, solver, u0=u0)
    for i in range(2):
        single = trajrep.solve(sim.problem, solver, u0=u0[i])
        assert int(sols.status[i]) == int(single.status)
        np.testing.assert_allclose(sols.error_final[i], single.error_final, rtol=1e-4)
    # Both members succeed, so throw=True returns the same batch (the program is shared;
    # the check runs on its result).
    assert all(trajrep.Status(int(s)).successful for s in np.asarray(sols.status))
    checked = trajrep.solve_batch(sim.problem, solver, u0=u0, throw=True)
    np.testing.assert_array_equal(checked.control, sols.control)
    np.testing.assert_array_equal(checked.status, sols.status)


@pytest.mark.parametrize("substeps", [1, 4])
def test_the_grid_checks_reintegration_sees_the_exact_control(substeps):
    # The sampled control's fine stage controls (fixed blends of an interval's two
    # samples) equal the generic ones (u(t) evaluated at each fine time), and with one
    # substep the re-integration is the grid's own rollout.
    problem = trajrep.paper.simulation(3, 12).problem
    grid, control = problem.grid, problem.control
    p = problem.u0 + 0.1 * jnp.sin(jnp.arange(problem.u0.size).reshape(problem.u0.shape))
    blended = jax.jit(control.refined_stage_controls, static_argnums=2)(p, grid, substeps)
    generic = jax.jit(
        lambda p_, g: trajrep.AbstractControl.refined_stage_controls(control, p_, g, substeps)
    )(p, grid)
    assert blended.shape == (12 * substeps, 3, p.shape[1])
    np.testing.assert_allclose(blended, generic, rtol=0, atol=1e-14)
    fine = jax.jit(fine_tracking_error, static_argnums=2)(problem, p, substeps)
    coarse = jnp.sum(trajrep.RK4().tracking_errors(problem, p)[0])
    if substeps == 1:
        np.testing.assert_allclose(fine, coarse, rtol=1e-13)
    else:  # RK4's error falls by substeps^4: close to, but not equal to, the grid's
        assert 0 < abs(float(fine - coarse)) < 0.05 * float(coarse)
