"""The ECSA route: the extended problem's components by hand, its control representation, and
a θ-flow that reaches a feasible point of a constrained problem."""

import re

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import trajrep
from trajrep.systems import Unicycle

jax.config.update("jax_enable_x64", True)

N = 20

# The README's flow for the extended problem (every test solve shares its program).
FLOW = trajrep.ThetaFlow(
    target_rtol=1e-15, target_atol=1e-14, law_tolerance=30.0, saturation=1e-6,
    grid_tolerance=None,
)  # fmt: skip


@pytest.fixture(scope="module")
def park():
    problem = trajrep.planning.parallel_park(N)
    return problem, trajrep.extend_problem(problem)


def worst_violation(problem, controls):
    """The largest violation of the original constraints under ``controls``, by RK4."""
    _, X = trajrep.RK4().errors(problem, controls)
    viol = problem.constraints.violations(X, controls, problem.grid.ts)
    return max(float(v) for v in viol.values())


def test_extended_components_are_the_goal_residuals_and_violation_integrals(park):
    problem, ext = park
    rng = np.random.default_rng(0)
    v = jnp.asarray(rng.normal(size=ext.u0.shape))
    e, X = trajrep.RK4().errors(ext, v)
    U = ext.control_values(v)
    X_ref = trajrep.RK4().rollout(problem, U)  # the same trajectory under the samples u
    np.testing.assert_allclose(X, X_ref, atol=1e-13)
    X = np.asarray(X)
    goal = np.array([0.0, 1.0, 0.0])
    h = 3.0 / N
    w = np.full(N + 1, h)
    w[[0, -1]] = h / 2
    rows = np.stack(
        [X[:, 0] - 0.25, X[:, 1] - 1.001, -0.25 - X[:, 0], -0.001 - X[:, 1]], axis=1
    )  # the finite state bounds: upper x, y, then lower x, y
    expected = np.concatenate(
        [0.5 * (X[-1] - goal) ** 2, 0.5 * (N / 3.0) * w @ np.maximum(rows, 0.0) ** 2]
    )
    np.testing.assert_allclose(e, expected, rtol=1e-12, atol=1e-15)


def test_boxed_control_samples_stay_strictly_inside_the_bounds(park):
    _, ext = park
    v = jnp.linspace(-40.0, 40.0, 2 * (N + 1)).reshape(N + 1, 2)
    u = np.asarray(ext.control_values(v))
    assert np.all(u >= -2.0) and np.all(u <= 2.0)
    v0 = ext.control.parameters(jnp.full((N + 1, 2), 0.3))
    np.testing.assert_allclose(ext.control_values(v0), 0.3, rtol=1e-12)
    # The midpoint stage is the mean of the samples: the control is linear between them.
    nodes, mids = ext.control.stage_values(v, ext.grid)
    np.testing.assert_allclose(mids, 0.5 * (nodes[:-1] + nodes[1:]))


def test_theta_flow_reaches_a_feasible_point_along_the_decay_law(park):
    problem, ext = park
    sol = trajrep.solve(ext, FLOW, throw=True)
    assert sol.status == trajrep.Status.CONVERGED, sol.message
    assert sol.reason == trajrep.StopReason.TARGET
    assert worst_violation(problem, sol.controls) <= 1e-6  # extend_problem's tolerance
    # The goal components (which start positive and stay so) fall by the law's factor
    # e^{-γθ} overall, to within a factor e^{10} at every saved θ.
    theta, e = sol.history()
    law = np.exp(-theta)
    for i in range(3):
        if e[0, i] > 0:
            ratio = e[:, i] / (e[0, i] * law)
            keep = e[:, i] > 1e-25
            assert np.all(np.abs(np.log(ratio[keep])) < 10.0)
    assert np.sum(e[-1]) <= 1e-14


def test_extend_problem_rejects_what_it_cannot_extend():
    system = Unicycle()

    def make(**kw):
        return trajrep.Problem(
            system,
            trajrep.ScalarTaskMap(trajrep.planning.Pose(jnp.ones(3))),
            jnp.zeros(3),
            lambda t: jnp.full((2,), 0.1),
            2.0,
            8,
            constraints=trajrep.Constraints(system, **kw) if kw else None,
        )

    with pytest.raises(ValueError, match="needs a problem with constraints"):
        trajrep.extend_problem(make())
    with pytest.raises(ValueError, match="path constraints c\\(q, u, t\\) may involve the control"):
        trajrep.extend_problem(make(path=lambda q, u, t: q[:1] - 5.0))
    with pytest.raises(ValueError, match=r"channels \[1\] have one only"):
        trajrep.extend_problem(make(u_lower=[-1.0, 0.0], u_upper=[1.0, np.inf], goal=jnp.ones(3)))
    with pytest.raises(ValueError, match=r"channels \[0\] have equal bounds"):
        trajrep.extend_problem(make(u_lower=[1.0, -1.0], u_upper=[1.0, 1.0], goal=jnp.ones(3)))
    with pytest.raises(ValueError, match="no goal and no state rows"):
        trajrep.extend_problem(make(u_lower=-1.0, u_upper=1.0))
    legendre = eqx.tree_at(
        lambda p: (p.control, p.u0),
        make(goal=jnp.ones(3)),
        (trajrep.LegendreControl(3), jnp.zeros((4, 2))),
    )
    with pytest.raises(TypeError, match="needs a problem with a SampledControl"):
        trajrep.extend_problem(legendre)


@pytest.fixture(scope="module")
def slow_park(park):
    """Parallel park with |u_i| <= 0.2: in 3 s the car covers at most 0.6 m, and the goal
    is 1 m sideways (the same arrays' shapes and layout: the same compiled programs)."""
    problem, _ = park
    slow = eqx.tree_at(
        lambda p: (p.constraints.u_lower, p.constraints.u_upper),
        problem,
        (jnp.full(2, -0.2, jnp.float64), jnp.full(2, 0.2, jnp.float64)),  # not weakly typed
    )
    return slow, trajrep.extend_problem(slow)


def test_an_unreachable_goal_ends_infeasible_and_throw_raises(slow_park):
    problem, ext = slow_park
    sol = trajrep.solve(ext, FLOW)
    assert sol.status == trajrep.Status.INFEASIBLE, sol.message
    assert sol.reason == trajrep.StopReason.UNMET
    assert not trajrep.Status(int(sol.status)).successful
    # Independently: the goal is missed by far more than the tolerance.
    _, X = trajrep.RK4().errors(problem, sol.controls)
    assert float(jnp.max(jnp.abs(X[-1] - jnp.array([0.0, 1.0, 0.0])))) > 0.3
    assert worst_violation(problem, sol.controls) > 0.3
    with pytest.raises(Exception, match=re.escape(
        "trajrep.solve: the solve ended infeasible: the flow on the extended (ECSA) problem "
        "stopped with the goal or a constraint missed by more than extend_problem's tolerance"
    )):  # fmt: skip
        jax.block_until_ready(trajrep.solve(ext, FLOW, throw=True))


def test_the_tolerance_decides_what_counts_as_met(slow_park):
    # The same flow, with a tolerance above the miss: the flow's own stop stands.
    problem, _ = slow_park
    loose = trajrep.extend_problem(problem, tolerance=10.0)
    sol = trajrep.solve(loose, FLOW)
    assert trajrep.Status(int(sol.status)).successful, sol.message
    assert sol.reason != trajrep.StopReason.UNMET
    miss = float(loose.system.worst_violation(sol.states))
    assert 0.3 < miss <= 10.0
    assert miss == pytest.approx(worst_violation(problem, sol.controls), rel=1e-12)


@pytest.mark.parametrize(
    "kwargs, exc, message",
    [
        (dict(goal_weight=-1.0), ValueError, "goal_weight must be a finite number > 0; got -1.0"),
        (dict(goal_weight=np.nan), ValueError, "goal_weight must be a finite number > 0; got nan"),
        (dict(goal_weight="1"), TypeError, "goal_weight must be a finite number > 0; got '1'"),
        (
            dict(goal_weight=[1.0, 2.0]),
            TypeError,
            "goal_weight must be a finite number > 0; got [1.0, 2.0]",
        ),
        (
            dict(violation_weight=0.0),
            ValueError,
            "violation_weight must be a finite number > 0 (or None: N / T); got 0.0",
        ),
        (
            dict(violation_weight=np.inf),
            ValueError,
            "violation_weight must be a finite number > 0 (or None: N / T); got inf",
        ),
        (dict(tolerance=0.0), ValueError, "tolerance must be a finite number > 0; got 0.0"),
        (dict(tolerance=None), TypeError, "tolerance must be a finite number > 0; got None"),
        (dict(tolerance=-1e-6), ValueError, "tolerance must be a finite number > 0; got -1e-06"),
    ],
)
def test_extend_problem_checks_its_arguments(park, kwargs, exc, message):
    problem, _ = park
    with pytest.raises(exc, match=re.escape(message)):
        trajrep.extend_problem(problem, **kwargs)


def test_extend_problem_needs_a_problem():
    with pytest.raises(TypeError, match=re.escape("problem must be a trajrep.Problem; got dict")):
        trajrep.extend_problem({"constraints": None})


@pytest.mark.parametrize(
    "where, value, exc, message",
    [
        (lambda p: p.system.tolerance, -1.0, ValueError, "tolerance must be a finite number > 0"),
        (
            lambda p: p.system.constraints.q_upper,
            jnp.array([0.25, 1.001, 0.5]),
            ValueError,
            "q_upper[2] was made finite after construction (q_upper[2] = 0.5)",
        ),
        (
            lambda p: p.system.constraints,
            "bounds",
            TypeError,
            "ExtendedSystem constraints must be trajrep.Constraints; got str",
        ),
    ],
)
def test_extended_problem_changed_by_tree_at_is_checked_by_solve(park, where, value, exc, message):
    _, ext = park
    bad = eqx.tree_at(where, ext, value)
    with pytest.raises(exc, match=re.escape(message)):
        trajrep.solve(bad, FLOW)
