"""The car escape and trailer dock problems: trajrep.planning against the NumPy reference
(benchmarks/planning_problems.py) at a small N, without solving: the objective of a given
control, the constraint values, the trailer car's vector field, and the problems' checks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import trajrep
from benchmarks import planning_problems as reference

jax.config.update("jax_enable_x64", True)

N = 20
NAMES = ["car_escape", "trailer_dock"]


def _pair(name):
    return trajrep.planning.problem(name, N), getattr(reference, name)(N)


def _control(ref, seed):
    """The problem's initial control plus noise big enough to break the control bounds and
    move the path into obstacles."""
    rng = np.random.default_rng(seed)
    return ref.u_guess + 1.5 * rng.normal(size=ref.u_guess.shape)


def _trajrep_objective(problem, U):
    """trajrep's e_T + penalty of the control U: RK4 rollout, the task map's trapezoid sum,
    terminal cost and control penalty."""
    states = trajrep.RK4().rollout(problem, U)
    grid = problem.grid
    ys = jax.vmap(problem.system.output)(states)
    e = problem.task.errors(grid.ts, grid.trapezoid_weights, ys)
    return states, float(e[0] + problem.task.penalty(U, problem.control, grid))


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("seed", [0, 1])
def test_objective_equals_the_reference(name, seed):
    problem, ref = _pair(name)
    U = _control(ref, seed)
    states, value = _trajrep_objective(problem, jnp.asarray(U))
    X = reference.rollout(ref, U)
    np.testing.assert_allclose(np.asarray(states), X, rtol=0, atol=1e-12)
    assert value == pytest.approx(reference.objective(ref, X, U), rel=1e-12)


@pytest.mark.parametrize("name", NAMES)
def test_the_initial_control_is_the_reference_guess(name):
    problem, ref = _pair(name)
    np.testing.assert_array_equal(np.asarray(problem.u0), ref.u_guess)
    np.testing.assert_allclose(
        np.asarray(trajrep.RK4().rollout(problem, problem.u0)), ref.q_guess, atol=1e-12
    )


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("seed", [0, 1])
def test_constraint_values_agree_with_the_reference(name, seed):
    problem, ref = _pair(name)
    U = _control(ref, seed)
    X = reference.rollout(ref, U)
    cons = problem.constraints
    ts = problem.grid.ts
    rows = np.asarray(cons.values(jnp.asarray(X), jnp.asarray(U), ts))
    parts = reference.constraint_values(ref, X, U)
    # Row order: control upper, lower; state upper, lower; obstacles (trajrep._constraints).
    nc = cons.num_control_rows
    nb = len(cons._q_upper_idx) + len(cons._q_lower_idx)
    obstacle_rows = rows[1:, nc + nb : nc + nb + len(ref.obstacles)]
    reference_rows = np.stack([c.value(X[1:]) for c in ref.obstacles], axis=-1)
    np.testing.assert_allclose(obstacle_rows, reference_rows, rtol=0, atol=1e-12)
    viol = {k: float(v) for k, v in cons.violations(jnp.asarray(X), jnp.asarray(U), ts).items()}
    assert viol["control"] == pytest.approx(parts["control"].max(), abs=1e-12)
    assert viol["control"] > 0  # the noise breaks the bounds: the comparison means something
    state_ref = max(parts["state"][1:].max(initial=0.0), parts["obstacles"][1:].max(initial=0.0))
    assert viol["state"] == pytest.approx(state_ref, abs=1e-12)
    assert viol["terminal"] == pytest.approx(parts["terminal"].max(), abs=1e-12)
    assert viol["path"] == 0.0


def test_trailer_car_field_is_the_hand_written_formula():
    rng = np.random.default_rng(3)
    d = 1.7
    system = trajrep.systems.TrailerCar(d)
    for _ in range(20):
        x, y, th, be = rng.uniform(-3, 3, size=4)
        v, w = rng.uniform(-2, 2, size=2)
        expected = np.array(
            [
                v * np.cos(be) * np.cos(th),
                v * np.cos(be) * np.sin(th),
                v / d * np.sin(be),
                w - v / d * np.sin(be),
            ]
        )
        q, u = jnp.array([x, y, th, be]), jnp.array([v, w])
        np.testing.assert_allclose(np.asarray(system.vector_field(q, u)), expected, atol=1e-14)
        f_plus_gu = system.drift(q) + system.control_matrix(q) @ u
        np.testing.assert_allclose(np.asarray(f_plus_gu), expected, atol=1e-14)
        np.testing.assert_allclose(
            reference.trailer_car_field(np.array([x, y, th, be]), np.array([v, w]), d),
            expected,
            atol=1e-14,
        )
        # The hitch: the car's rear axle, d ahead of the trailer's axle, moving at v along
        # the car's heading θ + β (the trailer's rigid bar stays of length d).
        qdot = (jnp.asarray(expected),)
        hitch_velocity = jax.jvp(lambda q: system.car_pose(q)[:2], (q,), qdot)[1]
        np.testing.assert_allclose(
            np.asarray(hitch_velocity), v * np.array([np.cos(th + be), np.sin(th + be)]), atol=1e-13
        )


@pytest.mark.parametrize("name", NAMES)
def test_the_problem_is_well_posed(name):
    """q0 within the bounds and clear of the obstacles (also checked when the problem is
    built), the goal clear of the obstacles and within the bounds, the guess within the
    control bounds; the escape guess's rollout clear of every circle."""
    problem, ref = _pair(name)
    cons = problem.constraints
    for point in (ref.q0, ref.goal):
        assert np.all(ref.q_lower <= point) and np.all(point <= ref.q_upper)
        assert all(c.value(point) < 0 for c in ref.obstacles)
        assert all(np.all(np.asarray(ob(jnp.asarray(point))) < 0) for ob in cons.obstacles)
    np.testing.assert_array_equal(np.asarray(cons.goal), ref.goal)
    assert np.all(ref.u_guess <= ref.u_upper) and np.all(ref.u_guess >= ref.u_lower)
    if name == "car_escape":
        assert len(ref.obstacles) == cons.num_state_rows == 170  # one vectorised Circle
        X = reference.rollout(ref, ref.u_guess)
        assert max(reference.violations(ref, X, ref.u_guess)["obstacles"], 0.0) == 0.0
    # Building a problem whose q0 is inside an obstacle is refused.
    bad_q0 = np.array(ref.obstacles[0].center + (0.0,) * (ref.state_dim - 2))
    with pytest.raises(ValueError, match="obstacle"):
        trajrep.Problem(
            problem.system,
            problem.task,
            q0=jnp.asarray(bad_q0),
            u0=problem.u0,
            horizon=ref.horizon,
            num_steps=N,
            constraints=cons,
        )
