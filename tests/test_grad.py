"""Gradients through a solve: the θ-flow at a fixed θ and the implicit route.

Each route's ``jax.grad`` of the final tracking error of the paper's
Simulation 1 (small N) with respect to a system parameter (RR̄ ``l1``),
``q0``, a desired-trajectory parameter (the line's length) and a few more
(``γ``; the weights and ``ρ``) is compared with central finite differences of
the same jitted function. The implicit gradient is also compared with
``jax.grad`` through an unrolled Newton iteration (a different derivative of
the same stationary point), and run under ``jax.vmap``.
"""

import diffrax
import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

import trajrep
from trajrep._implicit import _objective, implicit_solve

jax.config.update("jax_enable_x64", True)

N = 40
RHO = 1e-2
FD_RTOL = 1e-5


def _real(x):
    # An explicit dtype: a weak-typed leaf would come back strong from ravel_pytree's
    # unravel (in the FD loop) and force a recompilation.
    return jnp.asarray(x, dtype=jnp.float64)


def _central_differences(value, params):
    """Central differences of ``value`` at ``params``, one per scalar leaf entry."""
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    out = []
    for i in range(flat.size):
        h = 1e-4 * max(abs(float(flat[i])), 0.05)
        up, down = value(unravel(flat.at[i].add(h))), value(unravel(flat.at[i].add(-h)))
        out.append((float(up) - float(down)) / (2 * h))
    return np.array(out)


def _flat(tree):
    return np.asarray(jax.flatten_util.ravel_pytree(tree)[0])


def _assert_matches_fd(grad, fd, rtol=FD_RTOL):
    assert np.all(np.isfinite(grad)) and np.all(grad != 0.0)
    rel = np.abs(grad - fd) / np.abs(fd)
    assert np.all(rel <= rtol), f"relative errors {rel}"


# ----------------------------------------------------------------- implicit route


def _regularised(num_steps=N):
    sim = trajrep.paper.simulation(1, num_steps=num_steps)
    return eqx.tree_at(lambda pr: pr.task.control_penalty, sim.problem, RHO)


def _with(problem, params):
    """``problem`` with l1, q0, the line's length, the weights and ρ from ``params``."""
    l1, q0, length, weights, rho = params
    return eqx.tree_at(
        lambda pr: (
            pr.system.l1,
            pr.q0,
            pr.task.desired.length,
            pr.task.weights,
            pr.task.control_penalty,
        ),
        problem,
        (l1, q0, length, weights, rho),
    )


IMPLICIT_PARAMS = (
    _real(0.5),
    _real([0.1, -0.2, 0.0, 0.0]),
    _real(1.0),
    _real([1.0, 1.0]),
    _real(RHO),
)
SOLVER = trajrep.LevenbergMarquardt()

# XLA's default optimisation level for the programs whose outputs are compared to the rounding
# level: two programs compiled alike at this level round alike (here, bit for bit), while at
# the level-0 code generation of the test run (see conftest.py) they differ by ~1e-12.
XLA_DEFAULT_LEVEL = {"xla_backend_optimization_level": 3}


@pytest.fixture(scope="module")
def implicit_case():
    problem = _regularised()

    def final(params):
        # The final tracking error and the end angle of the first joint (a p*-dependent
        # field besides the errors): one reverse-mode program for both gradients.
        sol = implicit_solve(_with(problem, params), SOLVER)
        out = jnp.stack([sol.tracking_error_final[0], sol.states[-1, 0]])
        return out, (out, sol.status, sol.control)

    jacobian = jax.jit(jax.jacrev(final, has_aux=True), compiler_options=XLA_DEFAULT_LEVEL)

    def value_and_grad(params):
        # (value, (status, control)), gradient of the tracking error: rows 0.
        rows, (out, status, control) = jacobian(params)
        return (out[0], (status, control)), jax.tree_util.tree_map(lambda g: g[0], rows)

    (value, aux), grad = value_and_grad(IMPLICIT_PARAMS)
    return problem, value_and_grad, value, aux, grad, jacobian


def test_implicit_solve_is_a_converged_solve(implicit_case):
    problem, _, value, (status, control), *_ = implicit_case
    assert int(status) == trajrep.Status.CONVERGED
    solve = jax.jit(
        lambda params: trajrep.solve(_with(problem, params), SOLVER),
        compiler_options=XLA_DEFAULT_LEVEL,
    )
    sol = solve(IMPLICIT_PARAMS)
    np.testing.assert_allclose(float(value), float(sol.tracking_error_final[0]), rtol=1e-12)
    np.testing.assert_allclose(control, sol.control, rtol=0, atol=1e-12)


def test_implicit_gradient_matches_finite_differences(implicit_case):
    # l1 (system), q0, the line's length (y_d), the weights, ρ: all against central FD of the
    # same jitted value (same LM settings), which is a different solve at each point.
    _, value_and_grad, _, _, grad, _ = implicit_case
    fd = _central_differences(lambda p: value_and_grad(p)[0][0], IMPLICIT_PARAMS)
    _assert_matches_fd(_flat(grad), fd)


def test_implicit_gradient_matches_unrolled_newton(implicit_case):
    # The two derivatives of p*(φ) must agree: the implicit function theorem (CG on
    # Hessian-vector products, custom VJP) and forward-mode autodiff through a fixed number
    # of dense Newton steps on ∇Φ = 0 that start off the optimum.
    problem, _, _, (_, p_implicit), g_implicit, _ = implicit_case
    integ = trajrep.RK4()
    # A start that does not depend on φ, off the optimum, so the unrolled map's
    # derivative is that of the iteration, not of the start.
    wiggle = jnp.cos(jnp.linspace(0.0, 3.0, p_implicit.shape[0]))[:, None]
    p_start = jax.lax.stop_gradient(p_implicit) + 1e-3 * wiggle

    def newton(params, iterations=5):
        pr = _with(problem, params)
        shape = p_start.shape

        def phi(x):
            return _objective(pr, integ, x.reshape(shape))

        def step(_, x):
            return x - jnp.linalg.solve(jax.hessian(phi)(x), jax.grad(phi)(x))

        p = jax.lax.fori_loop(0, iterations, step, p_start.ravel()).reshape(shape)
        return integ.tracking_errors(pr, p)[0][0], p

    g_newton, p_newton = jax.jit(jax.jacfwd(newton, has_aux=True))(IMPLICIT_PARAMS)
    # LM stops at a relative gradient ~1e-9; Newton polishes to round-off.
    np.testing.assert_allclose(p_newton, p_implicit, rtol=0, atol=1e-6)
    np.testing.assert_allclose(_flat(g_implicit), _flat(g_newton), rtol=1e-6)


def test_implicit_gradient_under_vmap(implicit_case):
    # A batch of three l1 values gives the gradients of three separate (jitted) calls.
    problem, value_and_grad = implicit_case[:2]

    def final_tracking(l1):
        params = (l1,) + IMPLICIT_PARAMS[1:]
        return implicit_solve(_with(problem, params), SOLVER).tracking_error_final[0]

    l1s = _real([0.45, 0.5, 0.55])
    values, grads = jax.jit(jax.vmap(jax.value_and_grad(final_tracking)))(l1s)
    single = [value_and_grad((x,) + IMPLICIT_PARAMS[1:]) for x in l1s]
    # Batched and single solves round differently, and the iterative inner solve settles
    # on its optimum to ~1e-12 either way: equal to 1e-10, not to the last bit.
    np.testing.assert_allclose(values, [float(v) for (v, _), _ in single], rtol=1e-10)
    np.testing.assert_allclose(grads, [float(g[0]) for _, g in single], rtol=1e-9)
    assert np.unique(np.round(np.asarray(grads), 6)).size == 3  # three different gradients


def test_implicit_gradient_of_the_states(implicit_case):
    # Gradients reach every p*-dependent field, not only the errors: a scalar of the
    # states (the end angle of the first joint) against FD in l1.
    jacobian = implicit_case[-1]

    def end_angle(l1):
        rows, (out, _, _) = jacobian((_real(l1),) + IMPLICIT_PARAMS[1:])
        return float(out[1]), float(rows[0][1])

    g = end_angle(0.5)[1]
    h = 5e-5
    fd = (end_angle(0.5 + h)[0] - end_angle(0.5 - h)[0]) / (2 * h)
    assert g != 0.0 and g == pytest.approx(fd, rel=FD_RTOL)


def test_implicit_solve_rejects_bad_options():
    problem = _regularised(num_steps=10)
    with pytest.raises(ValueError, match="linear_solver_rtol"):
        implicit_solve(problem, linear_solver_rtol=0.0)
    with pytest.raises(ValueError, match="max_cg_iter"):
        implicit_solve(problem, max_cg_iter=0)
    with pytest.raises(TypeError, match="solver"):
        implicit_solve(problem, solver="lm")


# ------------------------------------------------------------ through the θ-flow

FLOW_PARAMS = (
    _real(0.5),
    _real([0.1, -0.2, 0.0, 0.0]),
    _real(1.0),
    _real(3.0),  # γ
)


@pytest.fixture(scope="module", params=["fixed", "adaptive", "implicit-fixed"])
def flow_case(request):
    # The paper's Simulation 1 (ρ = 0), the flow map at θ = 0.5, no stop rules.
    problem = trajrep.paper.simulation(1, num_steps=N).problem
    tsit5 = diffrax.Tsit5()
    if request.param == "fixed":  # Tsit5, fixed Δθ: a smooth map of φ
        options = dict(theta_solver=tsit5, dtheta=0.05, max_steps=16)
    elif request.param == "adaptive":  # adaptive Tsit5 (its PID controller)
        options = dict(theta_solver=tsit5, max_steps=64)
    else:  # the linearly implicit default, ROS34PW2 at a fixed Δθ
        options = dict(dtheta=0.05, max_steps=16)

    def final_tracking(params):
        l1, q0, length, gamma = params
        pr = eqx.tree_at(
            lambda pr: (pr.system.l1, pr.q0, pr.task.desired.length), problem, (l1, q0, length)
        )
        solver = trajrep.ThetaFlow(gamma=gamma, theta_max=0.5, stop_rules=False, **options)
        sol = trajrep.solve(pr, solver)
        return sol.tracking_error_final[0], sol.theta_final

    value_and_grad = jax.jit(jax.value_and_grad(final_tracking, has_aux=True))
    (value, theta), grad = value_and_grad(FLOW_PARAMS)
    return request.param, value_and_grad, value, theta, grad


def test_flow_gradient_matches_finite_differences(flow_case):
    kind, value_and_grad, value, theta, grad = flow_case
    assert float(theta) == pytest.approx(0.5)
    assert float(value) < 0.2  # the flow has lowered the error (e_T(0) is about 0.28)
    fd = _central_differences(lambda p: value_and_grad(p)[0][0], FLOW_PARAMS)
    # Fixed Δθ: the exact derivative of the discrete flow map (FD agrees to ~1e-9). Adaptive:
    # the step-size controller's own dependence on φ is not differentiated (~1e-6).
    _assert_matches_fd(_flat(grad), fd, rtol=FD_RTOL if kind == "adaptive" else 1e-7)


# ------------------------------------------- a vector task map (K2) through the flow


@pytest.fixture(scope="module", params=["fixed", "adaptive"])
def vector_flow_case(request):
    # The paper's Simulation 2 (unicycle, K2: one error component per state): the linearly
    # implicit default θ integrator weights each component's Gauss-Newton block by
    # sqrt(max(c_i, 0)), and a component with c_i <= 0 made that sqrt(0) put NaN into
    # every gradient. Fixed Δθ: the exact derivative of the discrete map. Adaptive (the
    # default controller): the step sizes are held, not differentiated.
    sim = trajrep.paper.simulation(2, num_steps=20)
    options = dict(dtheta=0.05, max_steps=10) if request.param == "fixed" else {}
    solver = sim.solver(theta_max=0.5, stop_rules=False, **options)

    def final_error(q0):
        sol = trajrep.solve(eqx.tree_at(lambda pr: pr.q0, sim.problem, q0), solver)
        return jnp.sum(sol.error_final)

    value_and_grad = jax.jit(jax.value_and_grad(final_error))
    q0 = _real([0.0, -1.0, 0.0])
    value, grad = value_and_grad(q0)
    return request.param, value_and_grad, q0, value, grad


def test_flow_gradient_of_a_vector_task_map_is_finite_and_matches_fd(vector_flow_case):
    kind, value_and_grad, q0, value, grad = vector_flow_case
    assert np.all(np.isfinite(grad)) and np.all(grad != 0.0)
    # Central differences of the same jitted flow, h = 1e-5 (the value is smooth in q0 to
    # ~1e-12 here, so the FD error is ~1e-7 relative).
    h = 1e-5
    fd = np.array(
        [
            (float(value_and_grad(q0.at[i].add(h))[0]) - float(value_and_grad(q0.at[i].add(-h))[0]))
            / (2 * h)
            for i in range(q0.size)
        ]
    )
    if kind == "fixed":
        np.testing.assert_allclose(grad, fd, rtol=1e-6)
    else:
        # FD also moves the adaptive steps, which the gradient holds: both approximate the
        # flow map's derivative to about the θ integrator's tolerance (1e-6 without stop
        # rules), so they agree to ~1e-4 relative to the gradient's size, not digit for
        # digit (at the stop-rule tolerance 3e-3 they part by 16 %).
        assert np.linalg.norm(grad - fd) <= 1e-3 * np.linalg.norm(fd), (grad, fd)
        # And an independent value: K2 makes every component follow the decay law (11),
        # e_T(θ) = e_T(0) exp(-γθ), so d e_T(θ)/d q0 = exp(-γθ) d e_T(0)/d q0 (one rollout).
        problem = trajrep.paper.simulation(2, num_steps=20).problem

        def initial_error(q):
            pr = eqx.tree_at(lambda pr: pr.q0, problem, q)
            return jnp.sum(trajrep.RK4().errors(pr, pr.u0)[0])

        law = np.exp(-4.0 * 0.5) * np.asarray(jax.grad(initial_error)(q0))
        assert np.linalg.norm(grad - law) <= 1e-3 * np.linalg.norm(law), (grad, law)


# --------------------------------------- every solver's gradient through trajrep.solve

ITERATIVE = {
    "GaussNewton": trajrep.GaussNewton(),
    "LevenbergMarquardt": trajrep.LevenbergMarquardt(),
    "MultipleShooting": trajrep.MultipleShooting(),
    # Converged tightly: L-BFGS's default gtol leaves p* (and FD across its solves) ~1e-3 off.
    "OptaxMinimiser": trajrep.OptaxMinimiser(max_steps=1000, gtol=1e-12, ftol=0.0),
    "InteriorPoint": trajrep.InteriorPoint(),
}


def _penalised_case(num_steps=20):
    """Simulation 1 with ρ > 0 and ``(q0, l1) -> final tracking error`` of a solve."""
    problem = _regularised(num_steps)

    def with_params(params):
        q0, l1 = params
        return eqx.tree_at(lambda pr: (pr.q0, pr.system.l1), problem, (q0, l1))

    return with_params, (_real([0.1, -0.2, 0.0, 0.0]), _real(0.5))


@pytest.mark.parametrize("name", list(ITERATIVE))
def test_every_solvers_gradient_is_right_or_a_clear_error(name):
    # jax.grad of trajrep.solve through an iterative solver: a TypeError at trace time that
    # says what to use (not JAX's "Reverse-mode differentiation does not work for
    # lax.while_loop" from deep inside, and not a derivative of the iterates in forward
    # mode). The θ-flow's gradients are the flow tests above.
    solver = ITERATIVE[name]
    with_params, params = _penalised_case()

    def final(params):
        return trajrep.solve(with_params(params), solver).tracking_error_final[0]

    expected = "not supported" if name == "InteriorPoint" else "trajrep.implicit_solve"
    with pytest.raises(TypeError, match=f"{name}'s iterations .* not differentiable") as info:
        jax.grad(final)(params)
    assert expected in str(info.value)
    with pytest.raises(TypeError, match="not differentiable"):
        jax.jvp(final, (params,), (params,))
    if name in ("InteriorPoint", "LevenbergMarquardt"):  # LM: the implicit tests above
        return
    # What the message names instead: the implicit gradient, against central differences
    # of the same jitted solve (h = 1e-4 relative; agreement to 1e-5 as for LM above).
    # L-BFGS's solves stop on a gradient test and FD across them is noisier (~5e-5), while
    # its implicit gradient is LM's to ~1e-8: 1e-4 for it.
    rtol = 1e-4 if name == "OptaxMinimiser" else FD_RTOL

    def implicit(params):
        sol = trajrep.implicit_solve(with_params(params), solver)
        return sol.tracking_error_final[0], sol.status

    value_and_grad = jax.jit(jax.value_and_grad(implicit, has_aux=True))
    (_, status), grad = value_and_grad(params)
    assert int(status) == trajrep.Status.CONVERGED
    fd = _central_differences(lambda p: value_and_grad(p)[0][0], params)
    _assert_matches_fd(_flat(grad), fd, rtol)


def test_implicit_solve_refuses_an_unconverged_solve():
    # An LM solve cut short by its budget has no stationary point: the gradient raises
    # (at run time, naming how the solve ended) instead of returning a wrong number; the
    # forward pass alone still returns the solution with its status.
    with_params, params = _penalised_case()
    solver = trajrep.LevenbergMarquardt(max_steps=2)
    sol = trajrep.implicit_solve(with_params(params), solver)
    assert sol.status == trajrep.Status.MAX_STEPS

    def final(params):
        return trajrep.implicit_solve(with_params(params), solver).tracking_error_final[0]

    with pytest.raises(Exception, match="implicit_solve: no gradient: the solve ended max_steps"):
        jax.block_until_ready(jax.grad(final)(params))


def test_implicit_solve_refuses_a_constrained_problem():
    problem = _regularised(num_steps=10)
    cons = trajrep.Constraints(state_dim=4, control_dim=1, u_upper=1.0)
    constrained = eqx.tree_at(lambda pr: pr.constraints, problem, cons, is_leaf=lambda x: x is None)
    with pytest.raises(TypeError, match="implicit_solve .* constraints"):
        implicit_solve(constrained, trajrep.InteriorPoint())
