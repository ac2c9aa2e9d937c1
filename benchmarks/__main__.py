"""``python -m benchmarks [--quick] [--json FILE] [--plot FILE]``.

Prints (a) the θ-step time of every trajrep integrator kind against N, and
per problem under ``jax.vmap``; (b) the paper-style SciPy baseline step and the
paper's reported 4 s, with the ratio to trajrep's default step at N = 1000 and
the baseline-vs-trajrep α check; (b') the θ-step at N = 1000 in a child process
with XLA:CPU's small-loop threshold raised (``benchmarks/xla_loops.py``), with
its ratio to the same baseline; (c) time to solution on the paper's three
simulations for the θ-flow, optax L-BFGS and CasADi + IPOPT.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

from . import casadi_peer, solution, steps, xla_loops  # noqa: E402

FULL = dict(
    samples=[250, 500, 1000, 2000, 4000],
    kinds=["RK4", "RK4-autodiff", "RK4-checkpoint", "Diffrax"],
    other_samples=[250, 500, 1000, 2000, 4000],
    tasks=["K1", "K2"],
    other_tasks=["K1", "K2"],
    batches=[1, 8, 64, 256],
    repeats=15,
    baseline_repeats=25,
    solution_samples=1000,
)
QUICK = dict(
    samples=[500, 1000, 2000],  # the default kind: enough for the slope from N = 500 up
    kinds=["RK4", "RK4-autodiff", "RK4-checkpoint", "Diffrax"],
    other_samples=[1000],  # the other kinds: N = 1000, K1 only
    tasks=["K1", "K2"],
    other_tasks=["K1"],
    batches=[1, 8, 64],
    repeats=7,
    baseline_repeats=15,
    solution_samples=1000,
)
SYSTEMS = ["rrbar", "unicycle"]
REF_N = 1000


def machine() -> dict:
    """What the numbers were measured on."""
    dev = jax.devices()[0]
    return dict(
        platform=platform.platform(),
        processor=platform.processor() or platform.machine(),
        cpu_count=os.cpu_count(),
        python=sys.version.split()[0],
        jax=jax.__version__,
        device=f"{dev.platform}:{getattr(dev, 'device_kind', '')}",
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer N, kinds and repeats")
    parser.add_argument("--json", metavar="FILE", help="write all rows as JSON")
    parser.add_argument("--plot", metavar="FILE", help="log-log plot of step time against N")
    parser.add_argument(
        "--skip", nargs="*", default=[], choices=["steps", "vmap", "baseline", "xla", "solution"]
    )
    parser.add_argument("--baseline-rtol", type=float, default=1e-6)
    parser.add_argument("--baseline-atol", type=float, default=1e-9)
    args = parser.parse_args(argv)
    cfg = QUICK if args.quick else FULL
    started = time.perf_counter()
    info = machine()
    print(f"trajrep benchmarks ({'quick' if args.quick else 'full'}) on {info}")
    rows: list[dict] = []

    default_rows: list[dict] = []
    if "steps" not in args.skip:
        print("\n(a) θ-step time: linearise + pseudo_inverse, jitted (median over repeats)")
        for kind in cfg["kinds"]:
            ns = cfg["samples"] if kind == "RK4" else cfg["other_samples"]
            tasks = cfg["tasks"] if kind == "RK4" else cfg["other_tasks"]
            new = steps.step_rows(ns, [kind], tasks, SYSTEMS, cfg["repeats"])
            rows += new
            if kind == "RK4":
                default_rows = new
        for system in SYSTEMS:
            for task in cfg["tasks"]:
                slope = steps.loglog_slope(rows, system, task, "RK4")
                if slope is not None:
                    print(
                        f"  log-log slope of RK4 step time, N >= 500, {system} {task}: {slope:.2f}"
                    )
                    rows.append(
                        dict(kind="slope", system=system, task=task, method="RK4", slope=slope)
                    )
    if "vmap" not in args.skip:
        print(f"\n(a') per-problem θ-step time under jax.vmap over u_0, RK4, N = {REF_N}")
        rows += steps.vmap_rows(cfg["batches"], REF_N, ["K1"], SYSTEMS, cfg["repeats"])
    if "baseline" not in args.skip:
        print(
            f"\n(b) paper-style step: SciPy RK45 (rtol {args.baseline_rtol:g}, atol "
            f"{args.baseline_atol:g}) + fundamental matrix (19), N = {REF_N}"
        )
        base = steps.baseline_rows(
            REF_N,
            SYSTEMS,
            cfg["baseline_repeats"],
            args.baseline_rtol,
            args.baseline_atol,
            default_rows,
        )
        rows += base
        for r in base:
            ratio = r.get("ratio_to_trajrep")
            if ratio is None:
                continue
            if r["method"] == "scipy-baseline":
                print(
                    f"  {r['system']:<9} {r['method']:<15} / trajrep RK4 step = {ratio:8.1f}x"
                    f"  (paired medians, timed in alternation; trajrep "
                    f"{r['trajrep_interleaved_median_s'] * 1e3:.3f} ms, ratio IQR "
                    f"{r['ratio_iqr']:.1f})"
                )
            else:
                print(f"  {r['system']:<9} {r['method']:<15} / trajrep RK4 step = {ratio:8.1f}x")
        for r in base:
            if "alpha_rel_diff" in r:
                print(
                    f"  α check {r['system']}: relative L2 difference baseline vs trajrep "
                    f"{r['alpha_rel_diff']:.2e} (interior), {r['alpha_rel_diff_ends']:.2e} "
                    "(end nodes, first order: lumped mass)"
                )
    if "xla" not in args.skip:
        print(
            f"\n(b') θ-step with XLA:CPU's small-loop threshold raised (child process, "
            f"XLA_FLAGS={xla_loops.FLAG}), K1, N = {REF_N}"
        )
        rows += xla_loops.rows(
            REF_N, SYSTEMS, cfg["baseline_repeats"], args.baseline_rtol, args.baseline_atol
        )
    if "solution" not in args.skip:
        n = cfg["solution_samples"]
        print(f"\n(c) time to solution, N = {n} (accurate error: RK4 on a 32x finer grid)")
        if not casadi_peer.available():
            print("  " + casadi_peer.INSTALL_HINT)
        rows += solution.solution_rows([1, 2, 3], n)

    elapsed = time.perf_counter() - started
    print(f"\ntotal wall time {elapsed:.1f} s")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"machine": info, "wall_s": elapsed, "rows": rows}, fh, indent=1)
        print(f"wrote {args.json}")
    if args.plot:
        from ._plot import plot_steps

        plot_steps(rows, args.plot)
        print(f"wrote {args.plot}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
