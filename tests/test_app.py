"""The applications' process setup and the compilation cache (each case in a fresh process:
they change process-wide settings, which the library itself never does)."""

import hashlib
import json
import os
import pathlib
import pickle
import re
import subprocess
import sys
import textwrap
import threading

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import trajrep
from trajrep._cache import CacheDirectoryError
from trajrep._exported import SUFFIX, ProgramStore, write_atomically
from trajrep.systems import Unicycle

SCRIPT = textwrap.dedent(
    """
    import json, os, sys
    import jax
    hits = []
    jax.monitoring.register_event_listener(
        lambda name, **kw: hits.append(name) if name.endswith("cache_hits") else None
    )
    import trajrep
    before = dict(
        x64=bool(jax.config.jax_enable_x64),
        cache=jax.config.jax_compilation_cache_dir,
        flags=os.environ.get("XLA_FLAGS"),
    )
    setup = trajrep.setup_application(cache=sys.argv[1] == "cache")
    sim = trajrep.paper.simulation(3, num_steps=20)
    solver = trajrep.GaussNewton() if sys.argv[2:] == ["gauss-newton"] else sim.solver()
    sol = jax.block_until_ready(trajrep.solve(sim.problem, solver))
    print(json.dumps(dict(
        before=before,
        x64=bool(jax.config.jax_enable_x64),
        flags=os.environ.get("XLA_FLAGS"),
        set_here=setup.xla_flags_set_here,
        cache_dir=None if setup.cache_dir is None else str(setup.cache_dir),
        cache_after=jax.config.jax_compilation_cache_dir,
        adjoint=trajrep.RK4().resolved_adjoint,
        hits=len(hits),
        error=float(sol.error_final[0]),
        status=int(sol.status),
    )))
    """
)


def run(tmp_path, *args, **env):
    full = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "TRAJREP_NO_CACHE")}
    full.update(env)
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, *args],
        capture_output=True,
        text=True,
        env=full,
        cwd=tmp_path,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_the_cache_is_written_and_hit_by_the_next_process(tmp_path):
    cache = tmp_path / "cache"
    first = run(tmp_path, "cache", TRAJREP_CACHE_DIR=str(cache))
    # Importing trajrep changed nothing; the setup did.
    assert first["before"] == {"x64": False, "cache": None, "flags": None}
    assert first["x64"] and first["set_here"] and first["cache_dir"] == str(cache)
    assert "xla_cpu_small_while_loop_byte_threshold=1000000" in first["flags"]
    assert first["adjoint"] == "autodiff"
    assert first["hits"] == 0
    # The θ-flow's program holds no host callback, so it was stored (several MB, not
    # only the small helper programs) ...
    sizes = [p.stat().st_size for p in cache.iterdir() if p.name.startswith("jit__solve")]
    assert sizes and max(sizes) > 100_000, sorted(p.name for p in cache.iterdir())
    # ... and the next process loads it: the same numbers, without compiling it again.
    second = run(tmp_path, "cache", TRAJREP_CACHE_DIR=str(cache))
    assert second["hits"] > 0
    assert second["error"] == first["error"] and second["status"] == first["status"]


def test_users_settings_win(tmp_path):
    # XLA_FLAGS set (even empty) is the user's; TRAJREP_NO_CACHE leaves the cache off, and a
    # solve does not switch it on (Gauss-Newton: a solve at a fraction of the θ-flow's compile
    # at XLA's default level, which the test above runs).
    out = run(tmp_path, "cache", "gauss-newton", XLA_FLAGS="", TRAJREP_NO_CACHE="1")
    assert out["flags"] == "" and not out["set_here"] and out["cache_dir"] is None
    assert out["cache_after"] is None
    assert out["adjoint"] == "structured"  # XLA's default threshold: the structured adjoint


def test_enable_compilation_cache_rejects_a_file(tmp_path):
    path = tmp_path / "not_a_directory"
    path.write_text("")
    with pytest.raises(ValueError, match="path must be a directory.*not_a_directory"):
        trajrep.enable_compilation_cache(path)


# ------------------------------------------------------------- the stored programs


class TraceLog:
    """The names of the functions traced. Printed without its contents, which is what the
    store's key sees of it (a list would be keyed by value: every trace would change it)."""

    def __init__(self):
        self.names: list[str] = []

    def __repr__(self):
        return "TraceLog()"


TRACED = TraceLog()


def counted_solve(problem, solver):
    TRACED.names.append("solve")  # once per trace
    return trajrep.solve(problem, solver)


def affine(x, scale, *, shift):
    TRACED.names.append("affine")
    return {"y": scale * x + shift, "n": x.shape[0]}


@pytest.fixture(scope="module")
def small_problem():
    # Gauss-Newton: a Solution like the θ-flow's, at a fraction of its compile time (the
    # command's θ-flow runs through the store in tests/test_cli.py).
    sim = trajrep.paper.simulation(3, num_steps=20)
    return sim.problem, trajrep.GaussNewton()


def assert_bitwise_equal(a, b):
    leaves_a, tree_a = jax.tree_util.tree_flatten(a)
    leaves_b, tree_b = jax.tree_util.tree_flatten(b)
    assert tree_a == tree_b
    for x, y in zip(leaves_a, leaves_b, strict=True):
        if eqx.is_array(x):
            assert x.dtype == y.dtype and x.shape == y.shape
            assert np.asarray(x).tobytes() == np.asarray(y).tobytes()
        else:
            assert x == y


def test_a_stored_solve_is_bitwise_the_solve_and_is_loaded_without_tracing(tmp_path, small_problem):
    # No cache may change an answer: exported, loaded and not stored, the same bits.
    problem, solver = small_problem
    TRACED.names.clear()
    first = ProgramStore(tmp_path)
    stored = first.call(counted_solve, problem, solver)
    assert TRACED.names == ["solve"] and first.counts == {"exported": 1}
    assert [p.suffix for p in tmp_path.iterdir()] == [SUFFIX]  # one file, no pickle beside
    # A new store on the same directory (as a new process has) loads it: no trace.
    second = ProgramStore(tmp_path)
    loaded = second.call(counted_solve, problem, solver)
    assert TRACED.names == ["solve"] and second.counts == {"loaded": 1}
    direct = trajrep.solve(problem, solver)
    for sol in (stored, loaded):
        assert type(sol) is trajrep.Solution and sol.progress_label == direct.progress_label
        assert_bitwise_equal(sol, direct)


def test_the_key_follows_shapes_dtypes_and_static_values(tmp_path):
    store = ProgramStore(tmp_path)
    x = jnp.ones(3)

    def key(*args, **kwargs):
        return store.key(affine, args, kwargs)

    assert key(x, 2.0, shift=1.0) == key(jnp.zeros(3), 2.0, shift=1.0)  # values are inputs
    others = [
        key(jnp.ones(4), 2.0, shift=1.0),
        key(jnp.ones(3, jnp.float32), 2.0, shift=1.0),
        key(x, 3.0, shift=1.0),
        key(x, 2.0, shift=0.5),
        key(x, jnp.asarray(2.0), shift=1.0),
    ]
    assert len({key(x, 2.0, shift=1.0), *others}) == 6
    # An argument without a stable text (printed with its address) is not stored: traced.
    assert key(x, 2.0, shift=object()) is None


DRIFT_GAIN = 0.5


def drift_helper(q):
    return DRIFT_GAIN * jnp.ones_like(q)


DRIFT_JACOBIAN = jax.jacfwd(jnp.cos)


def with_system(problem, system):
    return eqx.tree_at(lambda p: p.system, problem, system)


def test_the_key_follows_the_code_of_the_users_classes(tmp_path, small_problem, monkeypatch):
    # The same class name and fields each time: only the code differs.
    problem, solver = small_problem
    store = ProgramStore(tmp_path)

    def key(system):
        return store.key(trajrep.solve, (with_system(problem, system), solver), {})

    class Mine(Unicycle):
        def drift(self, q):
            return jnp.zeros_like(q)

    base = key(Mine())
    assert base is not None and base != key(Unicycle())

    class Mine(Unicycle):  # the same code again: the same key (another process finds it)
        def drift(self, q):
            return jnp.zeros_like(q)

    assert key(Mine()) == base

    class Mine(Unicycle):  # other code
        def drift(self, q):
            return 0 * q

    other_code = key(Mine())

    class Mine(Unicycle):  # a constant changed
        def drift(self, q):
            return jnp.zeros_like(q) + 1e-9

    constant = key(Mine())
    gain = 0.25

    class Mine(Unicycle):  # a closure's variable
        def drift(self, q):
            return gain * q

    closure = key(Mine())
    gain = 0.5
    closure_changed = key(Mine())

    class Mine(Unicycle):  # a module-level helper, and the global it reads
        def drift(self, q):
            return drift_helper(q)

    helper = key(Mine())
    monkeypatch.setattr(sys.modules[__name__], "DRIFT_GAIN", 0.75)
    global_changed = key(Mine())
    # A global without a stable description: no key (an ordinary traced call).
    monkeypatch.setattr(sys.modules[__name__], "DRIFT_GAIN", object())
    assert key(Mine()) is None
    monkeypatch.setattr(sys.modules[__name__], "drift_helper", lambda q: q)
    helper_changed = key(Mine())

    class Mine(Unicycle):  # a global function JAX made of another
        def drift(self, q):
            return DRIFT_JACOBIAN(q) @ q

    transformed = key(Mine())
    monkeypatch.setattr(sys.modules[__name__], "DRIFT_JACOBIAN", jax.jacfwd(jnp.sin))
    transformed_changed = key(Mine())
    keys = [base, other_code, constant, closure, closure_changed, helper, global_changed]
    keys += [helper_changed, transformed, transformed_changed]
    assert len(set(keys)) == len(keys)


def test_a_redefined_system_is_not_answered_by_the_old_program(tmp_path, small_problem):
    problem, solver = small_problem

    class Drifting(trajrep.ControlAffineSystem):
        state_dim = 3
        control_dim = 2

        def drift(self, q):
            return jnp.array([0.0, 0.0, 0.01])

        def control_matrix(self, q):
            return Unicycle().control_matrix(q)

        def output(self, q):
            return q

    old = with_system(problem, Drifting())
    store = ProgramStore(tmp_path)
    old_sol = store.call(trajrep.solve, old, solver)
    assert store.counts == {"exported": 1}

    class Drifting(trajrep.ControlAffineSystem):  # the same name and fields, one constant
        state_dim = 3
        control_dim = 2

        def drift(self, q):
            return jnp.array([0.0, 0.0, 0.05])

        def control_matrix(self, q):
            return Unicycle().control_matrix(q)

        def output(self, q):
            return q

    new = with_system(problem, Drifting())
    # The names, fields and shapes (the tree structure's text) cannot tell the two apart.
    assert str(jax.tree_util.tree_structure(new)) == str(jax.tree_util.tree_structure(old))
    fresh = ProgramStore(tmp_path)  # as the next process
    new_sol = fresh.call(trajrep.solve, new, solver)
    assert fresh.counts == {"exported": 1}  # not loaded: the old file is not this program
    store.call(trajrep.solve, new, solver)  # the first store: the file the second wrote
    assert store.counts == {"exported": 1, "loaded": 1}
    assert len(list(tmp_path.glob("*" + SUFFIX))) == 2
    assert_bitwise_equal(new_sol, trajrep.solve(new, solver))
    assert not np.allclose(new_sol.control, old_sol.control, rtol=0, atol=1e-6)


def _rewrite(path, structure=None, program=None):
    """The stored file with its structure (JSON) or program replaced, its manifest valid."""
    head, _, payload = path.read_bytes().partition(b"\n")
    manifest = json.loads(head)
    n = manifest["structure_bytes"]
    structure = payload[:n] if structure is None else json.dumps(structure).encode()
    program = payload[n:] if program is None else program
    manifest.update(
        structure_bytes=len(structure),
        program_bytes=len(program),
        sha256=hashlib.sha256(structure + program).hexdigest(),
    )
    return json.dumps(manifest).encode() + b"\n" + structure + program


def _flip(data: bytes, at: int) -> bytes:
    return data[:at] + bytes([data[at] ^ 0x10]) + data[at + 1 :]


DAMAGES = {
    "truncated": (lambda p, good: good[: len(good) // 2], "truncated"),
    "a byte of the program": (lambda p, good: _flip(good, len(good) - 50), "sha256"),
    "a byte of the manifest": (lambda p, good: _flip(good, 2), "manifest|format"),
    "not a program": (lambda p, good: _rewrite(p, program=b"junk" * 100), "deserialise"),
    "a function for a class": (
        lambda p, good: _rewrite(p, structure=["module", "os", "system", []]),
        "not a class",
    ),
    "the old format": (lambda p, good: good[good.index(b"\n") + 1 :], "manifest"),
}


@pytest.mark.parametrize("damage", DAMAGES)
def test_a_damaged_file_is_deleted_with_a_warning_and_exported_anew(tmp_path, damage):
    x = jnp.arange(3.0)
    ProgramStore(tmp_path).call(affine, x, 2.0, shift=1.0)
    (path,) = tmp_path.glob("*" + SUFFIX)
    good = path.read_bytes()
    make, reason = DAMAGES[damage]
    path.write_bytes(make(path, good))
    store = ProgramStore(tmp_path)
    with pytest.warns(RuntimeWarning) as caught:
        out = store.call(affine, x, 2.0, shift=1.0)
    (warning,) = caught
    message = str(warning.message)
    assert str(path) in message and "\n" not in message
    assert re.search(reason, message), message
    np.testing.assert_array_equal(out["y"], 2.0 * x + 1.0)
    assert out["n"] == 3 and store.counts == {"dropped": 1, "exported": 1}
    # Rewritten whole: the next store loads it.
    again = ProgramStore(tmp_path)
    np.testing.assert_array_equal(again.call(affine, x, 2.0, shift=1.0)["y"], out["y"])
    assert again.counts == {"loaded": 1}


class Payload:
    """Creates ``marker`` when unpickled."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_nothing_stored_is_unpickled(tmp_path):
    x = jnp.arange(3.0)
    ProgramStore(tmp_path).call(affine, x, 2.0, shift=1.0)
    (path,) = tmp_path.glob("*" + SUFFIX)
    marker = tmp_path / "unpickled"
    payload = pickle.dumps(Payload(marker))
    # Where the output's structure was once pickled: never read.
    path.with_suffix(".out").write_bytes(payload)
    store = ProgramStore(tmp_path)
    out = store.call(affine, x, 2.0, shift=1.0)
    assert store.counts == {"loaded": 1} and out["n"] == 3
    # In place of the structure (a valid manifest): not a structure of this program.
    path.write_bytes(_rewrite(path, structure=["value", payload.decode("latin-1")]))
    store = ProgramStore(tmp_path)
    with pytest.warns(RuntimeWarning, match="structure"):
        out = store.call(affine, x, 2.0, shift=1.0)
    np.testing.assert_array_equal(out["y"], 2.0 * x + 1.0)
    assert not marker.exists()
    pickle.loads(payload)  # the payload would have run
    assert marker.exists()


def test_the_stored_call_falls_back_and_refuses_closures(tmp_path):
    x = jnp.arange(3.0)
    TRACED.names.clear()
    out = ProgramStore(tmp_path).call(affine, x, 2.0, shift=1.0)
    np.testing.assert_array_equal(out["y"], 2.0 * x + 1.0)
    assert out["n"] == 3 and TRACED.names == ["affine"]
    with pytest.raises(TypeError, match="fn must be a module-level function"):
        ProgramStore(tmp_path).call(lambda v: affine(v, 2.0, shift=x), x)
    # Not storable: an ordinary call, counted as one.
    store = ProgramStore(tmp_path)
    out = store.call(affine, x, 2.0, shift=Unprintable(1.0))
    np.testing.assert_array_equal(out["y"], 2.0 * x + 1.0)
    assert store.counts == {"traced": 1} and TRACED.names == ["affine", "affine"]


class Unprintable(float):
    """A float printed with its address: no stable key."""

    __repr__ = object.__repr__


def test_racing_writers_never_leave_a_partial_file(tmp_path):
    path = tmp_path / ("entry" + SUFFIX)
    versions = [bytes([i]) * (300_000 + 7_000 * i) for i in (1, 2)]
    stop, seen = threading.Event(), []

    def write(data):
        for _ in range(40):
            write_atomically(path, data)

    def read():
        while not stop.is_set():
            if path.exists():
                seen.append(path.read_bytes() in versions)

    reader = threading.Thread(target=read)
    writers = [threading.Thread(target=write, args=(v,)) for v in versions]
    reader.start()
    for w in writers:
        w.start()
    for w in writers:
        w.join()
    stop.set()
    reader.join()
    assert seen and all(seen)
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temporary file left


USER_MODULE = """
import jax.numpy as jnp
from trajrep.systems import Unicycle

GAINS = {"drift": 0.1, "unused": [1, 2]}


def helper(q):
    return GAINS["drift"] * jnp.ones_like(q)


class Mine(Unicycle):
    names = frozenset({"a", "b", "c", "d"})

    def drift(self, q):
        return helper(q) if "a" in {"a", "b", "e"} else q
"""


def test_the_key_is_the_same_in_another_process(tmp_path, small_problem, monkeypatch):
    # A key that changed from process to process would never be found again: the paper's
    # problem, and one with a user's system from a module file (sets among its constants,
    # whose order follows the string hash seed).
    (tmp_path / "store_user_module.py").write_text(USER_MODULE)
    script = textwrap.dedent(
        """
        import equinox as eqx
        import jax
        jax.config.update("jax_enable_x64", True)
        import trajrep
        from trajrep._exported import ProgramStore
        from store_user_module import Mine
        sim = trajrep.paper.simulation(3, num_steps=20)
        mine = eqx.tree_at(lambda p: p.system, sim.problem, Mine())
        for problem in (sim.problem, mine):
            print(ProgramStore(".").key(trajrep.solve, (problem, trajrep.GaussNewton()), {}))
        """
    )
    path = os.pathsep.join([str(pathlib.Path(trajrep.__file__).parents[1]), str(tmp_path)])
    env = {**os.environ, "PYTHONPATH": path, "PYTHONHASHSEED": "12345"}
    proc = subprocess.run(
        [sys.executable, "-c", script],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=300,
        env=env,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    problem, solver = small_problem
    monkeypatch.syspath_prepend(str(tmp_path))
    from store_user_module import Mine

    store = ProgramStore(tmp_path)
    here = [
        store.key(trajrep.solve, (p, solver), {}) for p in (problem, with_system(problem, Mine()))
    ]
    assert None not in here and len(set(here)) == 2
    assert proc.stdout.split()[-2:] == here


def test_an_unusable_cache_directory_is_named(tmp_path, monkeypatch):
    file = tmp_path / "a_file"
    file.write_text("")
    for where, words in [(file, "got a file"), (file / "sub", "cannot write")]:
        monkeypatch.setenv("TRAJREP_CACHE_DIR", str(where))
        with pytest.raises(CacheDirectoryError) as info:
            trajrep.enable_compilation_cache()
        assert re.match(
            f"TRAJREP_CACHE_DIR must be a (writable )?directory.*{words}", str(info.value)
        )
        assert str(where) in str(info.value)
