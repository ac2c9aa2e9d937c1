"""Saved results: exact save/load round trip, metadata, and run-to-run bit-identity."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import trajrep
from trajrep._io import describe, load_metadata, load_solution, save_solution

jax.config.update("jax_enable_x64", True)

N = 100


@pytest.fixture(scope="module")
def sim():
    return trajrep.paper.simulation(2, num_steps=N)


@pytest.fixture(scope="module")
def solver(sim):
    return sim.solver(max_steps=64)


@pytest.fixture(scope="module")
def solution(sim, solver):
    return trajrep.solve(sim.problem, solver)


def _fields(sol):
    return {f.name: getattr(sol, f.name) for f in dataclasses.fields(trajrep.Solution)}


def assert_bitwise_equal(a, b):
    for name, x in _fields(a).items():
        y = getattr(b, name)
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype, (name, x.dtype, y.dtype)
        assert x.shape == y.shape, (name, x.shape, y.shape)
        # equal_nan: the histories are padded with inf, compared exactly as well.
        assert np.array_equal(x, y, equal_nan=True), name
        assert x.tobytes() == y.tobytes(), name


def test_round_trip_is_exact(tmp_path, sim, solver, solution):
    path = tmp_path / "sim2.npz"
    save_solution(path, solution, problem=sim.problem, solver=solver, metadata={"run": 7})
    loaded = load_solution(path)
    assert isinstance(loaded, trajrep.Solution)
    assert_bitwise_equal(solution, loaded)
    assert loaded.status_name == solution.status_name
    theta, err = loaded.history()
    theta0, err0 = solution.history()
    assert np.array_equal(theta, theta0) and np.array_equal(err, err0)


def test_metadata(tmp_path, sim, solver, solution):
    path = tmp_path / "sim2.npz"
    save_solution(path, solution, problem=sim.problem, solver=solver, metadata={"run": 7})
    meta = load_metadata(path)
    assert meta["trajrep_version"] == trajrep.__version__
    assert meta["status"] == solution.status_name
    p = meta["problem"]
    assert p["system"]["class"] == "Unicycle"
    assert (p["state_dim"], p["control_dim"], p["output_dim"]) == (3, 2, 3)
    assert p["task"]["class"] == "VectorTaskMap"
    assert p["task"]["desired"] == {"class": "Circle", "period": 5.0, "radius": 1.0}
    assert p["control"]["class"] == "SampledControl"
    assert p["horizon"] == 5.0 and p["num_steps"] == N
    assert p["q0"] == [0.0, -1.0, 0.0]
    s = meta["solver"]
    assert s["class"] == "ThetaFlow"
    assert s["gamma"] == 4.0 and s["max_steps"] == 64 and s["rtol"] == 1e-6
    assert s["theta_solver"]["class"] == "Tsit5" and s["integrator"]["class"] == "RK4"
    assert meta["user"] == {"run": 7}
    assert meta["dtypes"]["status"] == "int32" and meta["dtypes"]["control"] == "float64"
    json.dumps(meta)  # plain JSON all the way down


def test_system_float_fields_in_metadata():
    sim1 = trajrep.paper.simulation(1, num_steps=10)
    d = describe(sim1.problem.system)
    assert d["class"] == "RRbarManipulator"
    assert (d["l1"], d["l2"], d["m1"], d["m2"]) == (0.5, 0.5, 1.0, 0.5)


def test_path_is_used_as_given(tmp_path, solution):
    # numpy appends ".npz" to a bare name; the file must land where the user said.
    path = tmp_path / "result.bin"
    save_solution(path, solution)
    assert path.exists() and not (tmp_path / "result.bin.npz").exists()
    assert_bitwise_equal(solution, load_solution(str(path)))
    assert "problem" not in load_metadata(path)


def test_round_trip_keeps_float32(tmp_path, solution):
    # A float32 solution (from a run without x64) must come back float32, not cast.
    sol32 = jax.tree.map(
        lambda x: x.astype(jnp.float32) if jnp.issubdtype(x.dtype, jnp.floating) else x, solution
    )
    path = tmp_path / "f32.npz"
    save_solution(path, sol32)
    loaded = load_solution(path)
    assert loaded.controls.dtype == np.float32 and loaded.status.dtype == np.int32
    assert_bitwise_equal(sol32, loaded)


def test_batched_round_trip(tmp_path, solution):
    batch = jax.tree.map(lambda x: jnp.stack([x, x]), solution)
    path = tmp_path / "batch.npz"
    save_solution(path, batch)
    assert_bitwise_equal(batch, load_solution(path))
    assert load_metadata(path)["status"] == [solution.status_name] * 2


def test_save_rejects_bad_input(tmp_path, solution):
    with pytest.raises(TypeError, match="solution must be a trajrep.Solution; got dict"):
        save_solution(tmp_path / "x.npz", {"control": np.zeros(3)})
    with pytest.raises(TypeError, match="metadata must be JSON-serialisable"):
        save_solution(tmp_path / "x.npz", solution, metadata={"f": object()})


def test_load_rejects_foreign_file(tmp_path):
    path = tmp_path / "other.npz"
    np.savez(path, a=np.zeros(3))
    with pytest.raises(ValueError, match="is not a saved trajrep.Solution"):
        load_solution(path)


def test_same_inputs_bit_identical(sim, solver, solution):
    # Run to run: the same compiled solve, and a problem rebuilt from scratch.
    again = trajrep.solve(sim.problem, solver)
    assert_bitwise_equal(solution, again)
    rebuilt = trajrep.paper.simulation(2, num_steps=N)
    assert_bitwise_equal(solution, trajrep.solve(rebuilt.problem, rebuilt.solver(max_steps=64)))
