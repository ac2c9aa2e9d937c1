"""Bad specifications of constraints, goals and weights end in clear errors naming the problem."""

import re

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


# Constraints and obstacles changed with equinox.tree_at (which skips __init__): every
# field is checked again by the entry points, with the message a fresh one would get.
def bounded():
    return trajrep.Constraints(
        Unicycle(),
        u_lower=[-1.0, -1.0],
        u_upper=[1.0, 1.0],
        q_lower=[-5.0, -5.0, -np.inf],
        q_upper=[5.0, np.inf, np.inf],
        goal=[1.0, 1.0, 0.0],
        obstacles=[
            trajrep.Circle(jnp.array([3.0, 0.0]), 0.5),
            trajrep.Box(jnp.array([0.0, 3.0]), jnp.array([0.5, 0.5])),
        ],
    )


def no_goal():
    return trajrep.Constraints(Unicycle(), u_upper=1.0)


NONE = dict(is_leaf=lambda x: x is None)

# (id, constraints, where, value, tree_at options, exception, message)
TREE_AT_CONSTRAINTS = [
    ("u_lower nan", bounded, lambda c: c.u_lower, jnp.array([np.nan, -1.0]), {}, ValueError,
     "u_lower must not contain NaN; got [nan, -1.0]"),
    ("u_upper shape", bounded, lambda c: c.u_upper, jnp.ones(3), {}, ValueError,
     "u_upper must be a scalar or have shape (2,) (control_dim m); got shape (3,)"),
    ("u_upper order", bounded, lambda c: c.u_upper, jnp.array([1.0, -2.0]), {}, ValueError,
     "u_lower must be <= u_upper; got u_lower[1] = -1.0 > u_upper[1] = -2.0"),
    ("q_lower +inf", bounded, lambda c: c.q_lower, jnp.array([np.inf, -5.0, -np.inf]), {},
     ValueError, "q_lower must not contain +inf (no point satisfies it)"),
    ("q_upper made finite", bounded, lambda c: c.q_upper, jnp.array([5.0, 2.0, np.inf]), {},
     ValueError, "q_upper[1] was made finite after construction (q_upper[1] = 2.0); which "
     "bounds are finite fixes the constraint rows when Constraints are built: build a new "
     "trajrep.Constraints(...) with this q_upper"),
    ("q_lower made infinite", bounded, lambda c: c.q_lower,
     jnp.array([-5.0, -np.inf, -np.inf]), {}, ValueError,
     "q_lower[1] was made infinite after construction (q_lower[1] = -inf)"),
    ("u_lower made finite", no_goal, lambda c: c.u_lower, jnp.zeros(2), {}, ValueError,
     "u_lower[0] was made finite after construction (u_lower[0] = 0.0)"),
    ("goal nan", bounded, lambda c: c.goal, jnp.array([1.0, np.nan, 0.0]), {}, ValueError,
     "goal must be finite at goal_indices (0, 1, 2); got [1.0, nan, 0.0]"),
    ("goal shape", bounded, lambda c: c.goal, jnp.ones(2), {}, ValueError,
     "goal must have shape (3,) (state_dim n); got shape (2,)"),
    ("goal removed", bounded, lambda c: c.goal, None, {}, ValueError,
     "goal is None, but goal_indices = (0, 1, 2) (fixed when the Constraints were built)"),
    ("goal added", no_goal, lambda c: c.goal, jnp.ones(3), NONE, ValueError,
     "goal was set after construction, on Constraints built without a goal"),
    ("path", no_goal, lambda c: c.path, "x <= 1", NONE, TypeError,
     "path must be a function c(q, u, t) -> (p,); got 'x <= 1'"),
    ("obstacles kind", bounded, lambda c: c.obstacles[1], 3.0, {}, TypeError,
     "obstacles[1] must be a trajrep obstacle (trajrep.Circle, trajrep.Box); got float"),
    ("obstacles list", bounded, lambda c: c.obstacles, [], {}, TypeError,
     "obstacles must be a tuple of trajrep obstacles; got list"),
    ("radius negative", bounded, lambda c: c.obstacles[0].radius, jnp.asarray(-0.5), {},
     ValueError, "obstacles[0]: Circle radius must be a finite number > 0; got -0.5"),
    ("radius zero", bounded, lambda c: c.obstacles[0].radius, 0.0, {}, ValueError,
     "obstacles[0]: Circle radius must be a finite number > 0; got 0.0"),
    ("radius nan", bounded, lambda c: c.obstacles[0].radius, jnp.asarray(np.nan), {},
     ValueError, "obstacles[0]: Circle radius must be a finite number > 0; got nan"),
    ("radius shape", bounded, lambda c: c.obstacles[0].radius, jnp.ones(2), {}, ValueError,
     "obstacles[0]: Circle radius must be a scalar or have shape (1,) (one per center); "
     "got shape (2,)"),
    ("circle center", bounded, lambda c: c.obstacles[0].center, jnp.array([np.inf, 0.0]), {},
     ValueError, "obstacles[0]: Circle center must be finite; got [inf, 0.0]"),
    ("circle center shape", bounded, lambda c: c.obstacles[0].center, jnp.zeros(3), {},
     ValueError, "obstacles[0]: Circle center must have shape (2,) (one per index in "
     "indices=(0, 1)); got shape (3,)"),
    ("box half_size", bounded, lambda c: c.obstacles[1].half_size, jnp.array([0.5, 0.0]), {},
     ValueError, "obstacles[1]: Box half_size must be finite and > 0; got [0.5, 0.0]"),
    ("box center", bounded, lambda c: c.obstacles[1].center, jnp.array([0.0, np.nan]), {},
     ValueError, "obstacles[1]: Box center must be finite; got [0.0, nan]"),
]  # fmt: skip


@pytest.mark.parametrize(
    "make, where, value, options, exc, message",
    [c[1:] for c in TREE_AT_CONSTRAINTS],
    ids=[c[0] for c in TREE_AT_CONSTRAINTS],
)
def test_constraints_changed_by_tree_at_are_checked(make, where, value, options, exc, message):
    bad = eqx.tree_at(where, make(), value, **options)
    states, controls, ts = jnp.zeros((9, 3)), jnp.zeros((9, 2)), jnp.linspace(0.0, 2.0, 9)
    with pytest.raises(exc, match=re.escape(message)):
        bad.violations(states, controls, ts)
    with pytest.raises(exc, match=re.escape(message)):
        problem(bad)  # a new problem with them
    # A problem changed with tree_at, through the solve (before anything is traced).
    good = problem(make())
    with pytest.raises(exc, match=re.escape(message)):
        trajrep.solve(eqx.tree_at(lambda p: where(p.constraints), good, value, **options),
                      trajrep.InteriorPoint())  # fmt: skip


def test_static_layout_cannot_be_changed_by_tree_at():
    # goal_indices and the obstacles' indices are static: equinox refuses to replace them.
    with pytest.raises(TypeError, match="not a leaf"):
        eqx.tree_at(lambda c: c.goal_indices, bounded(), (0,))
    with pytest.raises(TypeError, match="not a leaf"):
        eqx.tree_at(lambda c: c.obstacles[0].indices, bounded(), (1, 2))


def test_values_changed_by_tree_at_within_the_layout_are_honoured():
    cons = eqx.tree_at(
        lambda c: (c.q_upper, c.u_upper, c.obstacles[0].radius),
        bounded(),
        (jnp.array([0.5, np.inf, np.inf]), jnp.asarray(0.25), jnp.asarray(1.5)),  # a scalar
    )
    states = jnp.zeros((3, 3)).at[1:, 0].set(2.0)  # x = 2: 1.5 past q_upper, inside the circle
    controls = jnp.full((3, 2), 0.75)
    viol = cons.violations(states, controls, jnp.arange(3.0))
    assert float(viol["state"]) == pytest.approx(max(1.5, 1.5**2 - 1.0**2))
    assert float(viol["control"]) == pytest.approx(0.5)
    assert float(viol["terminal"]) == pytest.approx(1.0)  # |x - 1|, |y - 1| at (2, 0)


def test_traced_fields_are_not_checked():
    # Under vmap the radius is a tracer: the check skips it (a batch may hold any values).
    cons = bounded()
    states = jnp.zeros((3, 3)).at[:, 0].set(3.0)  # at the circle's centre

    def state_violation(r):
        c = eqx.tree_at(lambda c: c.obstacles[0].radius, cons, r)
        return c.violations(states, jnp.zeros((3, 2)), jnp.arange(3.0))["state"]

    out = jax.vmap(state_violation)(jnp.array([-1.0, 2.0]))
    np.testing.assert_allclose(out, [1.0, 4.0])  # r² either way


def test_a_nan_goal_is_rejected_at_construction():
    with pytest.raises(ValueError, match=re.escape("goal must be finite at goal_indices (0,)")):
        trajrep.Constraints(Unicycle(), goal=[np.nan, 0.0, 0.0], goal_indices=(0,))
    # Outside goal_indices the goal is ignored, so it need not be finite there.
    trajrep.Constraints(Unicycle(), goal=[1.0, 0.0, np.nan], goal_indices=(0, 1))


def test_an_obstacle_changed_by_tree_at_is_checked_when_constraints_are_built():
    bad = eqx.tree_at(lambda c: c.radius, trajrep.Circle(jnp.zeros(2), 1.0), jnp.asarray(-1.0))
    with pytest.raises(ValueError, match=re.escape(
        "obstacles[0]: Circle radius must be a finite number > 0; got -1.0"
    )):  # fmt: skip
        trajrep.Constraints(Unicycle(), obstacles=[bad])
