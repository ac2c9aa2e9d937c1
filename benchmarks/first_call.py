"""Benchmark: time to first result, and one θ-step against the rollout alone.

``python -m benchmarks.first_call [--baseline DIR] [--samples N] [--repeats R] [--json FILE]``

(1) **Time to first result.** Each measurement is a fresh Python process (a first
call is a property of a process), on the paper's three simulations with the
θ-flow and, on the K1 simulations (1 and 3), Gauss-Newton and multiple shooting.
It reports the process's import time, then for the first call the time JAX spent
tracing (``jaxpr_trace``), lowering to MLIR, compiling in XLA (``backend_compile``)
or loading from the persistent cache, and the whole first call; then the solve
time of the compiled program (median of ``--repeats`` calls). Configurations:

* ``baseline``: the trajrep found at ``--baseline DIR`` (e.g. a ``git worktree`` of
  an older commit), persistent cache off, the library's defaults;
* ``library``: this trajrep the same way (no application setup: XLA's default flags,
  no cache), so that its solve time compares with the baseline's like for like;
* ``cold``: this trajrep with the applications' setup
  (:func:`trajrep._app.setup_application`) and an empty cache directory;
* ``warm``: the same again, in a new process, on the cache the ``cold`` run wrote;
* ``export`` and ``stored``: the ``trajrep`` command's path, the solve called through the
  applications' store of exported programs (:class:`trajrep._exported.ProgramStore`):
  ``export`` traces, exports and stores the program (on the cache ``warm`` used),
  ``stored`` is a new process that loads it (no tracing of the solver).

Processes of the three configurations run in alternation, ``--rounds`` times; the
tables show medians.

(2) **θ-step / rollout.** One θ-step (``linearise`` + the pseudo-inverse direction)
and one forward rollout, each repeated ``K`` times inside one compiled
``fori_loop`` (so the ~0.1 ms dispatch of a separate call does not hide the
cost), timed in alternation in one process; once with the applications' XLA:CPU
setup and once without it (``XLA_FLAGS`` empty), each in its own process.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
CASES = [(1, "flow"), (2, "flow"), (3, "flow"), (1, "gauss-newton"), (3, "gauss-newton"),
         (1, "multiple-shooting"), (3, "multiple-shooting")]  # fmt: skip
EVENTS = {
    "/jax/core/compile/jaxpr_trace_duration": "trace_s",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
    "/jax/core/compile/backend_compile_duration": "compile_s",
    "/jax/compilation_cache/cache_retrieval_time_sec": "cache_load_s",
}


# ----------------------------------------------------------------------- child processes


def _child_first_call(
    simulation: int, method: str, samples: int, repeats: int, setup: bool, stored: bool
):
    t_start = time.perf_counter()
    import jax

    events: dict[str, float] = {}

    def listener(name, seconds, **kwargs):
        if name in EVENTS:
            events[EVENTS[name]] = events.get(EVENTS[name], 0.0) + seconds

    jax.monitoring.register_event_duration_secs_listener(listener)
    programs = None
    if setup:
        from trajrep._app import setup_application

        app = setup_application()
        programs = app.programs if stored else None
    else:
        jax.config.update("jax_enable_x64", True)
    import trajrep

    assert (
        pathlib.Path(trajrep.__file__)
        .resolve()
        .is_relative_to(pathlib.Path(os.environ["PYTHONPATH"]).resolve())
    ), trajrep.__file__
    sim = trajrep.paper.simulation(simulation, num_steps=samples)
    if method == "flow":
        solver = sim.solver()
    elif method == "gauss-newton":
        solver = trajrep.GaussNewton()
    else:
        solver = trajrep.MultipleShooting()
    if stored:
        assert programs is not None, "no program store (is flatbuffers installed?)"

        def solve():
            return programs.call(trajrep.solve, sim.problem, solver)
    else:

        def solve():
            return trajrep.solve(sim.problem, solver)

    import_s = time.perf_counter() - t_start
    before = dict(events)
    t0 = time.perf_counter()
    sol = jax.block_until_ready(solve())
    first_s = time.perf_counter() - t0
    first = {k: events.get(k, 0.0) - before.get(k, 0.0) for k in EVENTS.values()}
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        sol = jax.block_until_ready(solve())
        times.append(time.perf_counter() - t0)
    out = dict(
        import_s=import_s,
        first_call_s=first_s,
        solve_s=statistics.median(times),
        status=str(trajrep.Status(int(sol.status)).name).lower(),
        error_final=float(jax.numpy.sum(sol.error_final)),
        **first,
    )
    print(json.dumps(out))


def _child_step_ratio(samples: int, loops: int, repeats: int):
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    import trajrep

    rows = []
    for simulation in (1, 3):
        sim = trajrep.paper.simulation(simulation, num_steps=samples)
        problem, integ, gamma = sim.problem, trajrep.RK4(), sim.gamma

        def step(p):
            lin = trajrep.linearise(problem, integ, p)
            return p - 1e-9 * gamma * trajrep.pseudo_inverse(lin, lin.errors)

        def rollout(p):
            qs = integ.rollout(problem, p)
            return p * (1.0 - 1e-9 * jnp.tanh(qs[-1, 0]))

        def looped(f):
            return jax.jit(lambda p: jax.lax.fori_loop(0, loops, lambda i, x: f(x), p))

        fs = {"step": looped(step), "rollout": looped(rollout)}
        for f in fs.values():
            jax.block_until_ready(f(problem.u0))
        times = {k: [] for k in fs}
        for _ in range(repeats):
            for k, f in fs.items():
                t0 = time.perf_counter()
                jax.block_until_ready(f(problem.u0))
                times[k].append((time.perf_counter() - t0) / loops)
        ratios = [s / r for s, r in zip(times["step"], times["rollout"], strict=True)]
        rows.append(
            dict(
                simulation=simulation,
                step_ms=1e3 * statistics.median(times["step"]),
                rollout_ms=1e3 * statistics.median(times["rollout"]),
                ratio=statistics.median(ratios),
                adjoint=integ.resolved_adjoint,
            )
        )
    print(json.dumps(rows))


# ----------------------------------------------------------------------- the parent


def _run(args: list[str], env: dict[str, str], pythonpath: pathlib.Path) -> dict | list:
    # The script by its path, from a neutral directory: `trajrep` then comes from
    # `pythonpath` (not from the current directory, as with `python -m`).
    env = {**os.environ, **env, "PYTHONPATH": str(pythonpath)}
    proc = subprocess.run(
        [sys.executable, str(pathlib.Path(__file__).resolve()), *args],
        capture_output=True, text=True, env=env, cwd=tempfile.gettempdir(), check=False,
    )  # fmt: skip
    if proc.returncode != 0:
        raise RuntimeError(f"child {args} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def first_call_rows(
    baseline: pathlib.Path | None, samples: int, repeats: int, rounds: int, methods: list[str]
):
    rows = []
    for simulation, method in CASES:
        if method not in methods:
            continue
        child = ["--child-first-call", str(simulation), method, "--samples", str(samples),
                 "--repeats", str(repeats)]  # fmt: skip
        runs: dict[str, list] = {
            "baseline": [], "library": [], "cold": [], "warm": [], "export": [], "stored": []
        }  # fmt: skip
        for _ in range(rounds):
            with tempfile.TemporaryDirectory() as cache:
                env = {"TRAJREP_CACHE_DIR": cache}
                if baseline is not None:
                    runs["baseline"].append(_run([*child, "--no-setup"], {}, baseline))
                runs["library"].append(_run([*child, "--no-setup"], {}, ROOT))
                runs["cold"].append(_run(child, env, ROOT))
                runs["warm"].append(_run(child, env, ROOT))
                runs["export"].append(_run([*child, "--stored"], env, ROOT))
                runs["stored"].append(_run([*child, "--stored"], env, ROOT))
        for config, results in runs.items():
            if not results:
                continue
            row = dict(simulation=simulation, method=method, config=config, samples=samples)
            for key in results[0]:
                values = [r[key] for r in results]
                row[key] = statistics.median(values) if isinstance(values[0], float) else values[0]
            rows.append(row)
            print(_fmt_first(row), flush=True)
    return rows


def _fmt_first(r: dict) -> str:
    return (
        f"  sim {r['simulation']} {r['method']:<17} {r['config']:<8}"
        f" first {r['first_call_s']:6.2f} s"
        f" = trace {r['trace_s']:5.2f} + lower {r['lower_s']:5.2f} + XLA {r['compile_s']:5.2f}"
        f" (cache load {r['cache_load_s']:4.2f}) + rest; solve {r['solve_s']:6.3f} s;"
        f" import {r['import_s']:4.2f} s; {r['status']} {r['error_final']:.4g}"
    )


def step_ratio_rows(samples: int, loops: int, repeats: int):
    from trajrep._app import SMALL_LOOP_FLAG

    rows = []
    for setup, flags in (("applications", SMALL_LOOP_FLAG), ("library default", "")):
        child = ["--child-step-ratio", "--samples", str(samples), "--loops", str(loops),
                 "--repeats", str(repeats)]  # fmt: skip
        for r in _run(child, {"XLA_FLAGS": flags}, ROOT):
            r.update(setup=setup, xla_flags=flags, samples=samples)
            rows.append(r)
            print(
                f"  {setup:<16} sim {r['simulation']}: θ-step {r['step_ms']:.3f} ms, rollout "
                f"{r['rollout_ms']:.3f} ms, ratio {r['ratio']:.2f} (adjoint {r['adjoint']})",
                flush=True,
            )
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", type=pathlib.Path, default=None,
                    help="a checkout of trajrep to compare with (its root directory)")  # fmt: skip
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--loops", type=int, default=50)
    ap.add_argument("--skip-first-call", action="store_true")
    ap.add_argument("--methods", nargs="+", default=["flow", "gauss-newton", "multiple-shooting"])
    ap.add_argument("--json", type=pathlib.Path, default=None)
    ap.add_argument("--child-first-call", nargs=2, metavar=("SIM", "METHOD"))
    ap.add_argument("--child-step-ratio", action="store_true")
    ap.add_argument("--no-setup", action="store_true")
    ap.add_argument("--stored", action="store_true")
    args = ap.parse_args(argv)
    if args.child_first_call:
        sim, method = args.child_first_call
        _child_first_call(
            int(sim), method, args.samples, args.repeats, not args.no_setup, args.stored
        )
        return 0
    if args.child_step_ratio:
        _child_step_ratio(args.samples, args.loops, max(args.repeats, 7))
        return 0
    out: dict = {}
    if not args.skip_first_call:
        print(f"(1) time to first result, N = {args.samples}, medians of {args.rounds} processes")
        out["first_call"] = first_call_rows(
            args.baseline, args.samples, args.repeats, args.rounds, args.methods
        )
    print(f"(2) one θ-step / one rollout, N = {args.samples}, {args.loops} per compiled loop")
    out["step_ratio"] = step_ratio_rows(args.samples, args.loops, args.repeats)
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
