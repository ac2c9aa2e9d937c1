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
