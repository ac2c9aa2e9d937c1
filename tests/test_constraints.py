"""Bad specifications of constraints, goals and weights end in clear errors naming the problem."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import trajrep
from trajrep.systems import Unicycle

jax.config.update("jax_enable_x64", True)


def problem(constraints=None, **task):
    return trajrep.Problem(
        Unicycle(),
        trajrep.ScalarTaskMap(trajrep.planning.Pose(jnp.array([1.0, 1.0, 0.0])), **task),
        q0=jnp.zeros(3),
        u0=lambda t: jnp.full((2,), 0.1) + 0 * t,
        horizon=2.0,
        num_steps=8,
        constraints=constraints,
    )


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (
            dict(u_lower=[1.0, 0.0], u_upper=[0.5, 1.0]),
            r"u_lower must be <= u_upper; got u_lower\[0\] = 1.0 > u_upper\[0\] = 0.5",
        ),
        (dict(q_lower=2.0, q_upper=1.0), r"q_lower must be <= q_upper"),
        (
            dict(u_upper=[1.0, 2.0, 3.0]),
            r"u_upper must be a scalar or have shape \(2,\); got shape \(3,\)",
        ),
        (dict(u_lower=[np.nan, 0.0]), "u_lower must not contain NaN"),
        (dict(u_upper=-np.inf), r"u_upper must not contain -inf"),
        (dict(q_lower=np.inf), r"q_lower must not contain \+inf"),
        (dict(goal=[1.0, 2.0]), r"goal must have shape \(3,\)"),
        (
            dict(goal=[1.0, 2.0, 0.0], goal_indices=(0, 3)),
            r"goal_indices must be distinct state indices in \[0, 3\)",
        ),
        (dict(goal=[1.0, 2.0, 0.0], goal_indices=(1, 1)), "goal_indices must be distinct"),
        (dict(goal_indices=(0,)), "goal_indices given without a goal"),
        (dict(obstacles=[object()]), r"obstacles\[0\] must be a trajrep obstacle"),
        (
            dict(obstacles=[trajrep.Circle(jnp.zeros(2), 1.0, indices=(2, 3))]),
            r"obstacles\[0\] uses state indices \(2, 3\)",
        ),
        (dict(path="x <= 1"), r"path must be a function c\(q, u, t\)"),
    ],
)
def test_bad_constraints(kwargs, match):
    with pytest.raises((TypeError, ValueError), match=match):
        trajrep.Constraints(Unicycle(), **kwargs)


def test_constraints_need_the_dimensions():
    with pytest.raises(TypeError, match="needs the system"):
        trajrep.Constraints(u_lower=0.0)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: trajrep.Circle(jnp.zeros(3), 1.0), r"Circle center must have shape \(2,\)"),
        (lambda: trajrep.Circle(jnp.zeros(2), -1.0), "Circle radius must be a finite number > 0"),
        (lambda: trajrep.Circle(jnp.array([0.0, np.inf]), 1.0), "Circle center must be finite"),
        (
            lambda: trajrep.Box(jnp.zeros(2), jnp.array([1.0, 0.0])),
            "Box half_size must be finite and > 0",
        ),
        (lambda: trajrep.Box(jnp.zeros(2), jnp.ones(2), power=3), "Box power must be an even int"),
        (
            lambda: trajrep.Circle(jnp.zeros(2), 1.0, indices=[0, 1]),
            "Circle indices must be a tuple",
        ),
    ],
)
def test_bad_obstacles(make, match):
    with pytest.raises((TypeError, ValueError), match=match):
        make()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (
            dict(q_lower=[0.5, -1.0, -1.0]),
            r"q0 violates the state bounds: component 0 is 0.0, outside "
            r"\[q_lower, q_upper\] = \[0.5, inf\]",
        ),
        (
            dict(obstacles=[trajrep.Circle(jnp.array([0.1, 0.0]), 0.5)]),
            r"q0 lies inside obstacles\[0\] \(Circle\)",
        ),
        (
            dict(goal=[1.0, 1.0, 0.0], obstacles=[trajrep.Circle(jnp.array([1.0, 1.2]), 0.5)]),
            r"the goal lies inside obstacles\[0\]",
        ),
        (
            dict(
                goal=[1.0, 1.0, 0.0],
                obstacles=[trajrep.Box(jnp.array([1.0, 1.0]), jnp.array([0.2, 0.2]))],
            ),
            r"the goal lies inside obstacles\[0\] \(Box\)",
        ),
        (
            dict(goal=[5.0, 1.0, 0.0], q_upper=[2.0, 2.0, np.inf]),
            "the goal violates the state bounds: component 0 is 5.0",
        ),
        (
            dict(path=lambda q, u, t: jnp.ones((2, 2))),
            r"path constraint c\(q, u, t\) must return a vector",
        ),
        (dict(path=lambda q, u, t: q @ jnp.ones(5)), r"the path constraint c\(q, u, t\) failed"),
    ],
)
def test_bad_constraints_against_the_problem(kwargs, match):
    with pytest.raises((TypeError, ValueError), match=match):
        problem(trajrep.Constraints(Unicycle(), **kwargs))


def test_goal_components_outside_goal_indices_are_free():
    # Only x and y are constrained: a heading outside the bounds is not checked.
    cons = trajrep.Constraints(
        Unicycle(), goal=[1.0, 1.0, 9.0], goal_indices=(0, 1), q_upper=[2.0, 2.0, 1.0]
    )
    problem(cons)
    np.testing.assert_allclose(cons.terminal(jnp.array([1.5, 0.5, 7.0])), [0.5, -0.5])


def test_constraints_built_for_another_system():
    cons = trajrep.Constraints(state_dim=4, control_dim=1, u_upper=1.0)
    with pytest.raises(
        ValueError, match="constraints were built for n=4, m=1; the system Unicycle has n=3, m=2"
    ):
        problem(cons)
    with pytest.raises(TypeError, match="constraints must be trajrep.Constraints"):
        problem({"u_upper": 1.0})


@pytest.mark.parametrize(
    "task, match",
    [
        (
            dict(control_penalty=jnp.array([1.0, 1.0, 1.0])),
            r"control_penalty must be a scalar or have shape \(2,\) \(control_dim m\)",
        ),
        (
            dict(control_penalty=jnp.array([1.0, -1.0])),
            "control_penalty must be a vector of finite numbers >= 0",
        ),
        (
            dict(terminal_weights=jnp.array([1.0, 1.0])),
            r"terminal_weights must be a scalar or have shape \(3,\) \(output_dim r\)",
        ),
        (dict(terminal_weights=-1.0), "terminal_weights must be a finite number >= 0"),
    ],
)
def test_bad_weights(task, match):
    with pytest.raises(ValueError, match=match):
        problem(**task)


def test_solvers_without_constraints_refuse_a_constrained_problem():
    p = problem(trajrep.Constraints(Unicycle(), u_upper=1.0))
    for solver in (trajrep.ThetaFlow(), trajrep.GaussNewton(), trajrep.MultipleShooting()):
        with pytest.raises(TypeError, match=f"{type(solver).__name__} does not impose constraints"):
            trajrep.solve(p, solver)
    with pytest.raises(ValueError, match="goal must be one of 'elastic', 'equality'"):
        trajrep.InteriorPoint(goal="soft")
    with pytest.raises(ValueError, match="goal_penalty must be a finite number > 0"):
        trajrep.InteriorPoint(goal_penalty=0.0)
    with pytest.raises(TypeError, match="InteriorPoint needs a SampledControl"):
        p2 = eqx.tree_at(
            lambda q: (q.control, q.u0), p, (trajrep.LegendreControl(3), jnp.zeros((4, 2)))
        )
        trajrep.solve(p2, trajrep.InteriorPoint())


def test_unknown_planning_problem():
    with pytest.raises(ValueError, match="unknown planning problem 'valet'; choose one of"):
        trajrep.planning.problem("valet")


def test_box_obstacle_contains_the_box_and_its_corners():
    box = trajrep.Box(jnp.array([1.0, 2.0]), jnp.array([0.5, 0.25]))
    inside = [[1.0, 2.0], [1.5, 2.25], [0.5, 1.75], [1.49, 2.0]]  # centre, corners, a side
    for p in inside:
        assert float(box(jnp.array(p + [0.0]))[0]) >= 0.0
    assert float(box(jnp.array([1.0, 2.4, 0.0]))[0]) < 0.0  # 1.6 half-heights above the centre


def test_terminal_cost_and_per_channel_penalty_in_the_objective():
    """e_T = trapezoid running cost + sum_j rho_j/2 int u_j^2 + 1/2 W_f |q(T) - q_f|^2, by hand."""
    rho, wf = jnp.array([0.5, 2.0]), jnp.array([1.0, 3.0, 0.0])
    p = problem(control_penalty=rho, terminal_weights=wf)
    sol = trajrep.solve(p, trajrep.GaussNewton(max_steps=1))
    q, u, ts = np.asarray(sol.states), np.asarray(sol.controls), np.asarray(sol.ts)
    r = q - np.array([1.0, 1.0, 0.0])
    h = ts[1] - ts[0]
    w = np.full(len(ts), h)
    w[[0, -1]] = h / 2
    expected = 0.5 * w @ np.sum(r**2, axis=1) + 0.5 * w @ (u**2 @ np.asarray(rho))
    expected += 0.5 * np.sum(np.asarray(wf) * r[-1] ** 2)
    assert float(sol.error_final[0]) == pytest.approx(expected, rel=1e-12)
