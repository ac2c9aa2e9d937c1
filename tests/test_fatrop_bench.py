"""The FATROP benchmark's stage-wise transcription (benchmarks/planning_fatrop.py) on a small
trailer dock (obstacles, a state bound, control bounds, the goal): its NLP is the reference's
at a given point, FATROP detects the structure it is given, and FATROP's solution is IPOPT's
on the multiple-shooting transcription (no JIT; skipped without CasADi's fatrop plugin)."""

import numpy as np
import pytest

from benchmarks import planning_fatrop as bench
from benchmarks import planning_problems as reference
from benchmarks.planning_ipopt import solve_ipopt

pytestmark = pytest.mark.skipif(not bench.available(), reason="casadi's fatrop plugin missing")

N = 12


@pytest.fixture(scope="module")
def ref():
    return reference.trailer_dock(N)


def test_the_stagewise_nlp_is_the_reference_at_a_point(ref):
    import casadi as ca

    nlp, args, unpack = bench.stagewise(ref)
    rng = np.random.default_rng(0)
    U = ref.u_guess + rng.normal(size=ref.u_guess.shape)
    X = reference.rollout(ref, U) + 0.1 * rng.normal(size=(N + 1, ref.state_dim))
    # The point (X, U) in the stage-wise layout, the next samples v_k = u_{k+1}.
    z = np.concatenate([np.concatenate([X[:N], U[:N], U[1:]], axis=1).ravel(), X[N], U[N]])
    f = ca.Function("fg", [nlp["x"]], [nlp["f"], nlp["g"]])
    value, g = (np.asarray(v).ravel() for v in f(z))
    value = value.item()
    X2, U2 = unpack(z)
    np.testing.assert_array_equal(X2, X)
    np.testing.assert_array_equal(U2, U)
    assert value == pytest.approx(reference.objective(ref, X, U), rel=1e-13)
    # The dynamics rows of stage k are q_{k+1} - RK4(q_k, u_k, u_{k+1}) and u_{k+1} - v_k.
    n, m, n_obs = ref.state_dim, ref.control_dim, len(ref.obstacles)
    steps = reference.rk4_step(X[:-1], U[:-1], U[1:], ref.step, ref.field)
    width = n + m + n_obs
    dyn0, middle, last = (
        g[: n + m],
        g[n + m : n + m + width * (N - 1)],
        g[n + m + width * (N - 1) :],
    )
    np.testing.assert_allclose(dyn0[:n], X[1] - steps[0], atol=1e-13)
    middle = middle.reshape(N - 1, width)
    np.testing.assert_allclose(middle[:, :n], X[2:] - steps[1:], atol=1e-13)
    np.testing.assert_array_equal(middle[:, n : n + m], 0.0)
    obstacles = np.stack([c.value(X) for c in ref.obstacles], axis=-1)
    np.testing.assert_allclose(middle[:, n + m :], obstacles[1:N], atol=1e-13)
    np.testing.assert_allclose(last, np.concatenate([obstacles[N], X[N] - ref.goal]), atol=1e-13)


def test_fatrop_solves_to_ipopts_optimum(ref):
    solver, args, unpack, _ = bench.build_fatrop(ref)
    out = solver(**args)
    stats = solver.stats()
    assert stats["success"], stats.get("return_status")
    expected = bench.structure(ref)
    assert (stats["N"], stats["nx"], stats["nu"], stats["ng"]) == (
        expected["N"],
        expected["nx"],
        expected["nu"],
        expected["ng"],
    )
    X, U = unpack(out["x"])
    rolled = reference.rollout(ref, U)
    assert reference.max_violation(ref, rolled, U) < 1e-8
    ip = solve_ipopt(ref, repeats=1)
    assert ip["success"]
    assert reference.objective(ref, rolled, U) == pytest.approx(ip["objective"], rel=1e-6)
    np.testing.assert_allclose(U, ip["control"], atol=1e-4)


def test_auto_detection_finds_the_given_structure(ref):
    solver, _, _, _ = bench.build_fatrop(ref, detection="auto", max_iter=1)
    solver(**bench.stagewise(ref)[1])
    stats = solver.stats()
    expected = bench.structure(ref)
    assert (stats["N"], stats["nx"], stats["nu"], stats["ng"]) == (
        expected["N"],
        expected["nx"],
        expected["nu"],
        expected["ng"],
    )
