"""The θ-flow (13) on the paper's three simulations: decay law, statuses, classes, vmap.

The decay-law and class tests use the paper's explicit θ integrators (Tsit5 at tight
tolerances, explicit Euler): they test the flow's mathematics, which holds for any
integrator. The default linearly implicit integrator has its own tests
(``tests/test_stiff_flow.py``).
"""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import trajrep

N = 100


def exponential_stretch(sol, gamma):
    """(theta, log e_T) on the leading part of the history where the law holds to 5 %."""
    theta, err = sol.history()
    log_e = np.log(err.sum(axis=1))
    lag = log_e - log_e[0] + gamma * theta
    keep = np.cumprod(np.abs(lag) < 0.05).astype(bool)
    return theta[keep], log_e[keep]


@pytest.fixture(scope="module", params=[1, 2, 3])
def paper_run(request):
    sim = trajrep.paper.simulation(request.param, N)
    return sim, trajrep.solve(sim.problem, sim.solver(theta_solver=diffrax.Tsit5()))


def test_decay_law(paper_run):
    """The fitted rate of log e_T over the exponential stretch is within 2 % of γ."""
    sim, sol = paper_run
    theta, log_e = exponential_stretch(sol, sim.gamma)
    assert len(theta) >= 5 and theta[-1] > 0.3
    assert log_e[0] - log_e[-1] > 1.0  # the stretch spans more than a factor e
    rate = -np.polyfit(theta, log_e, 1)[0]
    assert abs(rate / sim.gamma - 1) < 0.02


def test_history_is_consistent(paper_run):
    sim, sol = paper_run
    theta, err = sol.history()
    assert len(theta) == int(sol.num_steps) + 1
    np.testing.assert_allclose(err[0], sol.error_initial, rtol=1e-12)
    np.testing.assert_allclose(theta[-1], sol.theta_final, rtol=1e-12)
    np.testing.assert_allclose(err[-1], sol.error_final, rtol=1e-10)
    assert int(sol.num_evaluations) > int(sol.num_steps)


def test_sim1_explicit_stops_at_positive_error():
    sim = trajrep.paper.simulation(1, N)
    sol = trajrep.solve(sim.problem, sim.solver(theta_solver=diffrax.Tsit5()))
    # The explicit θ integrator stops at its step floor on the way to the plateau.
    assert sol.status == trajrep.Status.STALLED, sol.message
    assert sol.reason == trajrep.StopReason.STEP_FLOOR
    e = float(sol.error_final[0])
    assert 1e-3 < e < 0.05 * float(sol.error_initial[0])
    assert np.all(np.isfinite(sol.controls))


def test_sim2_recovers_the_exact_control():
    """Reproduction: u = (2π/T, 2π/T) is the exact answer.

    In the continuum alpha(T) = B^T(T) lambda(T) = 0 (the costate vanishes at
    t = T), so the flow barely moves u(T); on the grid alpha at the last node
    is O(h). We therefore check the interior; u0(T) = T/4 = 1.25 already lies
    next to 2π/5.
    """
    sim = trajrep.paper.simulation(2, N)
    sol = trajrep.solve(sim.problem, sim.solver())
    ok = (trajrep.Status.CONVERGED, trajrep.Status.SATURATED, trajrep.Status.STALLED)
    assert int(sol.status) in ok, sol.message
    assert float(jnp.sum(sol.error_final)) < 1e-5 * float(jnp.sum(sol.error_initial))
    u = np.asarray(sol.controls)
    interior = u[N // 10 : -N // 10]
    assert np.max(np.abs(interior - 2 * np.pi / 5)) < 0.05
    assert np.mean(np.abs(interior - 2 * np.pi / 5)) < 0.01


def test_sim3_distance_to_circle_shrinks_along_t():
    sim = trajrep.paper.simulation(3, N)
    sol = trajrep.solve(sim.problem, sim.solver())
    assert float(sol.error_final[0]) < 0.3 * float(sol.error_initial[0])
    dist = np.linalg.norm(np.asarray(sol.outputs - sol.desired)[:, :2], axis=1)
    q = len(dist) // 4
    assert dist[0] == pytest.approx(1.0)
    assert dist[-q:].mean() < 0.5 * dist[:q].mean()


CLASSES = {
    1: dict(theta_solver=diffrax.Euler(), dtheta=0.02, control=trajrep.LegendreControl(12)),
    2: dict(theta_solver=diffrax.Euler(), dtheta=0.02, control=None),
    3: dict(theta_solver=diffrax.Tsit5(), dtheta=None, control=trajrep.LegendreControl(12)),
    4: dict(theta_solver=diffrax.Tsit5(), dtheta=None, control=None),
}


@pytest.mark.parametrize("klass", sorted(CLASSES))
def test_all_four_classes_solve_sim2(klass):
    opts = dict(CLASSES[klass])
    sim = trajrep.paper.simulation(2, N, control=opts.pop("control"))
    sol = trajrep.solve(sim.problem, sim.solver(max_steps=1024, **opts))
    ok = (trajrep.Status.CONVERGED, trajrep.Status.SATURATED, trajrep.Status.STALLED)
    assert int(sol.status) in ok, sol.message
    assert float(jnp.sum(sol.error_final)) < 1e-4 * float(jnp.sum(sol.error_initial))


def test_vmap_over_initial_controls_equals_separate_solves():
    sim = trajrep.paper.simulation(3, 100)
    solver = sim.solver(theta_solver=diffrax.Tsit5())
    scales = jnp.linspace(0.8, 1.2, 8)
    u0s = sim.problem.u0[None] * scales[:, None, None]
    batched = jax.vmap(lambda u: trajrep.solve(sim.problem, solver, u0=u))(u0s)
    for i in range(8):
        single = trajrep.solve(sim.problem, solver, u0=u0s[i])
        # Vectorised kernels round differently (~1e-15); the adaptive θ-controller
        # carries that to ~1e-9 over a solve, far below any tolerance that matters.
        np.testing.assert_allclose(batched.control[i], single.control, rtol=1e-7, atol=1e-10)
        np.testing.assert_allclose(batched.error_final[i], single.error_final, rtol=1e-7)
        assert int(batched.status[i]) == int(single.status)
        assert int(batched.num_steps[i]) == int(single.num_steps)


@pytest.mark.parametrize(
    "options",
    [
        dict(theta_solver=diffrax.Tsit5()),  # the paper's: explicit, adaptive Δθ
        dict(theta_solver=diffrax.Tsit5(), dtheta=0.05),  # explicit, fixed Δθ
        dict(),  # the linearly implicit default
    ],
    ids=["explicit-adaptive", "explicit-fixed", "linearly-implicit"],
)
def test_a_start_with_zero_error_is_converged_at_once(options):
    # A unicycle at rest on a desired output that stays at its start: u = 0 gives e_T = 0
    # exactly, where e_T(0) scales nothing (the damping) and the realised rate is 0/0.
    system = trajrep.systems.Unicycle()
    task = trajrep.ScalarTaskMap(lambda t: jnp.zeros(3))
    problem = trajrep.Problem(system, task, jnp.zeros(3), lambda t: jnp.zeros(2) + 0.0 * t, 2.0, 10)
    assert float(trajrep.RK4().errors(problem, problem.u0)[0][0]) == 0.0
    sol = trajrep.solve(problem, trajrep.ThetaFlow(**options))
    assert sol.status == trajrep.Status.CONVERGED, sol.message
    assert sol.reason == trajrep.StopReason.TARGET
    assert int(sol.num_steps) == 0 and float(sol.progress_final) == 0.0
    np.testing.assert_array_equal(sol.control, problem.u0)
    assert float(sol.error_final[0]) == 0.0


class CountingUnicycle(trajrep.systems.Unicycle):
    traces: list = eqx.field(static=True, default_factory=list)

    def drift(self, q):
        self.traces.append(1)  # runs only while JAX traces
        return super().drift(q)


def test_second_call_does_not_recompile():
    system = CountingUnicycle()
    base = trajrep.paper.simulation(3, 60).problem
    problem = trajrep.Problem(system, base.task, base.q0, base.u0, 10.0, 60)
    solver = trajrep.ThetaFlow(gamma=4.0)
    trajrep.solve(problem, solver)
    count = len(system.traces)
    assert count > 0
    # The entry point's checks evaluate the system's shapes (a trace of drift) on every call;
    # the solve itself must not trace again.
    problem.check()
    per_check = len(system.traces) - count
    assert per_check < count
    sol = trajrep.solve(problem, solver, u0=problem.u0 * 1.1)
    assert len(system.traces) == count + 2 * per_check
    assert np.isfinite(float(sol.error_final[0]))
    # throw=True checks the result after the solve's program: the same program, no trace.
    assert trajrep.Status(int(sol.status)).successful
    checked = trajrep.solve(problem, solver, u0=problem.u0 * 1.1, throw=True)
    assert len(system.traces) == count + 3 * per_check
    np.testing.assert_array_equal(checked.control, sol.control)
