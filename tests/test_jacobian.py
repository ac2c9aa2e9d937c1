"""alpha, the Gram matrix and the right inverse of the task-map Jacobian (14)-(18)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import trajrep


@pytest.fixture(scope="module")
def sim2():
    problem = trajrep.paper.simulation(2, 100).problem
    p = problem.u0 + 0.2 * jnp.cos(jnp.linspace(0, 3, 101))[:, None]
    lin = jax.jit(lambda p_: trajrep.linearise(problem, trajrep.RK4(), p_))(p)
    return problem, p, lin


def test_alpha_is_mass_inverse_of_gradient(sim2):
    problem, p, lin = sim2
    w = problem.grid.trapezoid_weights
    np.testing.assert_allclose(lin.alpha, lin.jacobian / w[None, :, None], rtol=1e-14)
    np.testing.assert_allclose(trajrep.alpha(problem, p), lin.alpha, rtol=1e-12)
    gram = np.einsum("ikm,jkm,k->ij", lin.alpha, lin.alpha, w)  # int alpha_i . alpha_j dt
    np.testing.assert_allclose(lin.gram, gram, rtol=1e-12)


def test_gram_step_is_a_right_inverse(sim2):
    """K2, r = 3: J (J# eta) = eta to 1e-8, for the Gamma-based pseudo-inverse."""
    _, _, lin = sim2
    for eta in (lin.errors, jnp.array([1.0, -2.0, 0.5])):
        v = trajrep.pseudo_inverse(lin, eta)
        np.testing.assert_allclose(trajrep.apply_jacobian(lin, v), eta, rtol=1e-8, atol=1e-12)


def test_paper_printed_inverse_is_not_a_right_inverse(sim2):
    """The paper's alpha_2 / ||alpha_2||^2 gives J v = Gamma eta / tr(Gamma) != eta for r > 1."""
    _, _, lin = sim2
    eta = lin.errors
    v = trajrep.paper_pseudo_inverse(lin, eta)
    jv = trajrep.apply_jacobian(lin, v)
    assert np.linalg.norm(jv - eta) > 0.1 * np.linalg.norm(eta)


def test_right_inverse_moves_the_real_error(sim2):
    """Independent of J: the actual e_T along the step changes by eta (central differences)."""
    problem, p, lin = sim2
    eta = jnp.array([0.3, -0.1, 0.2])
    v = trajrep.pseudo_inverse(lin, eta)
    err = jax.jit(lambda p_: trajrep.RK4().errors(problem, p_)[0])
    h = 1e-4
    np.testing.assert_allclose((err(p + h * v) - err(p - h * v)) / (2 * h), eta, rtol=1e-6)


def test_damping_keeps_the_step_finite(sim2):
    _, _, lin = sim2
    zero = trajrep.Linearisation(
        lin.errors, 0 * lin.jacobian, 0 * lin.alpha, 0 * lin.gram, lin.states
    )
    v = trajrep.pseudo_inverse(zero, lin.errors, damping=1e-6)
    assert np.all(np.isfinite(v))


@pytest.mark.parametrize("horizon", [5.0, 7.3, 3])
def test_grid_of_a_python_horizon_equals_the_traced_grid(horizon):
    """A Python horizon's nodes, midpoints and trapezoid weights (NumPy constants) are those
    of the same horizon as an array, bit for bit (the same float64 operations), and under jit
    to the rounding (XLA may rearrange a fused expression); they are k T / N, the interval
    centres and the trapezoid rule's weights (summing to T)."""
    n = 40

    def arrays(grid):
        return grid.ts, grid.midpoints, grid.trapezoid_weights

    fixed = arrays(trajrep.TimeGrid(horizon, n))
    as_array = arrays(trajrep.TimeGrid(jnp.asarray(float(horizon)), n))
    traced = jax.jit(lambda T: arrays(trajrep.TimeGrid(T, n)))(float(horizon))
    for a, b, c in zip(fixed, as_array, traced, strict=True):
        assert a.dtype == b.dtype == c.dtype == jnp.float64
        np.testing.assert_array_equal(a, b)
        np.testing.assert_allclose(a, c, rtol=1e-15, atol=0)
    ts, mid, w = map(np.asarray, fixed)
    np.testing.assert_allclose(ts, np.arange(n + 1) * horizon / n, rtol=1e-15, atol=0)
    np.testing.assert_allclose(mid, (np.arange(n) + 0.5) * horizon / n, rtol=1e-15)
    assert w[0] == w[-1] == 0.5 * w[1] and np.isclose(w.sum(), horizon, rtol=1e-14)
