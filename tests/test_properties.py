"""Property-based tests on random smooth control-affine systems (hypothesis).

* ``J = de_T/dp`` from :func:`trajrep.linearise` (the exact discrete adjoint)
  matches central finite differences of ``e_T`` along a random direction;
* the decay law (11): along the θ-flow (13), ``e_T(θ) = e_T(0) exp(-γθ)``.

The systems are polynomial, ``f(q) = a + A q + (q^T B_i q)_i / 2`` and
``G(q) = G0 + G1 q``, with output ``y = C q``; ``u0`` is a random smooth
control and ``y_d`` the output under another one nearby (admissible). The
coefficients and the samples of ``y_d`` are array fields of ``eqx.Module`` s,
so one compiled function serves every example of the same ``(n, m)`` and task
map kind: JAX would otherwise recompile for each example.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

import trajrep

jax.config.update("jax_enable_x64", True)

N = 50
T = 1.0


class PolySystem(trajrep.ControlAffineSystem):
    """``q' = a + A q + (q^T B_i q)_i / 2 + (G0 + G1 q) u``, ``y = C q``."""

    a: jax.Array
    A: jax.Array
    B: jax.Array
    G0: jax.Array
    G1: jax.Array
    C: jax.Array
    state_dim: int = eqx.field(static=True)
    control_dim: int = eqx.field(static=True)

    def drift(self, q):
        return self.a + self.A @ q + 0.5 * jnp.einsum("ijk,j,k->i", self.B, q, q)

    def control_matrix(self, q):
        return self.G0 + jnp.einsum("ijk,k->ij", self.G1, q)

    def output(self, q):
        return self.C @ q


class SampledDesired(eqx.Module):
    """``y_d`` as samples on the grid, linear in between (arrays: shapes stay fixed)."""

    ys: jax.Array

    def __call__(self, t):
        ts = jnp.linspace(0.0, T, self.ys.shape[0])
        return jax.vmap(lambda col: jnp.interp(t, ts, col), in_axes=1)(self.ys)


def _smooth_control(rng, m: int) -> np.ndarray:
    """Samples on the grid of a constant plus one random sinusoid per input."""
    ts = np.linspace(0.0, T, N + 1)[:, None]
    b0, b1 = rng.standard_normal((2, m))
    omega, phase = rng.uniform(1.0, 6.0, m), rng.uniform(0.0, 2 * np.pi, m)
    return b0 + b1 * np.sin(omega * ts + phase)


def random_problem(seed: int, n: int, m: int, vector: bool) -> trajrep.Problem:
    """A random system and smooth ``u0``; ``y_d`` is the output under a nearby control.

    So ``y_d`` is admissible (a reproduction problem): the flow is benign for small θ
    and the decay law can be checked without the saturation of a tracking problem.
    """
    rng = np.random.default_rng(seed)
    small = 0.3  # small coefficients: smooth, no finite escape on [0, T]
    system = PolySystem(
        a=jnp.asarray(small * rng.standard_normal(n)),
        A=jnp.asarray(small * rng.standard_normal((n, n))),
        B=jnp.asarray(small * rng.standard_normal((n, n, n))),
        G0=jnp.asarray(np.eye(n, m) + small * rng.standard_normal((n, m))),
        G1=jnp.asarray(small * rng.standard_normal((n, m, n))),
        C=jnp.asarray(np.eye(n) + small * rng.standard_normal((n, n))),
        state_dim=n,
        control_dim=m,
    )
    q0 = 0.5 * rng.standard_normal(n)
    u0 = _smooth_control(rng, m)
    u_star = u0 + 0.5 * _smooth_control(rng, m)
    task_cls = trajrep.VectorTaskMap if vector else trajrep.ScalarTaskMap
    blank = SampledDesired(jnp.zeros((N + 1, n)))
    probe = trajrep.Problem(system, task_cls(blank), q0=q0, u0=u_star, horizon=T, num_steps=N)
    ys = _outputs(probe)
    problem = trajrep.Problem(
        system, task_cls(SampledDesired(ys)), q0=q0, u0=u0, horizon=T, num_steps=N
    )
    # The small coefficients make a finite escape on [0, T] rare, not impossible: about 1 in
    # 200 draws with n = 3 escapes, or nearly (seed 1998827, n, m = 3, 2: y_d is NaN; seed
    # 73366: |y_d| reaches 3e155), where |y| stays below about 35 otherwise. Such a draw is not
    # a problem these properties are about (central differences of e_T overflow): discard it.
    bounded = [np.max(np.abs(np.asarray(y))) < 1e3 for y in (ys, _outputs(problem))]
    assume(all(bounded))  # False for NaN too
    return problem


@eqx.filter_jit
def _outputs(problem):
    states = trajrep.RK4().rollout(problem, problem.u0)
    return jax.vmap(problem.system.output)(states)


@eqx.filter_jit
def jacobian_and_fd(problem, v, h):
    integ = trajrep.RK4()
    lin = trajrep.linearise(problem, integ, problem.u0)
    jv = trajrep.apply_jacobian(lin, v)
    e_plus, _ = integ.errors(problem, problem.u0 + h * v)
    e_minus, _ = integ.errors(problem, problem.u0 - h * v)
    return jv, (e_plus - e_minus) / (2 * h), jnp.sqrt(jnp.sum(lin.jacobian**2))


# Two shapes, one and two inputs (each (n, m) is a compiled program of its own, several seconds
# each for the θ-flow): the random coefficients, controls and γ vary within each.
dims = st.sampled_from([(2, 1), (3, 2)])
seeds = st.integers(0, 2**31 - 1)


@settings(max_examples=10, deadline=None)
@given(seed=seeds, nm=dims, vector=st.booleans())
def test_jacobian_matches_central_differences(seed, nm, vector):
    n, m = nm
    problem = random_problem(seed, n, m, vector)
    rng = np.random.default_rng(seed + 1)
    v = rng.standard_normal(problem.u0.shape)
    v = jnp.asarray(v / np.max(np.abs(v)))
    jv, fd, jnorm = jacobian_and_fd(problem, v, 1e-4)
    jv, fd = np.asarray(jv), np.asarray(fd)
    assert np.all(np.isfinite(jv)) and np.all(np.isfinite(fd))
    # Central differences: truncation ~ h^2 |e'''| ~ 1e-8, round-off ~ eps e / h ~ 1e-12;
    # the floor guards a direction that happens to be nearly orthogonal to J.
    scale = np.abs(jv) + 1e-6 * float(jnorm) * np.linalg.norm(np.asarray(v))
    np.testing.assert_array_less(np.abs(jv - fd), 1e-6 * scale + 1e-14)


@settings(max_examples=6, deadline=None)
@given(seed=seeds, nm=dims, gamma=st.floats(0.5, 5.0))
@example(seed=2**31 - 1, nm=(3, 2), gamma=1.0)  # exploits the grid; lags at a loose rtol
def test_decay_law_for_small_theta(seed, nm, gamma):
    n, m = nm
    problem = random_problem(seed, n, m, vector=False)
    # Arrays for γ and θ_max: floats would be static under filter_jit and recompile.
    flow = trajrep.ThetaFlow(
        gamma=jnp.asarray(gamma),
        theta_max=jnp.asarray(0.2 / gamma),
        target_rtol=1e-12,
        # On some random problems the flow moves p fast and curves, so the adaptive Δθ
        # shrinks; the dtheta_min stiffness stop would end them early (as SATURATED) while
        # the law still holds. This test is about the law only.
        dtheta_min=None,
        # Nor the grid rule: a random problem's control may come to exploit the grid (the
        # seed 2**31 - 1 with n, m = 3, 2 does at θ = 0.2) while the law holds.
        grid_tolerance=None,
        # The law holds up to the θ integrator's error: a tolerance well below the 1e-3
        # checked (that seed lags by 2.5e-3 at the default 3e-3, by 1.7e-4 at 1e-4).
        rtol=1e-4,
        max_steps=128,
    )
    sol = trajrep.solve(problem, flow)
    assert sol.status == trajrep.Status.THETA_MAX, sol.status_name
    theta = float(sol.theta_final)
    assert abs(theta - 0.2 / gamma) < 1e-12
    e0, e1 = float(sol.error_initial[0]), float(sol.error_final[0])
    # (11): log(e(θ)/e(0)) = -γθ; only the θ integrator's error and the tiny damping remain.
    assert abs(np.log(e1 / e0) + gamma * theta) < 1e-3, (e0, e1, gamma * theta)
    # and along the way, at every saved θ-step.
    ths, errs = sol.history()
    np.testing.assert_allclose(np.log(errs[:, 0] / e0), -gamma * ths, atol=1e-3)
