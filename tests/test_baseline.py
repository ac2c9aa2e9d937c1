"""trajrep's α against the paper's formula (17)-(18), computed by an independent code path.

The reference is ``benchmarks.scipy_baseline``: the state and the fundamental
matrix of the DAE (19) by SciPy's RK45 at tight tolerances, with ``A, B, C``
written by hand, and α by trapezoid quadrature. trajrep's ``α = M⁻¹ de_T/dp``
is the exact derivative of its discrete error, so the two differ by a
discretisation error only:

* at interior nodes it is second order (RK4 + trapezoid cost + lumped mass);
* at the two end nodes the lumped mass ``h/2`` makes ``g_k / w_k`` a one-sided
  average of α, so it is first order there. The end nodes are tested with
  their own tolerance and rate, not left out.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import trajrep
from benchmarks.scipy_baseline import PAPER_SIMULATIONS, paper_alpha, paper_step

jax.config.update("jax_enable_x64", True)

COARSE, FINE = 200, 400
# Measured (float64): interior relative L2 difference at N = 400 is 3.5e-6 (Sim 1),
# 6.1e-6 (Sim 2), 3.3e-5 (Sim 3); end nodes 1e-3..1e-2 of max |α|.
INTERIOR_TOL = 1e-4
ENDS_TOL = 0.05


def _control(sim, ts):
    """The paper's u_0 plus a smooth perturbation: a non-trivial control."""
    u0 = np.asarray(sim.problem.u0)
    m = u0.shape[1]
    return u0 + 0.2 * np.cos(3 * np.pi * ts / ts[-1])[:, None] * np.arange(1, m + 1)


def _differences(k, n):
    sim = trajrep.paper.simulation(k, num_steps=n)
    ref = PAPER_SIMULATIONS[k]
    ts = np.asarray(sim.problem.grid.ts)
    p = _control(sim, ts)
    e_ref, a_ref = paper_alpha(ref["system"], ts, p, ref["q0"], ref["desired"], ref["task"])
    a = np.asarray(trajrep.alpha(sim.problem, jnp.asarray(p))).transpose(1, 2, 0)  # (N+1, m, s)
    e = np.asarray(trajrep.RK4().errors(sim.problem, jnp.asarray(p))[0])
    diff = a - a_ref
    interior = np.linalg.norm(diff[1:-1]) / np.linalg.norm(a_ref[1:-1])
    ends = np.max(np.abs(diff[[0, -1]])) / np.max(np.abs(a_ref))
    return dict(interior=interior, ends=ends, e=e, e_ref=e_ref)


@pytest.fixture(
    scope="module", params=[1, 2, 3], ids=["sim1-rrbar-K1", "sim2-uni-K2", "sim3-uni-K1"]
)
def agreement(request):
    k = request.param
    return k, _differences(k, COARSE), _differences(k, FINE)


def test_alpha_interior_matches_paper_formula(agreement):
    k, _, fine = agreement
    assert fine["interior"] < INTERIOR_TOL, (k, fine["interior"])


def test_alpha_interior_converges_second_order(agreement):
    k, coarse, fine = agreement
    ratio = coarse["interior"] / fine["interior"]
    assert ratio > 3.0, (k, coarse["interior"], fine["interior"])


def test_alpha_end_nodes_first_order(agreement):
    # Lumped mass at the end nodes: first order, so a looser tolerance and rate.
    k, coarse, fine = agreement
    assert fine["ends"] < ENDS_TOL, (k, fine["ends"])
    assert coarse["ends"] / fine["ends"] > 1.7, (k, coarse["ends"], fine["ends"])


def test_errors_match_paper_formula(agreement):
    # Same trapezoid quadrature of (6) on the same grid; only the state integrator differs.
    k, _, fine = agreement
    np.testing.assert_allclose(fine["e"], fine["e_ref"], rtol=1e-6)


def test_baseline_step_is_exact_right_inverse():
    # The baseline's own direction satisfies <α_i, du> = -γ e_i (quadrature on the grid).
    ref = PAPER_SIMULATIONS[2]
    ts = np.linspace(0.0, ref["horizon"], 101)
    step = paper_step(ref["system"], ts, ref["u0"](ts), ref["q0"], ref["desired"], "K2", gamma=4.0)
    w = np.diff(ts)
    w = np.concatenate([[w[0] / 2], (w[:-1] + w[1:]) / 2, [w[-1] / 2]])
    realised = np.einsum("k,kms,km->s", w, step.alpha, step.direction)
    np.testing.assert_allclose(realised, -4.0 * step.errors, rtol=1e-10)


@pytest.mark.parametrize(
    "k, integrator",
    [(1, trajrep.RK4()), (2, trajrep.RK4()), (3, trajrep.RK4()), (2, trajrep.DiffraxIntegrator())],
    ids=["sim1-RK4", "sim2-RK4", "sim3-RK4", "sim2-Diffrax"],
)
def test_jacobian_matches_central_differences(k, integrator):
    sim = trajrep.paper.simulation(k, num_steps=100)
    problem = sim.problem
    p = jnp.asarray(_control(sim, np.asarray(problem.grid.ts)))
    lin = trajrep.linearise(problem, integrator, p)
    errors = jax.jit(lambda q: integrator.errors(problem, q)[0])
    h = 1e-5
    for seed in range(3):
        v = jax.random.normal(jax.random.PRNGKey(seed), p.shape)
        fd = (errors(p + h * v) - errors(p - h * v)) / (2 * h)
        jv = trajrep.apply_jacobian(lin, v)
        rel = np.linalg.norm(fd - jv) / np.linalg.norm(jv)
        assert rel < 1e-7, (k, seed, rel)
