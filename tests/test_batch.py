"""Batched solves, multistart and sharding over devices (trajrep._batch, _multistart, _sharding)."""

import os
import subprocess
import sys
import textwrap

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)

import trajrep  # noqa: E402
from trajrep import Status  # noqa: E402
from trajrep._batch import best_index, solve_batch, take  # noqa: E402
from trajrep._multistart import control_rms, fourier_perturbations, multistart  # noqa: E402

N = 100
EXPLICIT = diffrax.Tsit5()


@pytest.fixture(scope="module")
def sim3():
    sim = trajrep.paper.simulation(3, num_steps=N)
    # The paper's explicit θ integrator: these tests are about batching, and compare with
    # separate solves to 1e-6; the linearly implicit one is batched in test_stiff_flow.py.
    return sim.problem, sim.solver(theta_solver=EXPLICIT)


@pytest.fixture(scope="module")
def u0_batch(sim3):
    problem, _ = sim3
    return problem.u0[None] * jnp.linspace(0.6, 1.4, 8)[:, None, None]


@pytest.fixture(scope="module")
def batch8(sim3, u0_batch):
    problem, solver = sim3
    return solve_batch(problem, solver, u0=u0_batch)


def _assert_same_solution(a, b, rtol):
    # Statuses and step counts are decisions: they must agree exactly. The
    # numbers agree to rounding (a vmapped XLA op may round differently),
    # which the adaptive θ steps amplify a little.
    assert int(a.status) == int(b.status)
    assert int(a.num_steps) == int(b.num_steps)
    np.testing.assert_allclose(a.error_final, b.error_final, rtol=rtol)
    np.testing.assert_allclose(a.control, b.control, rtol=rtol, atol=rtol)
    np.testing.assert_allclose(a.states, b.states, rtol=rtol, atol=rtol)


def test_batch_of_u0_equals_separate_solves(sim3, u0_batch, batch8):
    problem, solver = sim3
    sols = batch8
    assert sols.status.shape == (8,)
    assert sols.error_final.shape == (8, 1)
    assert sols.controls.shape == (8, N + 1, 2)
    for i in range(8):
        _assert_same_solution(take(sols, i), trajrep.solve(problem, solver, u0=u0_batch[i]), 1e-6)
    # The members really differ (the batch is not one problem repeated).
    assert len(set(np.asarray(sols.num_steps).tolist())) > 1


def _blowup_problem(traces=None):
    # q' = u q^2 from q(0) = 1 escapes to infinity at t = 1/u: a constant control
    # u >= 1 on T = 1 makes the rollout overflow, smaller ones are harmless. ``traces``
    # gets an entry each time JAX traces the drift (never while a compiled program runs).
    traces = [] if traces is None else traces

    def drift(q):
        traces.append(1)
        return jnp.zeros(1)

    system = trajrep.FunctionSystem(
        drift=drift,
        control_matrix=lambda q: (q**2)[:, None],
        output=lambda q: q,
        state_dim=1,
        control_dim=1,
    )
    task = trajrep.ScalarTaskMap(lambda t: jnp.atleast_1d(1.0 + 0.2 * t))
    return trajrep.Problem(
        system, task, q0=jnp.ones(1), u0=lambda t: jnp.full((1,), 0.1), horizon=1.0, num_steps=60
    )


def test_one_member_diverging_spares_the_others():
    traces = []
    problem = _blowup_problem(traces)
    solver = trajrep.ThetaFlow(gamma=2.0, theta_solver=EXPLICIT)
    ones = jnp.ones_like(problem.u0)
    u0 = jnp.array([0.1, 3.0, -0.2, 0.3])[:, None, None] * ones
    sols = solve_batch(problem, solver, u0=u0)
    status = np.asarray(sols.status)
    assert status[1] == Status.DIVERGED
    assert not np.isfinite(float(sols.error_initial[1, 0]))
    assert np.all(status[[0, 2, 3]] != Status.DIVERGED)
    # The same batch with a harmless member in place of the diverging one: the
    # other members are bit for bit the same (same compiled code, no cross-talk).
    before = len(traces)
    healthy = solve_batch(problem, solver, u0=u0.at[1].set(0.25 * ones))
    per_call = len(traces) - before  # the entry point's shape checks: the program is reused
    assert int(healthy.status[1]) != Status.DIVERGED
    # throw=True checks the batch's result after its program (the same one: no more traces
    # than a plain call), naming the rule of the first member that failed (member 0 ended
    # stalled, member 1 diverged).
    before = len(traces)
    with pytest.raises(Exception, match="solve_batch: a member ended stalled: .*dtheta_min"):
        jax.block_until_ready(solve_batch(problem, solver, u0=u0, throw=True))
    assert len(traces) - before == per_call
    with pytest.raises(Exception, match="solve_batch: a member ended diverged: .*non-finite"):
        jax.block_until_ready(solve_batch(problem, solver, u0=u0[1:2], throw=True))
    for x, y in zip(jax.tree.leaves(sols), jax.tree.leaves(healthy), strict=True):
        np.testing.assert_array_equal(np.asarray(x)[[0, 2, 3]], np.asarray(y)[[0, 2, 3]])
    # The best member never is the diverged one.
    assert int(best_index(sols)) != 1


def test_batch_of_gamma_rescales_theta(sim3):
    # dp/dθ = -γ J# e: γ only rescales θ (and the θ tolerances scale with 1/γ),
    # so the flow in γθ, and the final control, are the same for every γ.
    problem, solver = sim3
    gamma = jnp.array([1.0, 2.0, 4.0, 8.0])
    sols = solve_batch(problem, solver, gamma=gamma)
    gt = np.asarray(sols.theta_final * gamma)
    np.testing.assert_allclose(gt, gt[0], rtol=1e-6)
    np.testing.assert_allclose(
        sols.error_final, np.broadcast_to(sols.error_final[:1], (4, 1)), rtol=1e-6
    )
    assert np.ptp(np.asarray(sols.theta_final)) > 0.5 * float(sols.theta_final[0])
    with pytest.raises(ValueError, match="gamma"):
        solve_batch(problem, solver, gamma=jnp.array([1.0, -1.0]))


def test_take_picks_a_member_and_names_a_bad_index():
    tree = {"a": jnp.arange(6.0).reshape(3, 2), "b": jnp.arange(3)}
    assert take(tree, -1)["a"].tolist() == [4.0, 5.0] and int(take(tree, 1)["b"]) == 1
    assert take(tree, slice(1, 3))["a"].shape == (2, 2)
    with pytest.raises(IndexError, match=r"index must be in \[-3, 3\) for a batch of 3; got 3"):
        take(tree, 3)
    with pytest.raises(ValueError, match=r"must be batched.*\(\)"):
        take({"a": jnp.zeros(())}, 0)


def test_batch_of_q0_and_desired(sim3):
    problem, solver = sim3
    q0 = jnp.array([[0.0, 0.0, 0.0], [0.1, -0.1, 0.0], [0.0, 0.2, 0.3]])
    circles = trajrep.paper.Circle(period=jnp.full(3, 10.0), radius=jnp.array([1.0, 1.2, 0.8]))
    sols = solve_batch(problem, solver, q0=q0, desired=circles)
    ts = problem.grid.ts
    for i in range(3):
        member = take(sols, i)
        np.testing.assert_allclose(member.states[0], q0[i])
        np.testing.assert_allclose(member.desired, jax.vmap(take(circles, i))(ts), atol=1e-14)
    # Member 0 is the paper's problem itself (q0 = 0, unit circle).
    _assert_same_solution(take(sols, 0), trajrep.solve(problem, solver), 1e-6)
    assert len(set(np.round(np.asarray(sols.error_final[:, 0]), 6))) == 3
    # The same batch given as a batched Problem (problem_axes=0).
    problems = eqx.filter_vmap(
        lambda q, c: eqx.tree_at(lambda p: (p.q0, p.task.desired), problem, (q, c))
    )(q0, circles)
    again = solve_batch(problems, solver, problem_axes=0)
    np.testing.assert_allclose(again.error_final, sols.error_final, rtol=1e-10)
    np.testing.assert_array_equal(again.status, sols.status)


def test_batch_input_checks(sim3, u0_batch):
    problem, solver = sim3
    with pytest.raises(ValueError, match="at least one batched"):
        solve_batch(problem, solver)
    with pytest.raises(ValueError, match="shape"):
        solve_batch(problem, solver, u0=u0_batch[:, :-1])
    with pytest.raises(ValueError, match="different batch sizes"):
        solve_batch(problem, solver, u0=u0_batch, q0=jnp.zeros((3, 3)))
    with pytest.raises(ValueError, match="finite"):
        solve_batch(problem, solver, u0=u0_batch.at[2, 0, 0].set(jnp.nan))


def test_fourier_perturbations_are_seeded_and_scaled(sim3):
    problem, _ = sim3
    a = fourier_perturbations(problem, jax.random.key(3), 5, scale=0.2, harmonics=2)
    b = fourier_perturbations(problem, jax.random.key(3), 5, scale=0.2, harmonics=2)
    c = fourier_perturbations(problem, jax.random.key(4), 5, scale=0.2, harmonics=2)
    assert a.shape == (5, *problem.u0.shape)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    # RMS amplitude as asked, up to the trapezoid rule on the sampled grid.
    rms = np.array([float(control_rms(problem, d)) for d in a])
    np.testing.assert_allclose(rms, 0.2, rtol=2e-3)


def test_multistart_returns_the_best(sim3):
    problem, solver = sim3
    # K = 8 reuses the compiled batch of 8 of the other tests.
    best, sols = multistart(problem, solver, num_starts=8, seed=1)
    assert sols.status.shape == (8,)
    e = np.asarray(sols.error_final.sum(-1))
    ok = np.asarray(sols.status) != Status.DIVERGED
    assert float(best.error_final.sum()) == e[ok].min()
    assert int(best_index(sols)) == int(np.flatnonzero(ok)[np.argmin(e[ok])])
    # Start 0 is the problem's own u0: the same solve as trajrep.solve.
    _assert_same_solution(take(sols, 0), trajrep.solve(problem, solver), 1e-6)
    assert float(best.error_final.sum()) <= e[0]
    # The other starts really are different initial controls.
    assert len(set(np.round(np.asarray(sols.error_initial[:, 0]), 8))) == 8


_SHARDED_SCRIPT = textwrap.dedent(
    """
    import sys
    import jax, jax.numpy as jnp, numpy as np
    jax.config.update("jax_enable_x64", True)
    import diffrax
    import trajrep
    from trajrep._sharding import solve_sharded
    assert jax.device_count() == 2, jax.devices()
    ref = np.load(sys.argv[1])
    sim = trajrep.paper.simulation(3, num_steps=int(ref["N"]))
    problem, solver = sim.problem, sim.solver(theta_solver=diffrax.Tsit5())
    u0 = jnp.asarray(ref["u0"])
    sharded = solve_sharded(problem, solver, u0)
    assert len(sharded.status.sharding.device_set) == 2, sharded.status.sharding
    leaves = jax.tree.leaves(sharded)
    assert len(leaves) == int(ref["num_leaves"])
    for i, x in enumerate(leaves):
        y = ref[f"leaf{i}"]
        assert x.shape == y.shape, (i, x.shape, y.shape)
        assert np.array_equal(np.asarray(x), y, equal_nan=True), i
    # 7 members on 2 devices: padded to 8 (the program above, not a second one), the pad
    # dropped again.
    odd = solve_sharded(problem, solver, u0[:7])
    assert odd.status.shape == (7,)
    np.testing.assert_array_equal(odd.status, ref["status"][:7])
    np.testing.assert_array_equal(odd.num_steps, ref["num_steps"][:7])
    np.testing.assert_allclose(odd.error_final, ref["error_final"][:7], rtol=1e-8)
    print("SHARDED-OK")
    """
)


def test_sharded_equals_unsharded_on_two_host_devices(tmp_path, u0_batch, batch8):
    # The unsharded batch comes from this process (one device), the sharded one
    # from a subprocess with two forced CPU devices: every leaf must be equal.
    leaves = jax.tree.leaves(batch8)
    ref = tmp_path / "batch8.npz"
    np.savez(
        ref,
        N=N,
        u0=np.asarray(u0_batch),
        num_leaves=len(leaves),
        status=np.asarray(batch8.status),
        num_steps=np.asarray(batch8.num_steps),
        error_final=np.asarray(batch8.error_final),
        **{f"leaf{i}": np.asarray(x) for i, x in enumerate(leaves)},
    )
    env = dict(os.environ)
    flags = env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    env.update(XLA_FLAGS=flags.strip(), JAX_PLATFORMS="cpu")
    out = subprocess.run(
        [sys.executable, "-c", _SHARDED_SCRIPT, str(ref)],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-4000:]
    assert "SHARDED-OK" in out.stdout
