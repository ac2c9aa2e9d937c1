"""Benchmark: batched solves and multistart (issue 6).

1. A batch of ``B`` (default 64) Simulation-3 solves by :func:`trajrep.solve_batch`
   against ``B`` single :func:`trajrep.solve` calls, as time per problem (medians
   over ``--repeats`` runs, compile time reported apart). The problems differ in
   ``u0``: the paper's ``(π/5, π/5)`` plus small seeded Fourier perturbations.
2. Multistart with ``K`` (default 16) starts on Simulation 1 against the paper's
   ``u0`` alone: the final ``e_T`` of both.

The batch is timed as one ``jax.vmap`` (``solve_batch``, the GPU layout), as
a compiled loop of single solves (``solve_batch(..., chunk_size=1)``) and as a
loop over vmapped chunks of 8 (``chunk_size=8``, cache-sized on a CPU); with
several devices (e.g. ``XLA_FLAGS=--xla_force_host_platform_device_count=2`` on a
CPU) also by ``solve_sharded``.

Prints a table and writes JSON (``--json``). Run on a quiet machine for numbers
worth quoting, e.g.::

    python trajrep_batch_bench.py --num-steps 250 --json batch_bench.json
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import trajrep  # noqa: E402
from trajrep import _batch  # noqa: E402


def _timed(fn):
    t = time.perf_counter()
    out = jax.block_until_ready(fn())
    return out, time.perf_counter() - t


def bench_batch(num_steps: int, batch: int, repeats: int, seed: int) -> dict:
    sim = trajrep.paper.simulation(3, num_steps=num_steps)
    problem, solver = sim.problem, sim.solver()
    scale = 0.05 * float(_batch.control_rms(problem, problem.u0))
    delta = _batch.fourier_perturbations(problem, jax.random.key(seed), batch, scale)
    u0 = problem.u0 + delta

    def singles():
        return [trajrep.solve(problem, solver, u0=u0[i]) for i in range(batch)]

    def batched():
        return _batch.solve_batch(problem, solver, u0=u0)

    def looped():
        return _batch.solve_batch(problem, solver, u0=u0, chunk_size=1)

    def chunked():
        return _batch.solve_batch(problem, solver, u0=u0, chunk_size=8)

    _, compile_single = _timed(lambda: trajrep.solve(problem, solver, u0=u0[0]))
    _, compile_batch = _timed(batched)
    _, compile_loop = _timed(looped)
    _, compile_chunk = _timed(chunked)
    t_single, t_batch, t_loop, t_chunk = [], [], [], []
    for _ in range(repeats):
        one, t = _timed(singles)
        t_single.append(t / batch)
        sols, t = _timed(batched)
        t_batch.append(t / batch)
        _, t = _timed(looped)
        t_loop.append(t / batch)
        _, t = _timed(chunked)
        t_chunk.append(t / batch)
    e_one = np.array([float(s.error_final.sum()) for s in one])
    e_batch = np.asarray(sols.error_final.sum(-1))
    res = {
        "simulation": 3,
        "num_steps": num_steps,
        "batch": batch,
        "repeats": repeats,
        "single_per_problem_s": statistics.median(t_single),
        "batch_per_problem_s": statistics.median(t_batch),
        "loop_per_problem_s": statistics.median(t_loop),
        "chunk8_per_problem_s": statistics.median(t_chunk),
        "single_runs_s": t_single,
        "batch_runs_s": t_batch,
        "loop_runs_s": t_loop,
        "first_call_single_s": compile_single,
        "first_call_batch_s": compile_batch,
        "first_call_loop_s": compile_loop,
        "first_call_chunk8_s": compile_chunk,
        "statuses_equal": bool(
            np.array_equal(np.asarray(sols.status), np.array([int(s.status) for s in one]))
        ),
        "max_rel_diff_error_final": float(np.max(np.abs(e_batch - e_one) / np.abs(e_one))),
        "mean_theta_steps": float(np.mean(np.asarray(sols.num_steps))),
        "max_theta_steps": int(np.max(np.asarray(sols.num_steps))),
    }
    res["ratio_batch_over_single"] = res["batch_per_problem_s"] / res["single_per_problem_s"]
    if jax.device_count() > 1:
        _, res["first_call_sharded_s"] = _timed(lambda: _batch.solve_sharded(problem, solver, u0))
        runs = [
            _timed(lambda: _batch.solve_sharded(problem, solver, u0))[1] for _ in range(repeats)
        ]
        res["sharded_per_problem_s"] = statistics.median(runs) / batch
        res["sharded_devices"] = jax.device_count()
    return res


def bench_multistart(num_steps: int, starts: int, seed: int) -> dict:
    sim = trajrep.paper.simulation(1, num_steps=num_steps)
    problem, solver = sim.problem, sim.solver()
    single, t_single = _timed(lambda: trajrep.solve(problem, solver))
    (best, sols), t_multi = _timed(
        lambda: _batch.multistart(problem, solver, num_starts=starts, seed=seed)
    )
    return {
        "simulation": 1,
        "num_steps": num_steps,
        "num_starts": starts,
        "seed": seed,
        "paper_u0_error_final": float(single.error_final.sum()),
        "paper_u0_status": single.status_name,
        "multistart_error_final": float(best.error_final.sum()),
        "multistart_status": best.status_name,
        "best_start": int(_batch.best_index(sols)),
        "all_error_final": np.asarray(sols.error_final.sum(-1)).tolist(),
        "all_status": np.asarray(sols.status).tolist(),
        "first_call_single_s": t_single,
        "first_call_multistart_s": t_multi,
    }


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-steps", type=int, default=250, help="grid intervals N")
    parser.add_argument("--batch", type=int, default=64, help="Simulation-3 batch size")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs (median)")
    parser.add_argument("--starts", type=int, default=16, help="multistart K")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--skip-multistart", action="store_true")
    parser.add_argument("--json", default="batch_bench.json", help="output file ('' for none)")
    args = parser.parse_args(argv)

    dev = jax.devices()[0]
    info = {
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "device": getattr(dev, "device_kind", str(dev)),
        "device_count": jax.device_count(),
        "machine": platform.machine(),
        "x64": bool(jnp.zeros(()).dtype == jnp.float64),
    }
    out = {"info": info, "batch": bench_batch(args.num_steps, args.batch, args.repeats, args.seed)}
    b = out["batch"]
    print(
        f"# trajrep batch benchmark on {info['backend']} ({info['device']} x{info['device_count']})"
    )
    print(f"Simulation 3, N={b['num_steps']}, B={b['batch']}, median of {b['repeats']} runs")
    print(f"{'mode':<28}{'per problem [ms]':>18}{'first call [s]':>16}")
    print(
        f"{'single solve x B':<28}{1e3 * b['single_per_problem_s']:>18.3f}"
        f"{b['first_call_single_s']:>16.2f}"
    )
    print(
        f"{'solve_batch':<28}{1e3 * b['batch_per_problem_s']:>18.3f}"
        f"{b['first_call_batch_s']:>16.2f}"
    )
    print(
        f"{'solve_batch(chunk_size=1)':<28}{1e3 * b['loop_per_problem_s']:>18.3f}"
        f"{b['first_call_loop_s']:>16.2f}"
    )
    print(
        f"{'solve_batch(chunk_size=8)':<28}{1e3 * b['chunk8_per_problem_s']:>18.3f}"
        f"{b['first_call_chunk8_s']:>16.2f}"
    )
    if "sharded_per_problem_s" in b:
        print(
            f"{'solve_sharded (' + str(b['sharded_devices']) + ' dev)':<28}"
            f"{1e3 * b['sharded_per_problem_s']:>18.3f}{b['first_call_sharded_s']:>16.2f}"
        )
    print(
        f"batch / single = {b['ratio_batch_over_single']:.3f}  (target <= 0.2);"
        f" statuses equal: {b['statuses_equal']};"
        f" max rel. diff of e_T: {b['max_rel_diff_error_final']:.1e};"
        f" θ steps mean {b['mean_theta_steps']:.1f}, max {b['max_theta_steps']}"
    )
    if not args.skip_multistart:
        out["multistart"] = m = bench_multistart(args.num_steps, args.starts, args.seed)
        print(
            f"\nSimulation 1, N={m['num_steps']}, multistart K={m['num_starts']}, seed={m['seed']}"
        )
        print(f"{'start':<28}{'final e_T':>18}{'status':>16}")
        print(f"{'paper u0':<28}{m['paper_u0_error_final']:>18.6g}{m['paper_u0_status']:>16}")
        print(
            f"{'multistart best (#' + str(m['best_start']) + ')':<28}"
            f"{m['multistart_error_final']:>18.6g}{m['multistart_status']:>16}"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
        print(f"\nwrote {args.json}")
    return out


if __name__ == "__main__":
    main()
