"""Bad input fails at the API boundary with a message naming the parameter.

Each case builds something through the public API (``trajrep.Problem``,
``trajrep.solve`` or a solver's constructor) and asserts the error type and a
fragment of the message: the parameter, the expectation and what was given.
"""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import trajrep

jax.config.update("jax_enable_x64", True)

N = 20
T = 5.0


def circle(t):
    return jnp.stack([jnp.sin(t), -jnp.cos(t), t])


def make(**overrides):
    """A small unicycle problem (n=3, m=2, r=3), with ``overrides`` to Problem."""
    kwargs = dict(
        system=trajrep.systems.Unicycle(),
        task=trajrep.ScalarTaskMap(circle),
        q0=jnp.zeros(3),
        u0=jnp.full((N + 1, 2), 0.5),
        horizon=T,
        num_steps=N,
    )
    kwargs.update(overrides)
    return trajrep.Problem(**kwargs)


def fsys(drift=None, cm=None, out=None, n=2, m=1):
    return trajrep.FunctionSystem(
        drift or (lambda q: jnp.zeros(n)),
        cm or (lambda q: jnp.ones((n, m))),
        out or (lambda q: q),
        n,
        m,
    )


class NotASystem:
    state_dim = 3
    control_dim = 2


# (id, overrides to Problem, exception type, fragments of the message)
PROBLEM_CASES = [
    ("q0 shape", dict(q0=jnp.zeros(2)), ValueError, ["q0 must have shape (3,)", "got shape (2,)"]),
    ("q0 nan", dict(q0=jnp.array([0.0, jnp.nan, 0.0])), ValueError, ["q0 must be finite"]),
    ("q0 inf", dict(q0=jnp.array([0.0, 0.0, jnp.inf])), ValueError, ["q0 must be finite"]),
    ("u0 m", dict(u0=jnp.zeros((N + 1, 1))), ValueError, ["u0 must have shape (21, 2)", "(21, 1)"]),
    ("u0 rows", dict(u0=jnp.zeros((N, 2))), ValueError, ["u0 must have shape (21, 2)", "(20, 2)"]),
    ("u0 nan", dict(u0=jnp.full((N + 1, 2), jnp.nan)), ValueError, ["u0 must be finite"]),
    ("N=1", dict(num_steps=1), ValueError, ["num_steps (N) must be an int >= 2", "got 1"]),
    ("N=0", dict(num_steps=0), ValueError, ["num_steps (N) must be an int >= 2", "got 0"]),
    ("N float", dict(num_steps=20.5), TypeError, ["num_steps (N) must be an int", "20.5"]),
    ("N bool", dict(num_steps=True), TypeError, ["num_steps (N) must be an int", "True"]),
    ("T=0", dict(horizon=0.0), ValueError, ["horizon (T) must be a finite number > 0", "0.0"]),
    ("T<0", dict(horizon=-1.0), ValueError, ["horizon (T) must be a finite number > 0", "-1.0"]),
    ("T inf", dict(horizon=float("inf")), ValueError, ["horizon (T)", "inf"]),
    ("T nan", dict(horizon=float("nan")), ValueError, ["horizon (T)", "nan"]),
    ("T str", dict(horizon="5"), TypeError, ["horizon (T) must be a finite number", "'5'"]),
    ("T vector", dict(horizon=np.array([1.0, 2.0])), TypeError, ["horizon (T)"]),
    (
        "weights 0",
        dict(task=trajrep.ScalarTaskMap(circle, weights=0.0)),
        ValueError,
        ["weights must be finite and > 0", "0.0"],
    ),
    (
        "weights <0",
        dict(task=trajrep.VectorTaskMap(circle, weights=jnp.array([1.0, -1.0, 1.0]))),
        ValueError,
        ["weights must be finite and > 0", "-1"],
    ),
    (
        "weights nan",
        dict(task=trajrep.ScalarTaskMap(circle, weights=jnp.array([1.0, jnp.nan, 1.0]))),
        ValueError,
        ["weights must be finite and > 0", "nan"],
    ),
    (
        "weights shape",
        dict(task=trajrep.ScalarTaskMap(circle, weights=jnp.ones(4))),
        ValueError,
        ["weights must be a scalar or shape (3,)", "got shape (4,)"],
    ),
    (
        "weights(t) shape",
        dict(task=trajrep.ScalarTaskMap(circle, weights=lambda t: jnp.ones(2) * t)),
        ValueError,
        ["weights W(t) must return a scalar or shape (3,)", "(2,)"],
    ),
    (
        "weights(t) <0",
        dict(task=trajrep.ScalarTaskMap(circle, weights=lambda t: jnp.ones(3) * (1.0 - t))),
        ValueError,
        ["weights W(t) must be finite and > 0", "W([0.0, 1.25, 2.5, 3.75, 5.0])"],
    ),
    (
        "weights str",
        dict(task=trajrep.ScalarTaskMap(circle, weights="heavy")),
        TypeError,
        ["weights must be an array of real numbers", "heavy"],
    ),
    (
        "y_d shape",
        dict(task=trajrep.ScalarTaskMap(lambda t: jnp.stack([t, t]))),
        ValueError,
        ["desired output y_d(t) must have shape (3,)", "got (2,)"],
    ),
    (
        "y_d untraceable",
        dict(task=trajrep.ScalarTaskMap(lambda t: t[0] * jnp.ones(3))),
        TypeError,
        ["the desired output y_d(t) failed", "shape ()"],
    ),
    (
        "y_d not callable",
        dict(task=trajrep.ScalarTaskMap(jnp.zeros(3))),
        TypeError,
        ["desired output y_d must be a function"],
    ),
    (
        "drift shape",
        dict(system=fsys(drift=lambda q: jnp.zeros(3)), q0=jnp.zeros(2), u0=jnp.zeros((N + 1, 1))),
        ValueError,
        ["FunctionSystem.drift(q) must return shape (2,)", "got shape (3,)"],
    ),
    (
        "G shape",
        dict(system=fsys(cm=lambda q: jnp.ones(2)), q0=jnp.zeros(2), u0=jnp.zeros((N + 1, 1))),
        ValueError,
        ["FunctionSystem.control_matrix(q) must return shape (2, 1)", "got shape (2,)"],
    ),
    (
        "output scalar",
        dict(
            system=fsys(out=lambda q: jnp.sum(q)),
            q0=jnp.zeros(2),
            u0=jnp.zeros((N + 1, 1)),
        ),
        ValueError,
        ["FunctionSystem.output(q) must return a vector of shape (r,)", "()"],
    ),
    (
        "drift raises",
        dict(
            system=fsys(drift=lambda q: q @ jnp.ones((3, 3))),
            q0=jnp.zeros(2),
            u0=jnp.zeros((N + 1, 1)),
        ),
        TypeError,
        ["FunctionSystem.drift(q) failed when called on an array of shape (2,)"],
    ),
    (
        "state_dim 0",
        dict(system=fsys(n=0), q0=jnp.zeros(0), u0=jnp.zeros((N + 1, 1))),
        ValueError,
        ["FunctionSystem.state_dim must be an int >= 1", "got 0"],
    ),
    (
        "not a system",
        dict(system=NotASystem()),
        TypeError,
        ["system must be a trajrep.ControlAffineSystem", "NotASystem"],
    ),
    (
        "not a task",
        dict(task=circle),
        TypeError,
        ["task must be a trajrep task map", "function"],
    ),
    (
        "not a control",
        dict(control="legendre"),
        TypeError,
        ["control must be a trajrep control representation", "str"],
    ),
]


@pytest.mark.parametrize(
    "overrides, exc, fragments", [c[1:] for c in PROBLEM_CASES], ids=[c[0] for c in PROBLEM_CASES]
)
def test_bad_problem(overrides, exc, fragments):
    with pytest.raises(exc) as info:
        make(**overrides)
    for fragment in fragments:
        assert fragment in str(info.value), str(info.value)


def test_good_problem_passes():
    # The checks must not reject the ordinary case, nor a positive callable weight.
    make()
    make(task=trajrep.VectorTaskMap(circle, weights=lambda t: 1.0 + t * jnp.ones(3)))
    make(control=trajrep.LegendreControl(4), u0=lambda t: jnp.stack([t, 1.0 + 0 * t]))


def test_problem_under_vmap_skips_traced_checks():
    # A horizon batched by vmap is a tracer: the value checks must step aside.
    def build(T_):
        p = make(horizon=T_)
        return p.grid.step

    steps = jax.vmap(build)(jnp.array([1.0, 2.0]))
    np.testing.assert_allclose(steps, [1.0 / N, 2.0 / N])


@pytest.fixture(scope="module")
def problem():
    return make()


# --- trajrep.solve -------------------------------------------------------------------------


def test_solve_not_a_problem():
    with pytest.raises(TypeError, match="problem must be a trajrep.Problem; got dict"):
        trajrep.solve({"q0": jnp.zeros(3)})


def test_solve_not_a_solver(problem):
    with pytest.raises(TypeError, match="solver must be a trajrep solver .*; got str"):
        trajrep.solve(problem, "tsit5")


def test_solve_u0_shape(problem):
    with pytest.raises(ValueError, match=r"u0 must have the shape of problem.u0, \(21, 2\)"):
        trajrep.solve(problem, u0=jnp.zeros((N + 1, 3)))


def test_solve_u0_nan(problem):
    u0 = jnp.zeros((N + 1, 2)).at[4, 1].set(jnp.nan)
    with pytest.raises(ValueError, match=r"u0 must be finite.*index \(4, 1\)"):
        trajrep.solve(problem, u0=u0)


def test_solve_u0_str(problem):
    with pytest.raises(TypeError, match="u0 must be an array of real numbers"):
        trajrep.solve(problem, u0="zeros")


# --- solver options (checked at construction) -------------------------------------------------

SOLVER_CASES = [
    ("gamma<0", dict(gamma=-1.0), ValueError, "gamma must be a finite number > 0; got -1.0"),
    ("gamma=0", dict(gamma=0.0), ValueError, "gamma must be a finite number > 0; got 0.0"),
    (
        "gamma nan",
        dict(gamma=float("nan")),
        ValueError,
        "gamma must be a finite number > 0; got nan",
    ),
    ("gamma inf", dict(gamma=jnp.inf), ValueError, "gamma must be a finite number > 0; got inf"),
    ("gamma str", dict(gamma="3"), TypeError, "gamma must be a finite number > 0; got '3'"),
    ("rtol=0", dict(rtol=0.0), ValueError, "rtol must be a finite number > 0 (or None"),
    ("atol<0", dict(atol=-1e-9), ValueError, "atol must be a finite number > 0 (or None"),
    ("dtheta=0", dict(dtheta=0.0), ValueError, "dtheta must be a finite number > 0"),
    ("max_steps=0", dict(max_steps=0), ValueError, "max_steps must be an int >= 1; got 0"),
    ("max_steps float", dict(max_steps=2.5), ValueError, "max_steps must be an int >= 1; got 2.5"),
    ("damping<0", dict(damping=-1e-6), ValueError, "damping must be a finite number >= 0"),
    ("saturation=0", dict(saturation=0.0), ValueError, "saturation must be a number in (0, 1)"),
    ("saturation>1", dict(saturation=1.5), ValueError, "saturation must be a number in (0, 1)"),
    ("target_rtol=0", dict(target_rtol=0.0), ValueError, "target_rtol must be a number in (0, 1)"),
    ("target_rtol=1", dict(target_rtol=1.0), ValueError, "target_rtol must be a number in (0, 1)"),
    ("theta_max<0", dict(theta_max=-1.0), ValueError, "theta_max must be a finite number > 0"),
    ("divergence<1", dict(divergence=0.5), ValueError, "divergence must be a finite number > 1"),
    (
        "theta_solver",
        dict(theta_solver="ode45"),
        TypeError,
        "theta_solver must be a diffrax solver",
    ),
    ("integrator", dict(integrator="rk4"), TypeError, "integrator must be a trajrep integrator"),
]


@pytest.mark.parametrize(
    "options, exc, message", [c[1:] for c in SOLVER_CASES], ids=[c[0] for c in SOLVER_CASES]
)
def test_check_solver(options, exc, message):
    with pytest.raises(exc) as info:
        trajrep.ThetaFlow(**options)
    assert message in str(info.value), str(info.value)


def test_check_solver_accepts_defaults_and_paper_classes():
    trajrep.ThetaFlow()
    trajrep.ThetaFlow(gamma=jnp.asarray(4.0), damping=0.0)
    trajrep.ThetaFlow(theta_solver=diffrax.Euler(), dtheta=0.05, dtheta_min=None)


def test_check_solver_not_a_solver(problem):
    with pytest.raises(TypeError, match="solver must be a trajrep solver"):
        trajrep.solve(problem, diffrax.Tsit5())


# Through trajrep.solve, on solvers changed with equinox.tree_at (which skips __init__ and so
# __check_init__): the entry point checks the options again. A small max_steps keeps an
# unchecked run short.
SOLVE_SOLVER_CASES = [
    ("gamma<0", dict(gamma=-1.0), ValueError, "gamma must be a finite number > 0; got -1.0"),
    ("saturation=0", dict(saturation=0.0), ValueError, "saturation must be a number in (0, 1)"),
    ("rtol=0", dict(rtol=0.0), ValueError, "rtol must be a finite number > 0 (or None"),
]


@pytest.mark.parametrize(
    "options, exc, message",
    [c[1:] for c in SOLVE_SOLVER_CASES],
    ids=[c[0] for c in SOLVE_SOLVER_CASES],
)
def test_solve_checks_solver(problem, options, exc, message):
    ((name, value),) = options.items()
    solver = eqx.tree_at(
        lambda s: getattr(s, name), trajrep.ThetaFlow(max_steps=4), value,
        is_leaf=lambda x: x is None,
    )  # fmt: skip
    with pytest.raises(exc) as info:
        trajrep.solve(problem, solver)
    assert message in str(info.value), str(info.value)


# --- Failures inside the solve: never CONVERGED, always a finite θ where it ended --------------


def _scalar_problem(drift, desired, q0, n_steps=50):
    system = trajrep.FunctionSystem(drift, lambda q: jnp.ones((1, 1)), lambda q: q, 1, 1)
    return trajrep.Problem(
        system,
        trajrep.ScalarTaskMap(desired),
        q0=jnp.array([q0]),
        u0=jnp.zeros((n_steps + 1, 1)),
        horizon=1.0,
        num_steps=n_steps,
    )


def assert_honest(sol):
    """A solution marked CONVERGED has no non-finite value anywhere; θ_final is finite."""
    assert np.isfinite(float(sol.theta_final))
    if int(sol.status) == trajrep.Status.CONVERGED:
        for leaf in jax.tree.leaves((sol.control, sol.states, sol.error_final)):
            assert np.all(np.isfinite(np.asarray(leaf)))


@pytest.fixture(scope="module")
def blowup_problem():
    # q' = q^2 + u from q0 = 2 escapes to infinity at t = 1/2 < T = 1: inf in the rollout.
    return _scalar_problem(lambda q: q**2, lambda t: jnp.zeros(1) + 0 * t, 2.0)


def test_blowup_rollout_is_diverged(blowup_problem):
    sol = trajrep.solve(blowup_problem, trajrep.ThetaFlow(max_steps=16))
    assert sol.status == trajrep.Status.DIVERGED, sol.status_name
    assert float(sol.theta_final) == 0.0
    assert not np.isfinite(np.asarray(sol.error_initial)).all()
    assert_honest(sol)


def test_throw_raises_on_divergence(blowup_problem):
    with pytest.raises(Exception, match="diverged"):
        sol = trajrep.solve(blowup_problem, trajrep.ThetaFlow(max_steps=16), throw=True)
        jax.block_until_ready(sol)


def test_nan_desired_is_diverged():
    # y_d(t) is NaN for t > 1/2: e_T is NaN from the start.
    problem = _scalar_problem(
        lambda q: jnp.zeros(1), lambda t: jnp.where(t > 0.5, jnp.nan, t)[None], 0.0
    )
    sol = trajrep.solve(problem, trajrep.ThetaFlow(max_steps=16))
    assert sol.status == trajrep.Status.DIVERGED, sol.status_name
    assert_honest(sol)


@pytest.fixture(scope="module")
def escape_problem():
    # q' = q^2 + u from q0 = 1/2 is finite on [0, 1] for u = 0, but the target y_d = 50
    # pushes u up until the rollout escapes to infinity: the blow-up happens mid-flow.
    return _scalar_problem(lambda q: q**2, lambda t: jnp.full((1,), 50.0) + 0 * t, 0.5)


def test_midflow_blowup_fixed_step_is_diverged(escape_problem):
    flow = trajrep.ThetaFlow(theta_solver=diffrax.Euler(), dtheta=0.5, max_steps=16)
    sol = trajrep.solve(escape_problem, flow)
    assert sol.status == trajrep.Status.DIVERGED, sol.status_name
    assert float(sol.theta_final) == pytest.approx(0.5)  # the θ where it happened
    assert np.isfinite(np.asarray(sol.error_initial)).all()
    assert_honest(sol)


def test_midflow_blowup_adaptive_is_not_converged(escape_problem):
    # Tsit5's trial steps see inf and are rejected until Δθ < dtheta_min/γ: the solve ends
    # at θ = 0 by the step floor (STALLED), or as DIVERGED when the smallest step blows up.
    # It must never be CONVERGED nor MAX_STEPS/THETA_MAX.
    sol = trajrep.solve(
        escape_problem, trajrep.ThetaFlow(theta_solver=diffrax.Tsit5(), max_steps=16)
    )
    assert int(sol.status) in (trajrep.Status.DIVERGED, trajrep.Status.STALLED), sol.message
    assert_honest(sol)


def test_step_budget_is_max_steps():
    sim = trajrep.paper.simulation(2, num_steps=50)
    sol = trajrep.solve(sim.problem, sim.solver(max_steps=3))
    assert sol.status == trajrep.Status.MAX_STEPS, sol.status_name
    assert int(sol.num_steps) <= 3
    assert_honest(sol)


def test_simulation_1_stops_below_a_tenth():
    # Non-admissible line (paper, Sim. 1): the error falls towards e* > 0 until the explicit
    # θ integrator's step floor stops it (STALLED, reason STEP_FLOOR).
    sim = trajrep.paper.simulation(1, num_steps=100)
    sol = trajrep.solve(sim.problem, sim.solver(theta_solver=diffrax.Tsit5()))
    assert sol.status == trajrep.Status.STALLED, sol.message
    assert sol.reason == trajrep.StopReason.STEP_FLOOR
    e0, e1 = float(sol.error_initial[0]), float(sol.error_final[0])
    assert 0.0 < e1 < 0.1 * e0
    assert_honest(sol)
