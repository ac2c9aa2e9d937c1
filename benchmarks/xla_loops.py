"""θ-step time with XLA:CPU's small-loop threshold raised, in a child process.

XLA:CPU compiles a ``while`` loop into one function only when its body
touches less than ~1 KB per iteration (``SmallWhileLoopHoistingPass``, the
backend option ``xla_cpu_small_while_loop_byte_threshold``, default 1024);
any bigger body runs op by op, one dispatched kernel per op and iteration.
trajrep's default adjoint keeps both of its scans under the threshold;
``jax.vjp`` through the RK4 scan (``RK4(adjoint="autodiff")``) does not.
The option can only be set for a whole process, through ``XLA_FLAGS`` before
JAX starts, so this module times the θ-step in a child process that has it:

    XLA_FLAGS=--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1000000

Each kind is timed in alternation with the SciPy baseline in the same process;
each row names ``loops_hoisted`` (loops compiled into one function, all loops
in the θ-step), ``xla_flags`` and ``ratio_baseline_to_this``. The parent benchmark
(``python -m benchmarks``) calls :func:`rows`; run alone it prints the rows
as JSON: ``python -m benchmarks.xla_loops --samples 1000``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

FLAG = "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1000000"
KINDS = ["RK4", "RK4-autodiff", "RK4-checkpoint"]


def _measure(samples: int, systems: list[str], repeats: int, rtol: float, atol: float):
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    from . import scipy_baseline, steps
    from ._timing import time_interleaved

    kinds = steps.integrator_kinds()
    out = []
    for system in systems:
        problem, gamma, p, args = steps.baseline_case(system, samples)

        def baseline(*a):
            return scipy_baseline.paper_step(*a, rtol=rtol, atol=atol)

        J_ref = None
        for name in KINDS:
            step = steps.theta_step(problem, kinds[name], gamma)
            t = time_interleaved(step, (problem.u0,), baseline, args, repeats=repeats)
            _, J, _ = jax.jit(lambda p_, i=kinds[name]: i.errors_and_jacobian(problem, p_))(p)
            J_ref = J if J_ref is None else J_ref
            row = dict(kind="step-xla", system=system, task="K1", method=name)
            row.update(samples=samples, batch=1, xla_flags=os.environ.get("XLA_FLAGS", ""))
            row.update(t["jax"])
            row.update(baseline_median_s=t["python"]["median_s"])
            row.update(ratio_baseline_to_this=t["ratio"]["median_s"], ratio_iqr=t["ratio"]["iqr_s"])
            row["jacobian_rel_diff"] = float(np.max(np.abs(J - J_ref)) / np.max(np.abs(J_ref)))
            out.append(row)
    return out


def rows(
    samples: int, systems: list[str], repeats: int, rtol: float, atol: float, log=print
) -> list[dict]:
    """Run :func:`_measure` in a child process with :data:`FLAG` and return its rows.

    Each kind is timed in alternation with the SciPy baseline (rtol, atol) in that
    process: ``ratio_baseline_to_this`` is the median of the paired ratios.
    """
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + FLAG).strip()
    cmd = [sys.executable, "-m", "benchmarks.xla_loops", "--samples", str(samples)]
    cmd += ["--repeats", str(repeats), "--systems", *systems]
    cmd += ["--baseline-rtol", str(rtol), "--baseline-atol", str(atol)]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        log(f"  child process failed:\n{done.stderr[-2000:]}")
        return []
    new = json.loads(done.stdout.strip().splitlines()[-1])
    for r in new:
        h, total = r["loops_hoisted"]
        log(
            f"  {r['system']:<9} K1 {r['method']:<15} N={r['samples']:<5} "
            f"{r['median_s'] * 1e3:9.3f} ms  loops in one function {h}/{total}  "
            f"scipy-baseline {r['baseline_median_s'] * 1e3:.1f} ms / this = "
            f"{r['ratio_baseline_to_this']:.1f}x"
        )
    return new


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.xla_loops", description=__doc__)
    parser.add_argument("--samples", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--systems", nargs="+", default=["rrbar", "unicycle"])
    parser.add_argument("--baseline-rtol", type=float, default=1e-6)
    parser.add_argument("--baseline-atol", type=float, default=1e-9)
    args = parser.parse_args(argv)
    if FLAG not in os.environ.get("XLA_FLAGS", ""):
        print(f"set XLA_FLAGS={FLAG} first (or run `python -m benchmarks`)", file=sys.stderr)
        return 2
    tol = (args.baseline_rtol, args.baseline_atol)
    print(json.dumps(_measure(args.samples, args.systems, args.repeats, *tol)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
