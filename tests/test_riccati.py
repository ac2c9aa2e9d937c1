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


def dense_minimiser(lq, d=None):
    """Independent reference in NumPy: eliminate the states, ``dq = T du + t``, and solve
    the normal equations of the resulting quadratic in ``du``. Returns ``(du, dq, value)``."""
    a = {k: np.asarray(v) for k, v in lq.items()}
    d = a["d"] if d is None else np.asarray(d)
    N, n, m = a["P"].shape
    T = np.zeros((N + 1, n, N + 1, m))
    t = np.zeros((N + 1, n))
    t[0] = a["e0"]
    for k in range(N):
        T[k + 1] = np.einsum("ij,jlm->ilm", a["F"][k], T[k])
        T[k + 1, :, k] += a["P"][k]
        T[k + 1, :, k + 1] += a["Q"][k]
        t[k + 1] = a["F"][k] @ t[k] + d[k]
    T = T.reshape((N + 1) * n, (N + 1) * m)
    t = t.ravel()
    Dblk = np.zeros(((N + 1) * a["D"].shape[1], (N + 1) * n))
    r = a["D"].shape[1]
    for k in range(N + 1):
        Dblk[k * r : (k + 1) * r, k * n : (k + 1) * n] = a["D"][k]
    Jr, r0 = Dblk @ T, a["c"].ravel() + Dblk @ t
    Hu = np.zeros(((N + 1) * m, (N + 1) * m))
    for k in range(N + 1):
        Hu[k * m : (k + 1) * m, k * m : (k + 1) * m] = a["H"][k]
    for k in range(N):
        Hu[k * m : (k + 1) * m, (k + 1) * m : (k + 2) * m] = a["O"][k]
        Hu[(k + 1) * m : (k + 2) * m, k * m : (k + 1) * m] = a["O"][k].T
    Hess, grad, const = Jr.T @ Jr + Hu, Jr.T @ r0 + a["g"].ravel(), 0.5 * r0 @ r0
    if "curvature" in a:
        # w_k = (dq_k, du_k, du_{k+1}) = W_k du + w0_k; du_{N+1} := 0.
        for k in range(N + 1):
            W = np.zeros((n + 2 * m, (N + 1) * m))
            W[:n] = T[k * n : (k + 1) * n]
            W[n : n + m, k * m : (k + 1) * m] = np.eye(m)
            if k < N:
                W[n + m :, (k + 1) * m : (k + 2) * m] = np.eye(m)
            w0 = np.concatenate([t[k * n : (k + 1) * n], np.zeros(2 * m)])
            C = a["curvature"][k]
            Hess, grad = Hess + W.T @ C @ W, grad + W.T @ C @ w0
            const = const + 0.5 * w0 @ C @ w0
    du = -np.linalg.solve(Hess, grad)
    value = const + grad @ du + 0.5 * du @ Hess @ du
    return du.reshape(N + 1, m), (T @ du + t).reshape(N + 1, n), value


@pytest.mark.parametrize("curvature", [False, True])
@pytest.mark.parametrize("m", [1, 2])
def test_riccati_equals_the_dense_solution(m, curvature):
    lq = random_lq(0, m=m, curvature=curvature)
    dq, du, lam = solve_lq(**lq)
    du_ref, dq_ref, _ = dense_minimiser(lq)
    np.testing.assert_allclose(du, du_ref, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(dq, dq_ref, rtol=1e-10, atol=1e-10)
    # The multipliers are the sensitivities of the optimal value to the defects
    # (central differences are exact for the quadratic value function).
    d0, eps = np.asarray(lq["d"]), 1e-3
    fd = np.zeros_like(d0)
    for idx in np.ndindex(d0.shape):
        e = np.zeros_like(d0)
        e[idx] = eps
        fd[idx] = (dense_minimiser(lq, d0 + e)[2] - dense_minimiser(lq, d0 - e)[2]) / (2 * eps)
    np.testing.assert_allclose(lam, fd, rtol=1e-6, atol=1e-8)


def test_riccati_is_jittable_and_linear_time_shapes():
    lq = random_lq(1, N=40)
    dq, du, lam = jax.jit(solve_lq)(**lq)
    assert dq.shape == (41, 3) and du.shape == (41, 2) and lam.shape == (40, 3)
    np.testing.assert_allclose(du, dense_minimiser(lq)[0], rtol=1e-9, atol=1e-9)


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
