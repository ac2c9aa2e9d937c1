"""Constrained planning: trajrep's interior point against CasADi + IPOPT, side by side.

``python -m benchmarks.planning [--rounds R] [--json FILE] [--only NAME ...]``

For every problem of :func:`benchmarks.planning_ipopt.problems` (parallel park N = 50 and
100, three obstacles, the bounded Simulation 3, car escape, the trailer dock), the same
discretisation, cost, constraints and initial guess on both sides (``trajrep.planning``
builds trajrep's problem, ``benchmarks.planning_problems`` the reference's, from the same
numbers). Each round solves
once with each (trajrep compiled beforehand; IPOPT's NLP built beforehand); the table
reports the median time of each and the median of the per-round ratios.

Both solutions are judged by the same NumPy code: the objective (:func:`objective`), the
constraint violations on the grid (:func:`violations`, trajrep's states are the rollout of
its control) and the accurate re-integration (:func:`certify`).

This is an application: it sets up the process as the ``trajrep`` CLI does (float64, XLA's
small-loop threshold unless ``XLA_FLAGS`` is set, the compilation cache unless
``TRAJREP_NO_CACHE`` is set).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from .planning_ipopt import _build, certify, problems
from .planning_problems import PlanningProblem, objective, rollout, violations


def trajrep_problem(ref: PlanningProblem):
    import trajrep

    name = "simulation3" if ref.name.startswith("simulation3") else ref.name
    return trajrep.planning.problem(name, ref.num_steps)


def _ipopt_once(solver, bounds, x0, unpack):
    t0 = time.perf_counter()
    out = solver(x0=x0, **bounds)
    dt = time.perf_counter() - t0
    X, U = unpack(out["x"])
    stats = solver.stats()
    return dt, X, U, int(stats.get("iter_count", -1)), str(stats.get("return_status", ""))


def run(ref: PlanningProblem, rounds: int) -> dict:
    import jax

    import trajrep

    problem = trajrep_problem(ref)
    solver = trajrep.InteriorPoint()
    t0 = time.perf_counter()
    sol = jax.block_until_ready(trajrep.solve(problem, solver))
    first_s = time.perf_counter() - t0
    nlp = _build(ref, {})
    t_tr, t_ip, ratios = [], [], []
    for _ in range(rounds):
        t0 = time.perf_counter()
        sol = jax.block_until_ready(trajrep.solve(problem, solver))
        t_tr.append(time.perf_counter() - t0)
        dt, X_ip, U_ip, it_ip, status_ip = _ipopt_once(*nlp)
        t_ip.append(dt)
        ratios.append(t_ip[-1] / t_tr[-1])
    U_tr = np.asarray(sol.controls)
    X_tr = rollout(ref, U_tr)
    res = {}
    for who, X, U in (("trajrep", X_tr, U_tr), ("ipopt", X_ip, U_ip)):
        viol = violations(ref, X, U)
        res[who] = dict(
            objective=objective(ref, X, U),
            max_violation=max(viol.values()),
            violations=viol,
            certificate=certify(ref, U, X),
        )
    res["trajrep"].update(
        iterations=int(sol.num_steps + sol.num_rejected),
        status=sol.status_name,
        message=sol.message,
        time_s=float(np.median(t_tr)),
        first_call_s=first_s,
    )
    res["ipopt"].update(iterations=it_ip, status=status_ip, time_s=float(np.median(t_ip)))
    res["speedup"] = float(np.median(ratios))
    a, b = res["trajrep"]["objective"], res["ipopt"]["objective"]
    res["objective_rel_diff"] = abs(a - b) / abs(b)
    res["problem"], res["num_steps"] = ref.name, ref.num_steps
    return res


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=7, help="paired solves per problem")
    parser.add_argument("--json", metavar="FILE", help="write the results")
    parser.add_argument("--only", nargs="*", help="problem names to run (default: all)")
    args = parser.parse_args(argv)
    import jax

    import trajrep

    trajrep.setup_application()
    print(f"jax {jax.__version__}, {jax.devices()[0].device_kind}; {args.rounds} paired rounds")
    head = (
        f"{'problem':<16} {'N':>5} {'objective trajrep':>18} {'rel diff':>8} "
        f"{'viol tr':>8} {'viol ip':>8} {'cert tr':>8} {'cert ip':>8} {'it tr':>5} {'it ip':>5} "
        f"{'trajrep s':>9} {'ipopt s':>8} {'ipopt/tr':>8}  status"
    )
    print(head)
    print("-" * len(head))
    rows = []
    for ref in problems():
        if args.only and ref.name not in args.only:
            continue
        r = run(ref, args.rounds)
        tr, ip = r["trajrep"], r["ipopt"]
        print(
            f"{ref.name:<16} {ref.num_steps:>5} {tr['objective']:>18.12g} "
            f"{r['objective_rel_diff']:>8.1e} {tr['max_violation']:>8.1e} "
            f"{ip['max_violation']:>8.1e} {tr['certificate']['max_violation']:>8.1e} "
            f"{ip['certificate']['max_violation']:>8.1e} {tr['iterations']:>5} "
            f"{ip['iterations']:>5} {tr['time_s']:>9.4f} {ip['time_s']:>8.4f} "
            f"{r['speedup']:>7.1f}x  {tr['status']} / {ip['status']}",
            flush=True,
        )
        rows.append(r)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1, default=float)
    return 0 if all(r["trajrep"]["status"] == "converged" for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
