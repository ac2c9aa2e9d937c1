"""The O(N) Riccati solve of the Gauss-Newton / SQP subproblem against dense linear algebra."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from trajrep._riccati import solve_lq, spd_solve

jax.config.update("jax_enable_x64", True)


def random_lq(seed, N=7, n=3, m=2, r=2, curvature=False):
    rng = np.random.default_rng(seed)
    arrays = dict(
        F=np.eye(n) + 0.5 * rng.normal(size=(N, n, n)),
        P=rng.normal(size=(N, n, m)),
        Q=rng.normal(size=(N, n, m)),
        d=rng.normal(size=(N, n)),
        D=rng.normal(size=(N + 1, r, n)),
        c=rng.normal(size=(N + 1, r)),
        H=np.stack([2.0 * np.eye(m) + 0.1 * np.ones((m, m))] * (N + 1)),
        O=0.3 * rng.normal(size=(N, m, m)),
        g=rng.normal(size=(N + 1, m)),
        e0=rng.normal(size=n),
    )
    if curvature:
        # Symmetric and indefinite, small enough that the model stays convex in du.
        C = 0.05 * rng.normal(size=(N + 1, n + 2 * m, n + 2 * m))
        arrays["curvature"] = C + np.swapaxes(C, 1, 2)
    return {k: jnp.asarray(v) for k, v in arrays.items()}


def states(lq, du, d=None):
    d = lq["d"] if d is None else d
    qs = [lq["e0"]]
    for k in range(lq["F"].shape[0]):
        qs.append(lq["F"][k] @ qs[k] + lq["P"][k] @ du[k] + lq["Q"][k] @ du[k + 1] + d[k])
    return jnp.stack(qs)


def objective(lq, du, d=None):
    qs = states(lq, du, d)
    res = lq["c"] + jnp.einsum("kri,ki->kr", lq["D"], qs)
    val = 0.5 * jnp.sum(res**2) + jnp.sum(lq["g"] * du)
    val += 0.5 * jnp.einsum("ki,kij,kj->", du, lq["H"], du)
    val += jnp.einsum("ki,kij,kj->", du[:-1], lq["O"], du[1:])
    if "curvature" in lq:
        N = lq["F"].shape[0]
        nxt = jnp.concatenate([du[1:], jnp.zeros_like(du[:1])])
        w = jnp.concatenate([qs, du, nxt], axis=1)
        val += 0.5 * jnp.einsum("ki,kij,kj->", w, lq["curvature"], w)
        del N
    return val


def dense_minimiser(lq, d=None):
    """The LQ model is quadratic in du: one Newton step from 0 is exact."""
    du0 = jnp.zeros_like(lq["g"])
    flat = lambda x: objective(lq, x.reshape(du0.shape), d)  # noqa: E731
    Hd = jax.hessian(flat)(du0.ravel())
    gd = jax.grad(flat)(du0.ravel())
    return (-jnp.linalg.solve(Hd, gd)).reshape(du0.shape)


@pytest.mark.parametrize("curvature", [False, True])
@pytest.mark.parametrize("m", [1, 2])
def test_riccati_equals_the_dense_solution(m, curvature):
    lq = random_lq(0, m=m, curvature=curvature)
    dq, du, lam = solve_lq(**lq)
    ref = dense_minimiser(lq)
    np.testing.assert_allclose(du, ref, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(dq, states(lq, ref), rtol=1e-10, atol=1e-10)
    # The multipliers are the sensitivities of the optimal value to the defects.
    value = lambda d: objective(lq, dense_minimiser(lq, d), d)  # noqa: E731
    np.testing.assert_allclose(lam, jax.grad(value)(lq["d"]), rtol=1e-8, atol=1e-10)


def test_riccati_is_jittable_and_linear_time_shapes():
    lq = random_lq(1, N=40)
    dq, du, lam = jax.jit(solve_lq)(**lq)
    assert dq.shape == (41, 3) and du.shape == (41, 2) and lam.shape == (40, 3)
    np.testing.assert_allclose(du, dense_minimiser(lq), rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("m", [1, 2, 3, 5])
def test_unrolled_spd_solve(m):
    rng = np.random.default_rng(m)
    A = rng.normal(size=(m, m))
    H = jnp.asarray(A @ A.T + m * np.eye(m))
    B = jnp.asarray(rng.normal(size=(m, 4)))
    np.testing.assert_allclose(spd_solve(H, B), jnp.linalg.solve(H, B), rtol=1e-12)


def test_an_indefinite_model_gives_non_finite_values_not_garbage():
    lq = random_lq(2)
    lq["H"] = -10.0 * lq["H"]
    lq["D"] = 0.0 * lq["D"]
    _, du, _ = solve_lq(**lq)
    assert not np.all(np.isfinite(du))
