"""Saved results: exact save/load round trip, metadata, and run-to-run bit-identity."""

import dataclasses
import json
import os
import re
import zipfile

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
        if not isinstance(x, np.ndarray | jax.Array):  # a static field (e.g. a label)
            assert x == y, (name, x, y)
            continue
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
    assert s["gamma"] == 4.0 and s["max_steps"] == 64 and s["target_rtol"] == 1e-10
    assert s["theta_solver"]["class"] == "RosenbrockW" and s["integrator"]["class"] == "RK4"
    assert meta["user"] == {"run": 7}
    assert meta["dtypes"]["status"] == "int32" and meta["dtypes"]["control"] == "float64"
    assert meta["shapes"]["controls"] == [N + 1, 2] and meta["shapes"]["status"] == []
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


# Damaged files: each must give a ValueError naming the path, what was expected and what was
# found (or FileNotFoundError for no file), from load_solution and load_metadata alike.

EXPECTED = "expected a trajrep solution file written by trajrep.save_solution (format version 2)"


def _damaged(path, found):
    """The regex of the whole message for a damaged ``path``; ``found`` is a regex too."""
    return re.escape(f"cannot load {str(path)!r}: {EXPECTED}; found ") + found


def _saved(tmp_path, solution, name="sol.npz"):
    path = tmp_path / name
    save_solution(path, solution)
    return path


def _rewrite(path, edit):
    """Rewrite the npz at ``path`` with ``edit(dict of its arrays)`` applied."""
    with np.load(path) as data:
        arrays = dict(data)
    edit(arrays)
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def _edit_metadata(path, edit):
    def apply(arrays):
        meta = json.loads(str(arrays["__metadata__"]))
        edit(meta)
        arrays["__metadata__"] = np.array(json.dumps(meta))

    _rewrite(path, apply)


def _assert_both_raise(path, match, error=ValueError):
    with pytest.raises(error, match=match):
        load_solution(path)
    with pytest.raises(error, match=match):
        load_metadata(path)


def test_load_rejects_random_bytes(tmp_path):
    path = tmp_path / "noise.npz"
    path.write_bytes(np.random.default_rng(0).integers(0, 256, 1000, dtype=np.uint8).tobytes())
    _assert_both_raise(path, _damaged(path, r"a file that is not a zip/npz archive \(it begins b"))


def test_load_rejects_text_file(tmp_path):
    path = tmp_path / "notes.txt"
    path.write_text("theta, error\n0.0, 1.0\n")
    _assert_both_raise(
        path,
        _damaged(path, re.escape("a file that is not a zip/npz archive (it begins b'theta, e')")),
    )


def test_load_rejects_empty_file(tmp_path):
    path = tmp_path / "empty.npz"
    path.write_bytes(b"")
    _assert_both_raise(path, _damaged(path, re.escape("an empty file (0 bytes)")))


def test_load_rejects_npy_file(tmp_path):
    path = tmp_path / "one.npy"
    np.save(path, np.zeros(3))
    _assert_both_raise(path, _damaged(path, re.escape("a single .npy array, not an .npz archive")))


def test_load_rejects_truncated_file(tmp_path, solution):
    path = _saved(tmp_path, solution)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    _assert_both_raise(
        path,
        _damaged(path, rf"a truncated or damaged zip archive \({len(data) // 2} bytes; it begins"),
    )


def test_load_rejects_damaged_array(tmp_path, solution):
    # The zip directory is intact but one member's bytes are not: its CRC check fails.
    path = _saved(tmp_path, solution)
    with zipfile.ZipFile(path) as z:
        info = z.getinfo("controls.npy")
    data = bytearray(path.read_bytes())
    # The last byte of the member's data (its local header is at least 30 bytes long).
    at = info.header_offset + 30 + len(info.filename) + info.file_size - 1
    data[at] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(
        ValueError, match=_damaged(path, r"a damaged array 'controls' \(BadZipFile")
    ):
        load_solution(path)
    assert load_metadata(path)["format_version"] == 2  # the metadata itself is intact


def test_load_rejects_npz_without_metadata(tmp_path):
    path = tmp_path / "other.npz"
    np.savez(path, a=np.zeros(3), b=np.ones(2))
    _assert_both_raise(
        path,
        _damaged(
            path,
            re.escape("an npz archive without the '__metadata__' entry (missing metadata); ")
            + re.escape("it holds 'a', 'b'"),
        ),
    )


def test_load_rejects_metadata_not_json(tmp_path, solution):
    path = _saved(tmp_path, solution)
    _rewrite(path, lambda a: a.update(__metadata__=np.array("{format: trajrep")))
    _assert_both_raise(path, _damaged(path, r"metadata that is not JSON \(Expecting"))


def test_load_rejects_metadata_not_a_string(tmp_path, solution):
    path = _saved(tmp_path, solution)
    _rewrite(path, lambda a: a.update(__metadata__=np.arange(3)))
    _assert_both_raise(
        path,
        _damaged(
            path, re.escape("metadata that is not a JSON string (a int64 array of shape (3,))")
        ),
    )


def test_load_rejects_other_format(tmp_path, solution):
    path = _saved(tmp_path, solution)
    _edit_metadata(path, lambda m: m.update(format="someone.Else"))
    _assert_both_raise(
        path, _damaged(path, re.escape("metadata of another format ('someone.Else')"))
    )


def test_load_rejects_wrong_format_version(tmp_path, solution):
    path = _saved(tmp_path, solution)
    _edit_metadata(path, lambda m: m.update(format_version=9, trajrep_version="9.0"))
    _assert_both_raise(
        path,
        _damaged(
            path,
            re.escape(
                "unsupported format version 9 (written by trajrep 9.0); "
                "this trajrep reads version 2"
            ),
        ),
    )
    _edit_metadata(path, lambda m: m.pop("format_version"))
    _assert_both_raise(path, _damaged(path, re.escape("unsupported format version None")))


def test_load_rejects_missing_arrays(tmp_path, solution):
    path = _saved(tmp_path, solution)
    _rewrite(path, lambda a: [a.pop("ts"), a.pop("controls")])
    with pytest.raises(
        ValueError, match=_damaged(path, re.escape("missing array(s) 'controls', 'ts'"))
    ):
        load_solution(path)
    assert load_metadata(path)["status"] == solution.status_name


def test_load_rejects_wrong_dtype(tmp_path, solution):
    path = _saved(tmp_path, solution)
    _rewrite(path, lambda a: a.update(controls=a["controls"].astype(np.float32)))
    with pytest.raises(
        ValueError,
        match=_damaged(
            path, re.escape("array 'controls' of dtype float32 (the metadata records float64)")
        ),
    ):
        load_solution(path)


def test_load_rejects_wrong_shape(tmp_path, solution):
    path = _saved(tmp_path, solution)
    _rewrite(path, lambda a: a.update(states=a["states"][:10]))
    n, d = np.shape(solution.states)
    with pytest.raises(
        ValueError,
        match=_damaged(
            path, re.escape(f"array 'states' of shape (10, {d}) (the metadata records ({n}, {d}))")
        ),
    ):
        load_solution(path)


def test_load_missing_path(tmp_path):
    path = tmp_path / "nowhere" / "sol.npz"
    match = re.escape(f"[Errno 2] no such file; {EXPECTED}: {str(path)!r}")
    _assert_both_raise(path, match, FileNotFoundError)


def test_same_inputs_bit_identical(sim, solver, solution):
    # Run to run: the same compiled solve, and a problem rebuilt from scratch.
    again = trajrep.solve(sim.problem, solver)
    assert_bitwise_equal(solution, again)
    rebuilt = trajrep.paper.simulation(2, num_steps=N)
    assert_bitwise_equal(solution, trajrep.solve(rebuilt.problem, rebuilt.solver(max_steps=64)))


def test_round_trip_of_an_iterative_solution(tmp_path):
    # The static label ("iteration") and the stop reason survive the round trip.
    sim = trajrep.paper.simulation(3, num_steps=20)
    problem = dataclasses.replace(sim).problem
    problem = trajrep.Problem(
        problem.system,
        trajrep.ScalarTaskMap(problem.task.desired, control_penalty=1e-2),
        problem.q0,
        problem.u0,
        horizon=problem.grid.horizon,
        num_steps=20,
    )
    sol = trajrep.solve(problem, trajrep.LevenbergMarquardt(max_steps=30))
    path = tmp_path / "lm.npz"
    save_solution(path, sol)
    loaded = load_solution(path)
    assert loaded.progress_label == "iteration"
    assert loaded.reason_name == sol.reason_name
    assert_bitwise_equal(sol, loaded)


# A saved file whose arrays are consistent with its metadata but do not make a Solution.


def test_load_rejects_an_unknown_status_code(tmp_path, solution):
    path = _saved(tmp_path, solution)
    _rewrite(path, lambda a: a.update(status=np.array(42, np.int32)))
    with pytest.raises(
        ValueError,
        match=_damaged(path, re.escape("unknown status code(s) 42 in array 'status' (known: 0 ")),
    ):
        load_solution(path)


def test_load_rejects_an_unknown_reason_and_a_status_not_its_reasons(tmp_path, solution):
    path = _saved(tmp_path, solution)
    _rewrite(path, lambda a: a.update(reason=np.array(-1, np.int32)))
    with pytest.raises(ValueError, match=_damaged(path, re.escape("unknown reason code(s) -1"))):
        load_solution(path)
    path = _saved(tmp_path, solution, "other.npz")
    # STALLED (5) with the stop rule TARGET, which ends a solve converged.
    _rewrite(path, lambda a: a.update(status=np.array(5, np.int32), reason=np.array(0, np.int32)))
    with pytest.raises(
        ValueError,
        match=_damaged(
            path,
            re.escape("array 'status' = 5 (stalled) where array 'reason' = 0 (target) implies"),
        ),
    ):
        load_solution(path)


def test_load_rejects_shapes_and_dtypes_that_make_no_solution(tmp_path, solution):
    # The metadata records the edited shapes and dtypes: the arrays themselves are checked.
    def edit(path, **new):
        def apply(a):
            a.update(new)
            meta = json.loads(str(a["__metadata__"]))
            meta["shapes"] = {k: list(v.shape) for k, v in a.items() if k != "__metadata__"}
            meta["dtypes"] = {k: str(v.dtype) for k, v in a.items() if k != "__metadata__"}
            a["__metadata__"] = np.array(json.dumps(meta))

        _rewrite(path, apply)

    n, d = np.shape(solution.states)
    path = _saved(tmp_path, solution)
    edit(path, states=np.zeros((n - 1, d)))
    with pytest.raises(
        ValueError,
        match=_damaged(
            path, re.escape(f"array 'states' of shape ({n - 1}, {d}), whose K = {n - 1} disagrees")
        ),
    ):
        load_solution(path)
    path = _saved(tmp_path, solution, "batch.npz")
    edit(path, num_steps=np.zeros(2, np.int32))
    with pytest.raises(ValueError, match=_damaged(path, re.escape("array 'num_steps' of shape"))):
        load_solution(path)
    path = _saved(tmp_path, solution, "ints.npz")
    edit(path, progress=np.zeros(np.shape(solution.progress), np.int64))
    with pytest.raises(
        ValueError,
        match=_damaged(
            path, re.escape("array 'progress' of dtype int64 (expected a floating-point dtype)")
        ),
    ):
        load_solution(path)


# Writing is atomic: the previous file survives a failure, and no temporary file is left.


def _failing_savez(exc):
    """``np.savez`` that writes the archive's first bytes, then fails with ``exc``."""

    def savez(f, **arrays):
        f.write(b"PK\x03\x04 the first bytes of an archive")
        f.flush()
        raise exc

    return savez


@pytest.mark.parametrize("exc", [OSError(28, "No space left on device"), KeyboardInterrupt()])
def test_a_failed_save_keeps_the_previous_file(tmp_path, solution, monkeypatch, exc):
    path = _saved(tmp_path, solution)
    before = path.read_bytes()
    monkeypatch.setattr(np, "savez", _failing_savez(exc))
    with pytest.raises(type(exc)):
        save_solution(path, solution)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temporary file
    monkeypatch.undo()
    assert_bitwise_equal(solution, load_solution(path))
    # A first save that fails leaves no file at all.
    monkeypatch.setattr(np, "savez", _failing_savez(exc))
    with pytest.raises(type(exc)):
        save_solution(tmp_path / "new.npz", solution)
    assert [p.name for p in tmp_path.iterdir()] == [path.name]


def test_atomic_write_replaces_keeps_the_mode_and_follows_links(tmp_path):
    from trajrep._io import atomic_write

    path = tmp_path / "a.json"
    with atomic_write(path, "w") as f:
        assert f.name != str(path) and f.name.endswith(".json")  # a temporary file beside it
        f.write("one")
        assert path.exists() is False  # nothing is seen before the block ends
    assert path.read_text() == "one"
    umask = os.umask(0o022)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask  # a new file's usual mode
    path.chmod(0o600)
    link = tmp_path / "link.json"
    link.symlink_to(path)
    with atomic_write(link, "w") as f:
        f.write("two")
    assert link.is_symlink() and path.read_text() == "two"
    assert path.stat().st_mode & 0o777 == 0o600
    with pytest.raises(ValueError, match="mode must be 'wb' or 'w'; got 'a'"):
        with atomic_write(path, "a"):
            pass
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "link.json"]
