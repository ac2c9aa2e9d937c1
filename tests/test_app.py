"""The applications' process setup and the compilation cache (each case in a fresh process:
they change process-wide settings, which the library itself never does)."""

import json
import os
import subprocess
import sys
import textwrap

import jax.numpy as jnp
import numpy as np
import pytest

import trajrep
from trajrep._exported import SUFFIX, ProgramStore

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

TRACED: list[str] = []


def counted_solve(problem, solver):
    TRACED.append("solve")  # once per trace
    return trajrep.solve(problem, solver)


def affine(x, scale, *, shift):
    TRACED.append("affine")
    return {"y": scale * x + shift, "n": x.shape[0]}


@pytest.fixture(scope="module")
def small_problem():
    # Gauss-Newton: a Solution like the θ-flow's, at a fraction of its compile time (the
    # command's θ-flow runs through the store in tests/test_cli.py).
    sim = trajrep.paper.simulation(3, num_steps=20)
    return sim.problem, trajrep.GaussNewton()


def test_a_stored_solve_is_the_solve_and_is_loaded_without_tracing(tmp_path, small_problem):
    problem, solver = small_problem
    TRACED.clear()
    stored = ProgramStore(tmp_path).call(counted_solve, problem, solver)
    assert TRACED == ["solve"]
    assert sorted(p.suffix for p in tmp_path.iterdir()) == [SUFFIX, ".out"]
    # A new store on the same directory (as a new process has) loads it: no trace.
    loaded = ProgramStore(tmp_path).call(counted_solve, problem, solver)
    assert TRACED == ["solve"]
    direct = trajrep.solve(problem, solver)
    for sol in (stored, loaded):
        assert type(sol) is trajrep.Solution and sol.progress_label == direct.progress_label
        assert int(sol.status) == int(direct.status) and int(sol.reason) == int(direct.reason)
        np.testing.assert_allclose(sol.control, direct.control, rtol=0, atol=1e-12)
        np.testing.assert_allclose(sol.error_history, direct.error_history, rtol=1e-12)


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


def test_the_stored_call_falls_back_and_refuses_closures(tmp_path):
    x = jnp.arange(3.0)
    TRACED.clear()
    out = ProgramStore(tmp_path).call(affine, x, 2.0, shift=1.0)
    np.testing.assert_array_equal(out["y"], 2.0 * x + 1.0)
    assert out["n"] == 3 and TRACED == ["affine"]
    # A damaged file: exported again (traced once more), the same result.
    for path in tmp_path.glob("*" + SUFFIX):
        path.write_bytes(b"not a program")
    again = ProgramStore(tmp_path).call(affine, x, 2.0, shift=1.0)
    np.testing.assert_array_equal(again["y"], out["y"])
    assert TRACED == ["affine", "affine"]
    with pytest.raises(TypeError, match="fn must be a module-level function"):
        ProgramStore(tmp_path).call(lambda v: affine(v, 2.0, shift=x), x)


def test_the_key_is_the_same_in_another_process(tmp_path, small_problem):
    # A key that changed from process to process would never be found again.
    script = textwrap.dedent(
        """
        import jax
        jax.config.update("jax_enable_x64", True)
        import trajrep
        from trajrep._exported import ProgramStore
        sim = trajrep.paper.simulation(3, num_steps=20)
        print(ProgramStore(".").key(trajrep.solve, (sim.problem, trajrep.GaussNewton()), {}))
        """
    )
    proc = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, cwd=tmp_path, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    problem, solver = small_problem
    here = ProgramStore(tmp_path).key(trajrep.solve, (problem, solver), {})
    assert here is not None and proc.stdout.split()[-1] == here
