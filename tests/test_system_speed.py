"""Own systems written naturally go through the entry-by-entry ``f + G u`` of the base class.

Correctness only (``python -m benchmarks.systems`` has the timings): the natural form
takes that path (no array reductions or concatenations left in its vector field), gives
the θ-step direction, ``e_T`` and ``J`` of the hand-written or built-in form, and its
step Jacobians are those of one RK4 step by ``jax.jacfwd``; code the entrywise
evaluation does not know is evaluated on whole arrays and gives the array formula's
values and derivatives.
"""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import trajrep
from benchmarks.systems import GenericRRbar, HandWrittenCar, NaturalCar, NaturalUnicycle
from trajrep._integrate import _rk4_step

N = 30


def array_formula(system, q, u):
    """``f + G u`` as the array expression (the reference the entrywise path must equal)."""
    return system.drift(q) + jnp.sum(system.control_matrix(q) * u, axis=-1)


def with_vector_field(system, fn):
    """``system`` with ``vector_field`` replaced by ``fn(system, q, u)``."""
    cls = type(f"{type(system).__name__}ByArrays", (type(system),), {"vector_field": fn})
    fields = {f.name: getattr(system, f.name) for f in dataclasses.fields(system) if f.init}
    return cls(**fields)


def car_problem(system, num_steps=N):
    def desired(t):
        return jnp.stack([2.0 * t, 0.3 * jnp.sin(1.5 * t)])

    def u0(t):
        return jnp.stack([2.0 + 0.0 * t, 0.1 + 0.0 * t])

    task = trajrep.ScalarTaskMap(desired)
    return trajrep.Problem(system, task, jnp.array([0.0, 0.0, 0.1, 0.0]), u0, 3.0, num_steps)


def with_system(problem, system):
    return eqx.tree_at(lambda p: p.system, problem, system)


PAIRS = {
    # name: (natural problem, reference problem, gamma)
    "unicycle-sim3": lambda: (
        with_system(trajrep.paper.simulation(3, N).problem, NaturalUnicycle()),
        trajrep.paper.simulation(3, N).problem,
        trajrep.paper.simulation(3, N).gamma,
    ),
    "car": lambda: (car_problem(NaturalCar()), car_problem(HandWrittenCar()), 1.0),
    "rrbar-sim1": lambda: (
        with_system(trajrep.paper.simulation(1, N).problem, GenericRRbar()),
        trajrep.paper.simulation(1, N).problem,
        trajrep.paper.simulation(1, N).gamma,
    ),
}


def perturbed(problem, seed=0):
    t = problem.grid.ts[:, None] / problem.grid.horizon
    a = 0.2 * jax.random.normal(jax.random.PRNGKey(seed), (1, problem.u0.shape[1]))
    return problem.u0 + a * jnp.sin(2 * jnp.pi * t + 0.3)


def rel(a, b):
    return float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(b)))


@pytest.mark.parametrize("name", sorted(PAIRS))
def test_natural_form_takes_the_entrywise_path(name):
    """No reduction, concatenation or dot is left in the natural form's vector field: the
    entries of ``G`` are scalars, as in a hand-written one (what makes it as fast)."""
    system = PAIRS[name]()[0].system
    q, u = jnp.ones(system.state_dim), jnp.ones(system.control_dim)
    jaxpr = jax.make_jaxpr(system.vector_field)(q, u).jaxpr
    used = {eqn.primitive.name for eqn in jaxpr.eqns}
    assert not used & {"reduce_sum", "concatenate", "dot_general"}, used
    assert jaxpr.eqns[-1].primitive.name == "stack"


@pytest.mark.parametrize("name", sorted(PAIRS))
def test_natural_form_gives_the_reference_theta_step(name):
    """``e_T``, ``J`` and the θ-step direction of the natural form equal those of the
    built-in or hand-written one to 1e-12 (relative), at ``u_0`` and off it."""
    natural, reference, gamma = PAIRS[name]()
    integ = trajrep.RK4()

    def step(problem):
        def f(p):
            lin = trajrep.linearise(problem, integ, p)
            return lin.errors, lin.jacobian, -gamma * trajrep.pseudo_inverse(lin, lin.errors)

        return jax.jit(f)

    natural_step, reference_step = step(natural), step(reference)  # each compiled once
    for p in (reference.u0, perturbed(reference)):
        for got, want in zip(natural_step(p), reference_step(p), strict=True):
            assert rel(got, want) <= 1e-12


@pytest.mark.parametrize("name", sorted(PAIRS))
@pytest.mark.parametrize("mode", ["auto", "fwd", "rev"])
def test_step_jacobians_equal_jacfwd_of_one_rk4_step(name, mode):
    """The step Jacobians of the natural form (tangent map at the rollout's stage states,
    through the entrywise vector field) equal ``jax.jacfwd`` of one RK4 step of the same
    dynamics written as the array formula, to 1e-12 of their largest entry."""
    natural, reference, _ = PAIRS[name]()
    problem = natural
    p = perturbed(problem, seed=1)
    integ = trajrep.RK4(jacobian=mode)
    states, stages = jax.jit(lambda p_: integ.rollout_stages(problem, p_))(p)
    a = problem.control.stage_controls(p, problem.grid)
    Fq, Fa = jax.jit(lambda s, a_, z: integ.step_jacobians(problem, s, a_, z))(states, a, stages)
    arrays = with_vector_field(natural.system, array_formula)
    h = problem.grid.step
    step = jax.jacfwd(lambda q, a_: _rk4_step(arrays, h, q, a_), argnums=(0, 1))
    Fq_ref, Fa_ref = jax.jit(jax.vmap(step))(states[:-1], a)
    scale = max(float(jnp.max(jnp.abs(Fq_ref))), float(jnp.max(jnp.abs(Fa_ref))))
    assert float(jnp.max(jnp.abs(Fq - Fq_ref))) <= 1e-12 * scale
    assert float(jnp.max(jnp.abs(Fa - Fa_ref))) <= 1e-12 * scale


class Unusual(trajrep.ControlAffineSystem):
    """Drift and control matrix with what the entrywise evaluation does not take apart:
    a matrix product, ``cond``, a 100-entry table, a custom-JVP function, ``.at[].set``."""

    state_dim = 3
    control_dim = 2
    k: jax.Array = eqx.field(converter=jnp.asarray, default=0.7)
    table: jax.Array = eqx.field(
        converter=jnp.asarray, default_factory=lambda: jnp.linspace(0, 1, 100)
    )
    A: jax.Array = eqx.field(
        converter=jnp.asarray, default_factory=lambda: jnp.arange(9.0).reshape(3, 3) / 10
    )

    def drift(self, q):
        r = jnp.linalg.norm(q[:2])
        bent = jnp.where(q > 0, jnp.tanh(q), -(q**2)) * jax.nn.softplus(r)
        return self.A @ q + bent + jnp.interp(q[0], self.table, self.table**2)

    def control_matrix(self, q):
        c = jax.lax.cond(q[0] > 0, lambda: jnp.cos(q[1]), lambda: jnp.sin(q[1]))
        G = jnp.zeros((3, 2)).at[0, 0].set(c).at[2, 1].set(self.k)
        return jnp.vstack([G[:2], jnp.array([[q[2] ** 2, jnp.clip(q[1], -0.5, 0.5)]])])

    def output(self, q):
        return q


@pytest.mark.parametrize(
    "system", [Unusual(), NaturalUnicycle(scale=1.3), NaturalCar(), GenericRRbar()]
)
@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_entrywise_field_equals_the_array_formula(system, dtype):
    """Values, dtype, both Jacobians and the gradient in the system's parameters equal
    the array formula's (compiled, batched), for code it takes apart and code it does not."""
    n, m = system.state_dim, system.control_dim
    q = jax.random.normal(jax.random.PRNGKey(0), (7, n)).astype(dtype)
    u = jax.random.normal(jax.random.PRNGKey(1), (7, m)).astype(dtype)
    tol = 1e-13 if dtype == jnp.float64 else 1e-5

    def entrywise(s, q_, u_):
        return trajrep.ControlAffineSystem.vector_field(s, q_, u_)

    # The entrywise evaluation ran (code it does not take apart bound on whole arrays).
    last = jax.make_jaxpr(system.vector_field)(q[0], u[0]).jaxpr.eqns[-1]
    assert last.primitive.name == "stack"
    got = jax.jit(jax.vmap(lambda q_, u_: entrywise(system, q_, u_)))(q, u)
    want = jax.jit(jax.vmap(lambda q_, u_: array_formula(system, q_, u_)))(q, u)
    assert got.dtype == want.dtype
    np.testing.assert_allclose(got, want, rtol=tol, atol=tol)
    J = jax.jit(jax.vmap(jax.jacrev(lambda q_, u_: entrywise(system, q_, u_), argnums=(0, 1))))
    J_ref = jax.jit(
        jax.vmap(jax.jacfwd(lambda q_, u_: array_formula(system, q_, u_), argnums=(0, 1)))
    )
    for a, b in zip(J(q, u), J_ref(q, u), strict=True):
        np.testing.assert_allclose(a, b, rtol=tol, atol=tol)

    def loss(s, field):
        return jnp.sum(jax.vmap(lambda q_, u_: field(s, q_, u_))(q, u) ** 2)

    g = eqx.filter_jit(eqx.filter_grad(lambda s: loss(s, entrywise)))(system)
    g_ref = eqx.filter_jit(eqx.filter_grad(lambda s: loss(s, array_formula)))(system)
    for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(g_ref), strict=True):
        np.testing.assert_allclose(a, b, rtol=tol, atol=tol * max(1.0, float(jnp.max(jnp.abs(b)))))


def test_entrywise_field_under_vmap_over_a_parameter():
    """A batched system parameter (a traced constant of the control matrix) is split too."""
    scales = jnp.array([0.5, 1.0, 2.0])
    q, u = jnp.array([0.1, 0.2, 0.3]), jnp.array([1.0, -2.0])

    def field(fn):
        return jax.jit(jax.vmap(lambda s: fn(NaturalUnicycle(scale=s), q, u)))(scales)

    got = field(trajrep.ControlAffineSystem.vector_field)
    np.testing.assert_allclose(got, field(array_formula), rtol=1e-15, atol=1e-15)
