"""The two integrator kinds, and the exactness of the discrete adjoint."""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import trajrep

N = 120


def perturbed(problem, seed=0, scale=0.3):
    """A non-trivial control: u0 plus smooth random harmonics."""
    key = jax.random.PRNGKey(seed)
    t = problem.grid.ts[:, None] / problem.grid.horizon
    m = problem.u0.shape[1]
    a, b = scale * jax.random.normal(key, (2, 3, m))
    k = jnp.arange(1, 4)[None, :, None]
    wiggle = jnp.sum(
        a * jnp.sin(2 * jnp.pi * k * t[..., None]) + b * jnp.cos(np.pi * k * t[..., None]), 1
    )
    return problem.u0 + wiggle


CASES = {
    "sim1-rrbar-K1": lambda: trajrep.paper.simulation(1, N).problem,
    "sim2-unicycle-K2": lambda: trajrep.paper.simulation(2, N).problem,
    "sim3-unicycle-K1": lambda: trajrep.paper.simulation(3, N).problem,
    "sim3-legendre": lambda: (
        trajrep.paper.simulation(3, N, control=trajrep.LegendreControl(degree=6)).problem
    ),
}


@pytest.fixture(scope="module", params=sorted(CASES))
def case(request):
    problem = CASES[request.param]()
    if isinstance(problem.control, trajrep.SampledControl):
        p = perturbed(problem)
    else:
        p = problem.u0 + 0.1 * jax.random.normal(jax.random.PRNGKey(1), problem.u0.shape)
    return request.param, problem, p


@eqx.filter_jit
def jacobian(problem, integrator, p):
    # One trace per (problem, integrator) in this process: the tests below ask for the same
    # Jacobians several times.
    return integrator.errors_and_jacobian(problem, p)[:2]


def test_structured_adjoint_equals_autodiff(case):
    """The structured discrete adjoint is the exact derivative: jax.vjp through the scan agrees."""
    _, problem, p = case
    e_s, J_s = jacobian(problem, trajrep.RK4(), p)
    for kind in ("autodiff", "checkpoint"):
        e_a, J_a = jacobian(problem, trajrep.RK4(adjoint=kind), p)
        np.testing.assert_allclose(e_s, e_a, rtol=1e-13)
        assert np.max(np.abs(J_s - J_a)) <= 1e-12 * np.max(np.abs(J_a))
    for mode in ("fwd", "rev"):
        _, J_m = jacobian(problem, trajrep.RK4(jacobian=mode), p)
        assert np.max(np.abs(J_s - J_m)) <= 1e-12 * np.max(np.abs(J_a))


def test_step_jacobians_from_stage_states_equal_jacobian_of_the_step(case):
    """The tangent map at the rollout's stage states is the RK4 step's Jacobian: against
    ``jax.jacfwd`` of the whole step (stage states recomputed), with and without the
    stages passed in, and the stage rollout's states equal the plain rollout's."""
    _, problem, p = case
    if not isinstance(problem.control, trajrep.SampledControl):
        pytest.skip("stage controls of a parametric control: covered by the J tests")

    integ = trajrep.RK4()
    states, stages = jax.jit(lambda p_: integ.rollout_stages(problem, p_))(p)
    plain = jax.jit(lambda p_: integ.rollout(problem, p_))(p)
    np.testing.assert_allclose(states, plain, rtol=1e-13, atol=1e-13)  # fused differently
    np.testing.assert_array_equal(stages[:, 0], states[:-1])
    a = jax.jit(lambda p_: problem.control.stage_controls(p_, problem.grid))(p)
    step = integ.step_function(problem)
    Fq_ref, Fa_ref = jax.jit(jax.vmap(jax.jacfwd(step, argnums=(0, 1))))(states[:-1], a)
    scale = max(np.max(np.abs(Fq_ref)), np.max(np.abs(Fa_ref)))
    # Compiled (one program per mode and case), not evaluated one operation at a time.
    step_jacobians = eqx.filter_jit(
        lambda integ_, s, a_, z: integ_.step_jacobians(problem, s, a_, z)
    )
    for mode in ("fwd", "rev"):
        for given in (stages, None):
            Fq, Fa = step_jacobians(trajrep.RK4(jacobian=mode), states, a, given)
            assert np.max(np.abs(Fq - Fq_ref)) <= 1e-14 * scale
            assert np.max(np.abs(Fa - Fa_ref)) <= 1e-14 * scale


def test_scan_and_diffrax_kinds_agree(case):
    """Same scheme (classical RK4) on the same grid: the kinds agree on e_T and alpha to 1e-10."""
    _, problem, p = case
    e_s, J_s = jacobian(problem, trajrep.RK4(), p)
    e_d, J_d = jacobian(problem, trajrep.DiffraxIntegrator(), p)
    np.testing.assert_allclose(e_s, e_d, rtol=1e-12)
    a_s = jax.vmap(lambda g: problem.control.mass_solve(g, problem.grid))(J_s)
    a_d = jax.vmap(lambda g: problem.control.mass_solve(g, problem.grid))(J_d)
    assert np.max(np.abs(a_s - a_d)) <= 1e-10 * max(1.0, np.max(np.abs(a_s)))


def test_jacobian_matches_central_differences(case):
    """<J, v> against (e(p + hv) - e(p - hv)) / 2h along random directions."""
    _, problem, p = case
    integ = trajrep.RK4()
    _, J = jacobian(problem, integ, p)
    err = jax.jit(lambda p_: integ.errors(problem, p_)[0])
    h = 1e-5
    for seed in range(3):
        v = jax.random.normal(jax.random.PRNGKey(10 + seed), p.shape)
        fd = (err(p + h * v) - err(p - h * v)) / (2 * h)
        jv = jnp.einsum("i...,...->i", J, v)
        np.testing.assert_allclose(jv, fd, rtol=1e-7, atol=1e-9 * np.max(np.abs(fd)))


def test_adaptive_diffrax_needs_the_kinks():
    """Adaptive steps: with the control's kinks as jump times the gradient matches RK4 on a
    fine grid; the same adaptive solver told nothing about the kinks is far off."""
    problem = CASES["sim3-unicycle-K1"]()
    p = perturbed(problem, scale=1.0)
    adaptive = trajrep.DiffraxIntegrator(solver=diffrax.Tsit5(), rtol=1e-10, atol=1e-12)
    _, J_ad = jacobian(problem, adaptive, p)
    _, J_fine = jacobian(problem, trajrep.DiffraxIntegrator(substeps=16), p)
    rel = np.linalg.norm(J_ad - J_fine) / np.linalg.norm(J_fine)
    assert rel < 1e-6
    blind = trajrep.DiffraxIntegrator(
        solver=adaptive.solver, rtol=1e-6, atol=1e-8, declare_kinks=False
    )
    _, J_blind = jacobian(problem, blind, p)
    rel_blind = np.linalg.norm(J_blind - J_fine) / np.linalg.norm(J_fine)
    assert rel_blind > 100 * rel


def test_rollout_kinds_agree_on_states(case):
    _, problem, p = case
    s1 = jax.jit(lambda p_: trajrep.RK4().rollout(problem, p_))(p)
    s2 = jax.jit(lambda p_: trajrep.DiffraxIntegrator().rollout(problem, p_))(p)
    np.testing.assert_allclose(s1, s2, rtol=1e-12, atol=1e-12)
    assert s1.shape == (problem.grid.num_steps + 1, problem.system.state_dim)


@pytest.mark.parametrize(
    "system", [trajrep.systems.Unicycle(), trajrep.systems.RRbarManipulator(l1=0.4, l2=0.7)]
)
def test_builtin_vector_fields_equal_drift_plus_control(system):
    """The built-in systems fuse f + G u by hand for speed; it must equal the base class's."""
    key = jax.random.PRNGKey(3)
    q = jax.random.normal(key, (16, system.state_dim))
    u = jax.random.normal(jax.random.PRNGKey(4), (16, system.control_dim))
    fused = jax.vmap(system.vector_field)(q, u)
    base = jax.vmap(lambda q_, u_: trajrep.ControlAffineSystem.vector_field(system, q_, u_))(q, u)
    np.testing.assert_allclose(fused, base, rtol=1e-14, atol=1e-14)
