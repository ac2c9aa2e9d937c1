"""Benchmark: well-posed (regularised) tracking solved to its optimum (issue 5).

``python -m benchmarks.regularised [--samples N] [--json FILE]``

For Simulation 1 with ρ = 1e-4 and 1e-2 and Simulation 3 with ρ = 1e-2 (the
control penalty (ρ/2)||u||² in the sampled control's L2 norm), the same
discrete problem is solved by trajrep's Levenberg–Marquardt, optax L-BFGS on
trajrep's gradient, the paper's θ-flow, and CasADi + IPOPT (multiple shooting,
same RK4 on the same grid, same trapezoid cost). Each row reports the
objective, its tracking part, the tracking part certified by an accurate
adaptive re-integration (:func:`trajrep.certify`), the time of a compiled
call (median of ``--repeats``), max |u|, and the gap to IPOPT's objective.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import equinox as eqx
import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import trajrep  # noqa: E402

from . import casadi_peer  # noqa: E402

CASES = [(1, 1e-4), (1, 1e-2), (3, 1e-2)]


def _timed(fn, repeats):
    sol = jax.block_until_ready(fn())  # compile + first run
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        sol = jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return sol, statistics.median(times)


def run_case(k: int, rho: float, samples: int, repeats: int) -> list[dict]:
    sim = trajrep.paper.simulation(k, samples)
    problem = eqx.tree_at(lambda p: p.task.control_penalty, sim.problem, rho)
    sim = trajrep.paper.Simulation(k, sim.title, problem, sim.gamma)
    solvers = {
        "multiple-shoot": trajrep.MultipleShooting(max_steps=300),
        "ms-exact": trajrep.MultipleShooting(hessian="exact", max_steps=300),
        "ms-gauss-newton": trajrep.MultipleShooting(hessian="gauss-newton", max_steps=300),
        "lm": trajrep.LevenbergMarquardt(max_steps=300),
        "lm-cg": trajrep.LevenbergMarquardt(max_steps=300, linear_solver="cg"),  # session 1's
        "lbfgs": trajrep.OptaxMinimiser(max_steps=5000),
        "theta-flow": sim.solver(),
    }
    rows = []
    for name, solver in solvers.items():
        t0 = time.perf_counter()
        sol, run_s = _timed(lambda s=solver: trajrep.solve(problem, s), repeats)
        first = time.perf_counter() - t0 - run_s * repeats
        cert = trajrep.certify(problem, sol.control)
        rows.append(
            dict(
                simulation=k,
                rho=rho,
                samples=samples,
                method=name,
                status=sol.status_name,
                objective=float(sol.error_final[0]),
                tracking=float(sol.tracking_error_final[0]),
                certified=float(cert.error_certified[0]),
                certificate_ok=bool(cert.ok),
                time_s=run_s,
                compile_s=max(first - run_s, 0.0),
                steps=int(sol.num_steps),
                max_control=float(np.max(np.abs(np.asarray(sol.controls)))),
            )
        )
    if casadi_peer.available():
        res = casadi_peer.ipopt(
            sim, target=0.0, accurate_error=lambda pr, p: float("nan"), rho=rho, max_iter=500
        )
        cert = trajrep.certify(problem, jax.numpy.asarray(res["control"]))
        rows.append(
            dict(
                simulation=k,
                rho=rho,
                samples=samples,
                method="casadi-ipopt",
                status=res["status"],
                objective=res["objective"],
                tracking=res["tracking"],
                certified=float(cert.error_certified[0]),
                certificate_ok=bool(cert.ok),
                time_s=res["time_s"],
                compile_s=res["compile_s"],
                steps=res["iterations"],
                max_control=float(np.max(np.abs(res["control"]))),
            )
        )
        ref = rows[-1]
        for row in rows:
            row["objective_gap_to_ipopt"] = row["objective"] / ref["objective"] - 1.0
            row["speedup_vs_ipopt"] = ref["time_s"] / row["time_s"]
    else:
        print("casadi not installed: IPOPT skipped (pip install -e .[bench])")
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.regularised")
    parser.add_argument("--samples", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    rows = []
    for k, rho in CASES:
        rows += run_case(k, rho, args.samples, args.repeats)
    head = (
        "sim  rho     method          status     objective    tracking     certified    "
        "time s   max|u|   gap/IPOPT  speedup"
    )
    print(head)
    for r in rows:
        print(
            f"{r['simulation']:<4} {r['rho']:<7.0e} {r['method']:<15} {r['status']:<10} "
            f"{r['objective']:<12.6e} {r['tracking']:<12.6e} {r['certified']:<12.6e} "
            f"{r['time_s']:<8.3f} {r['max_control']:<8.3f} "
            f"{r.get('objective_gap_to_ipopt', float('nan')):<+10.1e} "
            f"{r.get('speedup_vs_ipopt', float('nan')):.1f}"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
