"""Gauss-Newton / Levenberg-Marquardt and the optax minimisers on K1 with a control penalty."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import trajrep
from trajrep._solver import GaussNewton, LevenbergMarquardt, OptaxMinimiser
from trajrep._solver._lq_model import penalty_blocks, residuals, riccati_model

jax.config.update("jax_enable_x64", True)


def circle_k1(num_steps):
    """Simulation 2 as a K1 problem: admissible circle, zero residual."""
    return trajrep.Problem(
        trajrep.systems.Unicycle(),
        trajrep.ScalarTaskMap(trajrep.paper.Circle(5.0)),
        q0=jnp.array([0.0, -1.0, 0.0]),
        u0=lambda t: jnp.stack([t / 4, t / 4]),
        horizon=5.0,
        num_steps=num_steps,
    )


def penalised(problem, rho, rate=0.0):
    problem = eqx.tree_at(lambda pr: pr.task.control_penalty, problem, rho)
    return eqx.tree_at(lambda pr: pr.task.rate_penalty, problem, rate)


def test_objective_is_the_integrators_error():
    problem = penalised(circle_k1(30), 1e-2, 1e-3)
    p = problem.u0 + 0.1
    e = jax.jit(lambda p_: trajrep.RK4().errors(problem, p_)[0])(p)
    objective = jax.jit(lambda p_: GaussNewton().objective(problem, p_))(p)
    np.testing.assert_allclose(objective, e[0], rtol=1e-13)


@pytest.fixture(scope="module")
def dense_least_squares():
    """A penalised problem, a control off its optimum, and the dense pieces of one step
    there: the residuals R, jacfwd's Jacobian J, the penalty's Hessian H, the mass matrix M
    and the gradient g (one compiled program, shared by the four cases below)."""
    problem = penalised(circle_k1(30), 1e-3, 1e-4)
    p = problem.u0 + 0.2 * jnp.sin(problem.grid.ts)[:, None]

    @jax.jit
    def dense(p):
        R = residuals(problem, p).ravel()
        J = jax.jacfwd(lambda p_: residuals(problem, p_))(p).reshape(R.size, p.size)
        grid, control = problem.grid, problem.control
        pen = lambda q: problem.task.penalty(q.reshape(p.shape), control, grid)  # noqa: E731
        H = jax.hessian(pen)(p.ravel())
        M = jnp.diag(jnp.repeat(control.mass_diagonal(grid), p.shape[1]))
        g = J.T @ R + jax.grad(pen)(p.ravel())
        return J, H, M, g

    return problem, p, dense(p)


@pytest.mark.parametrize("linear_solver", ["cg", "riccati"])
@pytest.mark.parametrize("mu", [0.0, 0.3])
def test_one_step_is_the_dense_least_squares_solution(mu, linear_solver, dense_least_squares):
    """(J^T J + H_P + mu M) delta = -g by CG or by the Riccati recursion equals the
    dense solve with jacfwd's Jacobian."""
    problem, p, (J, H, M, g) = dense_least_squares
    solver = GaussNewton(cg_max_iter=2000, linear_solver=linear_solver)
    if linear_solver == "cg":
        delta, pred, iters = jax.jit(lambda p_: solver.direction(problem, p_, mu, rtol=1e-15))(p)
        assert int(iters) > 5
    else:
        assert solver.uses_riccati(problem)
        model = jax.jit(lambda p_: riccati_model(problem, solver.integrator, p_))(p)
        delta, pred = jax.jit(lambda mo: solver.riccati_step(problem, mo, mu))(model)
    dense = -jnp.linalg.solve(J.T @ J + H + mu * M, g)
    if linear_solver == "riccati":
        np.testing.assert_allclose(model.grad.ravel(), g, rtol=1e-10, atol=1e-12)
    err = jnp.linalg.norm(delta.ravel() - dense) / jnp.linalg.norm(dense)
    assert err < 1e-8
    np.testing.assert_allclose(pred, -(g @ dense + 0.5 * dense @ (J.T @ J + H) @ dense), rtol=1e-8)


@pytest.fixture(scope="module", params=["riccati", "cg"])
def gn_circle(request):
    solver = GaussNewton(max_steps=30, gtol=1e-15, linear_solver=request.param)
    return trajrep.solve(circle_k1(30), solver)


def test_gauss_newton_converges_quadratically_on_sim2(gn_circle):
    """Zero residual: e_{k+1} <= C e_k^2 once in the local regime, down to round-off."""
    sol = gn_circle
    assert sol.status == trajrep.Status.CONVERGED
    _, err = sol.history()
    e = err[:, 0]
    assert e[-1] < 1e-25 * e[0]
    assert np.all(np.diff(e) < 0)
    local = [k for k in range(len(e) - 1) if 1e-25 < e[k + 1] and e[k] < 1e-1]
    assert len(local) >= 2
    for k in local:  # a bounded constant (linear convergence would make it blow up)
        assert e[k + 1] <= 1e3 * e[k] ** 2, (k, e[k], e[k + 1])
    # The order of convergence, log e_{k+1} / log e_k, is near 2 (not 1: not linear).
    orders = [np.log(e[k + 1]) / np.log(e[k]) for k in local if e[k] < 1e-3]
    assert min(orders) > 1.7


def test_gauss_newton_rejects_a_vector_task_map():
    sim = trajrep.paper.simulation(2, 20)
    with pytest.raises(TypeError, match="ScalarTaskMap"):
        trajrep.solve(sim.problem, GaussNewton())


@pytest.fixture(scope="module")
def sim1_regularised():
    # N = 100 with rho = 1e-2: `trajrep solve 1 --method multiple-shooting --rho 1e-2` of
    # tests/test_cli.py, so its multiple-shooting program (the "auto" one below) is shared.
    problem = penalised(trajrep.paper.simulation(1, 100).problem, 1e-2)
    lm = trajrep.solve(problem, LevenbergMarquardt(max_steps=100))
    lbfgs = trajrep.solve(problem, OptaxMinimiser(max_steps=500))
    return problem, lm, lbfgs


def test_lm_and_lbfgs_reach_the_same_regularised_optimum(sim1_regularised):
    problem, lm, lbfgs = sim1_regularised
    assert lm.status == trajrep.Status.CONVERGED
    assert lbfgs.status == trajrep.Status.CONVERGED
    e_lm, e_bfgs = float(lm.error_final[0]), float(lbfgs.error_final[0])
    assert e_lm < 0.1 * float(lm.error_initial[0])
    np.testing.assert_allclose(e_lm, e_bfgs, rtol=1e-6)
    # Optimality: the L2 gradient of the penalised objective vanishes at LM's optimum.
    lin = trajrep.linearise(problem, trajrep.RK4(), lm.control)
    g0 = trajrep.linearise(problem, trajrep.RK4(), problem.u0).alpha
    assert jnp.linalg.norm(lin.alpha) < 1e-6 * jnp.linalg.norm(g0)
    # The tracking part is what the penalty leaves: positive and below the objective.
    assert 0 < float(lm.tracking_error_final[0]) < e_lm
    # Histories follow the flow's conventions.
    theta, err = lm.history()
    assert len(theta) == int(lm.num_steps) + 1
    np.testing.assert_allclose(err[-1], lm.error_final, rtol=1e-10)
    assert np.all(np.diff(err[:, 0]) < 0)


def test_adam_lowers_the_objective():
    problem = penalised(trajrep.paper.simulation(1, 50).problem, 1e-2)
    sol = trajrep.solve(problem, OptaxMinimiser(optax.adam(3e-2), max_steps=60))
    assert sol.status == trajrep.Status.MAX_STEPS
    assert float(sol.error_final[0]) < 0.5 * float(sol.error_initial[0])
    assert np.all(np.isfinite(sol.controls))


def test_gauss_newton_vmaps_over_initial_controls():
    problem = penalised(circle_k1(20), 1e-2)
    u0 = jnp.stack([problem.u0, problem.u0 + 0.1])
    solver = LevenbergMarquardt(max_steps=40)
    sols = jax.vmap(lambda u: trajrep.solve(problem, solver, u0=u))(u0)
    assert np.all(np.asarray(sols.status) == trajrep.Status.CONVERGED)
    np.testing.assert_allclose(sols.error_final[0], sols.error_final[1], rtol=1e-8)


def test_penalty_blocks_are_the_dense_hessian_blocks():
    problem = penalised(circle_k1(10), 1e-2, 3e-3)
    p = problem.u0 + 0.3
    diag, off = jax.jit(lambda p_: penalty_blocks(problem, p_))(p)
    K, m = p.shape
    pen = lambda q: problem.task.penalty(q.reshape(p.shape), problem.control, problem.grid)  # noqa: E731
    Hd = jax.jit(jax.hessian(pen))(p.ravel()).reshape(K, m, K, m)
    for k in range(K):
        np.testing.assert_allclose(diag[k], Hd[k, :, k, :], rtol=1e-12, atol=1e-14)
    for k in range(K - 1):
        np.testing.assert_allclose(off[k], Hd[k, :, k + 1, :], rtol=1e-12, atol=1e-14)
    assert np.max(np.abs(off)) > 0  # the rate penalty couples neighbours


def test_riccati_needs_a_sampled_control():
    problem = trajrep.paper.simulation(1, 20, control=trajrep.LegendreControl(degree=4)).problem
    with pytest.raises(ValueError, match="SampledControl"):
        trajrep.solve(problem, GaussNewton(linear_solver="riccati"))
    with pytest.raises(TypeError, match="SampledControl"):
        trajrep.solve(problem, trajrep.MultipleShooting())
    # "auto" falls back to CG there.
    assert not GaussNewton().uses_riccati(problem)


@pytest.fixture(scope="module")
def multiple_shooting(sim1_regularised):
    problem = sim1_regularised[0]
    solves = {
        h: trajrep.solve(problem, trajrep.MultipleShooting(hessian=h, max_steps=200))
        for h in ["exact", "gauss-newton"]
    }
    solves["auto"] = trajrep.solve(problem, trajrep.MultipleShooting())  # the default, "auto"
    return solves["exact"], solves["gauss-newton"], solves["auto"]


def test_multiple_shooting_reaches_the_single_shooting_optimum(sim1_regularised, multiple_shooting):
    problem, lm, _ = sim1_regularised
    for sol in multiple_shooting:
        assert sol.status == trajrep.Status.CONVERGED
        np.testing.assert_allclose(sol.error_final, lm.error_final, rtol=1e-8)
        np.testing.assert_allclose(sol.control, lm.control, atol=1e-5 * np.max(np.abs(lm.control)))
    # Its defects vanish: the reported states are the rollout of its control.
    exact = multiple_shooting[0]
    ms = trajrep.MultipleShooting()
    d = ms.defects(problem, exact.states, exact.control)
    assert float(jnp.max(jnp.abs(d))) < 1e-12


def test_exact_hessian_needs_fewer_iterations_than_gauss_newton(multiple_shooting):
    exact, gn, auto = multiple_shooting
    assert int(exact.num_steps) + int(exact.num_rejected) < int(gn.num_steps)
    assert int(auto.num_steps) + int(auto.num_rejected) < int(gn.num_steps)


def test_multiple_shootings_memory_does_not_grow_with_max_steps():
    problem = trajrep.paper.simulation(3, num_steps=12).problem
    p0 = problem.u0

    def size(max_steps):
        solver = trajrep.MultipleShooting(max_steps=max_steps)
        shapes = jax.eval_shape(lambda p: solver.init(problem, p)[0], p0)
        return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(shapes))

    assert size(10**9) == size(10**4) < 10**5
