"""The solver protocol: a new method in a few dozen lines, through every entry point.

Gradient descent with Armijo backtracking in the control's L2 geometry (the
step is ``-t alpha``, ``alpha = M^{-1} de_T/dp``, the paper's ``alpha_1``),
written only against the public protocol (``trajrep.AbstractIterativeSolver``,
``trajrep.Report``, ``trajrep.StopReason``), must run through
``trajrep.solve``, ``trajrep.solve_batch`` and ``trajrep.implicit_solve`` and
agree with Levenberg-Marquardt at the optimum of a penalised problem.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxtyping import Array

import trajrep

jax.config.update("jax_enable_x64", True)


class _DescentState(eqx.Module):
    value: Array  # e_T at the current control
    grad: Array  # de_T/dp there
    length: Array  # the trial step length t
    gnorm: Array  # ||alpha||_{L2}
    gnorm0: Array


class GradientDescent(trajrep.AbstractIterativeSolver):
    """Steepest descent in L2 with backtracking: a test of the protocol, not a good method."""

    gtol: float = 1e-6
    max_steps: int = eqx.field(static=True, default=1000)
    integrator: trajrep.AbstractIntegrator = trajrep.RK4()

    def _linearise(self, problem, p):
        e, J, _ = self.integrator.errors_and_jacobian(problem, p)
        g = jnp.sum(J, axis=0)
        alpha = problem.control.mass_solve(g, problem.grid)
        return jnp.sum(e), g, jnp.sqrt(problem.control.inner(alpha, alpha, problem.grid))

    def init(self, problem, p0):
        value, grad, gnorm = self._linearise(problem, p0)
        state = _DescentState(value, grad, 1.0 / gnorm, gnorm, gnorm)
        return state, trajrep.Report(value, True, 1)

    def step(self, problem, p, state):
        alpha = problem.control.mass_solve(state.grad, problem.grid)
        trial = p - state.length * alpha
        value, grad, gnorm = self._linearise(problem, trial)
        ok = value <= state.value - 1e-4 * state.length * state.gnorm**2
        keep = lambda new, old: jnp.where(ok, new, old)  # noqa: E731
        length = jnp.where(ok, 2.0 * state.length, 0.5 * state.length)
        state = _DescentState(
            keep(value, state.value), keep(grad, state.grad), length,
            keep(gnorm, state.gnorm), state.gnorm0,
        )  # fmt: skip
        return keep(trial, p), state, trajrep.Report(state.value, ok, 1)

    def terminate(self, problem, p, state):
        return state.gnorm <= self.gtol * state.gnorm0, trajrep.StopReason.GRADIENT


@pytest.fixture(scope="module")
def penalised():
    sim = trajrep.paper.simulation(1, num_steps=40)  # the RR̄ arm on the line, rho = 0.1
    return eqx.tree_at(lambda pr: pr.task.control_penalty, sim.problem, jnp.asarray(0.1))


@pytest.fixture(scope="module")
def descent(penalised):
    return trajrep.solve(penalised, GradientDescent())


def test_new_method_solves_through_solve(penalised, descent):
    assert descent.status == trajrep.Status.CONVERGED, descent.message
    assert descent.reason == trajrep.StopReason.GRADIENT
    assert descent.progress_label == "iteration"
    lm = trajrep.solve(penalised, trajrep.LevenbergMarquardt())
    assert lm.status == trajrep.Status.CONVERGED, lm.message
    # The same optimal value (the arm's mirror image -u is optimal too, so compare values),
    # and LM started at the descent's control stays there: it is a stationary point.
    assert float(descent.error_final[0]) == pytest.approx(float(lm.error_final[0]), rel=1e-8)
    polish = trajrep.solve(penalised, trajrep.LevenbergMarquardt(), u0=descent.control)
    assert polish.status == trajrep.Status.CONVERGED, polish.message
    np.testing.assert_allclose(descent.control, polish.control, atol=1e-4)


def test_driver_keeps_history_and_counters(descent):
    k = int(descent.num_steps)
    x, v = descent.history()
    assert len(x) == k + 1 and x[0] == 0
    # The history is the objective after each accepted step, falling monotonically.
    assert np.all(np.diff(v[:, 0]) <= 0)
    assert v[-1, 0] == pytest.approx(float(descent.error_final[0]), rel=1e-12)
    iterations = k + int(descent.num_rejected)
    assert float(descent.progress_final) == iterations
    assert int(descent.num_evaluations) == 1 + iterations + 1  # init, steps, final rollout
    with pytest.raises(AttributeError, match="iterations, not θ"):
        _ = descent.theta_final


def test_new_method_through_solve_batch(penalised, descent):
    u0 = jnp.stack([penalised.u0, 1.2 * penalised.u0])
    sols = trajrep.solve_batch(penalised, GradientDescent(), u0=u0)
    assert sols.status.shape == (2,)
    np.testing.assert_array_equal(sols.status, trajrep.Status.CONVERGED)
    np.testing.assert_allclose(trajrep.take(sols, 0).control, descent.control, rtol=1e-12)


def test_new_method_through_implicit_solve(penalised):
    # d e_T*/d rho by the implicit function theorem at the descent's optimum, against LM's
    # and against a central difference of LM solves.
    def value(rho, solver):
        pr = eqx.tree_at(lambda p: p.task.control_penalty, penalised, rho)
        return trajrep.implicit_solve(pr, solver).tracking_error_final[0]

    rho = jnp.asarray(0.1)
    # gtol 1e-8: the descent converges (at 1e-9 it runs out of budget, and implicit_solve
    # refuses the gradient of an unconverged solve).
    g_gd = jax.grad(value)(rho, GradientDescent(gtol=1e-8, max_steps=4000))
    g_lm = jax.grad(value)(rho, trajrep.LevenbergMarquardt())
    h = 1e-4
    fd = (
        value(rho + h, trajrep.LevenbergMarquardt()) - value(rho - h, trajrep.LevenbergMarquardt())
    ) / (2 * h)
    assert float(g_lm) == pytest.approx(float(fd), rel=1e-5)
    assert float(g_gd) == pytest.approx(float(g_lm), rel=1e-4)


def test_budget_is_the_drivers(penalised):
    sol = trajrep.solve(penalised, GradientDescent(max_steps=3))
    assert sol.status == trajrep.Status.MAX_STEPS
    assert sol.reason == trajrep.StopReason.BUDGET
    assert int(sol.num_steps) + int(sol.num_rejected) == 3
    assert "max_steps" in sol.message
