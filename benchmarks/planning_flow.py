"""The ECSA route: the paper's θ-flow on the extended problem of a constrained problem.

``python -m benchmarks.planning_flow [--json FILE]``

For parallel park (N = 50, 100) and three obstacles (N = 100), :func:`trajrep.extend_problem`
turns the goal and the state constraints into components of a vector task map (the goal's
squared residual, the violation integrals) and the control bounds into a change of variables;
:class:`trajrep.ThetaFlow` drives every component to zero along the decay law (11). The table
reports how the flow ended, the largest constraint violation of the original problem at the
result (grid nodes, the terminal pose included), the original objective at the result against
the optimum (:class:`trajrep.InteriorPoint` from the problem's own start), and how closely the
extended error followed the law ``e(θ) = e(0) e^{-γθ}``: the largest ``|log(e / law)|`` of the
sum and of each component that starts positive, over the saved θ-steps up to the point where
the sum fell below ``1e-12`` of its start.

Flow options (``FLOW``): the law and step-rate stop rules off (``law_tolerance=30``,
``saturation=1e-6``): components that start at zero (a constraint not yet violated) have no
gradient, may turn on along the flow and fall to exactly zero in finite θ, so the *sum* does
not follow one exponential; the grid check off (the extended task is the discrete problem);
the target ``sum(e) <= 1e-14``, a goal residual and node violations of about 1e-7.

Starts: parallel park from its own (ALTRO's ``u = (0.1, 0.1)``). Three obstacles from
``u = (1, 0)`` (straight along the x axis): from its own start (the car creeps along the
diagonal, straight at the circles' centres) the flow stalls at the first circle, where the goal
components and the violation pull in opposite directions and the extended Jacobian loses rank
(the flow ends saturated at θ ≈ 0.37 with the goal 2.5 m away): the ECSA singularity, which the
flow cannot leave by itself.

This is an application: it sets up the process as the ``trajrep`` CLI does.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

FLOW = dict(
    gamma=1.0,
    target_rtol=1e-15,
    target_atol=1e-14,
    law_tolerance=30.0,
    saturation=1e-6,
    grid_tolerance=None,
)
CASES = [
    ("parallel_park", 50, None),
    ("parallel_park", 100, None),
    ("three_obstacles", 100, (1.0, 0.0)),
]


def law_deviation(theta, e, gamma, floor=1e-12):
    """``max |log(e / (e(0) exp(-γθ)))|`` of the sum and of each positive component, over
    the points where the sum is above ``floor`` times its start."""
    s = e.sum(axis=1)
    keep = s > floor * s[0]
    law = np.exp(-gamma * theta[keep])
    out = {"sum": float(np.max(np.abs(np.log(s[keep] / (s[0] * law)))))}
    for i in range(e.shape[1]):
        if e[0, i] > 0:
            with np.errstate(divide="ignore"):
                r = np.log(e[keep, i] / (e[0, i] * law))
            finite = np.isfinite(r)
            out[f"component {i}"] = float(np.max(np.abs(r[finite]))) if finite.any() else None
    return out


def run(name: str, num_steps: int, start) -> dict:
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    import trajrep

    problem = trajrep.planning.problem(name, num_steps)
    if start is not None:
        problem = eqx.tree_at(
            lambda p: p.u0, problem, jnp.tile(jnp.asarray(start, float), (num_steps + 1, 1))
        )
    ext = trajrep.extend_problem(problem)
    flow = trajrep.ThetaFlow(**FLOW)
    sol = jax.block_until_ready(trajrep.solve(ext, flow))
    t0 = time.perf_counter()
    sol = jax.block_until_ready(trajrep.solve(ext, flow))
    flow_s = time.perf_counter() - t0
    e, X = trajrep.RK4().errors(problem, sol.controls)
    viol = {
        k: float(v)
        for k, v in problem.constraints.violations(X, sol.controls, problem.grid.ts).items()
    }
    opt = trajrep.solve(trajrep.planning.problem(name, num_steps), trajrep.InteriorPoint())
    theta, hist = sol.history()
    return dict(
        problem=name,
        num_steps=num_steps,
        start="own" if start is None else list(start),
        status=sol.status_name,
        reason=sol.reason_name,
        theta=float(sol.progress_final),
        steps=int(sol.num_steps),
        rejected=int(sol.num_rejected),
        max_violation=max(viol.values()),
        violations=viol,
        objective=float(e[0]),
        optimum=float(opt.error_final[0]),
        optimum_status=opt.status_name,
        law=law_deviation(theta, hist, FLOW["gamma"]),
        time_s=flow_s,
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", metavar="FILE", help="write the results")
    args = parser.parse_args(argv)
    import trajrep

    trajrep.setup_application()
    head = (
        f"{'problem':<16} {'N':>4} {'start':>9} {'status':<18} {'theta':>6} {'steps':>5} "
        f"{'max viol':>8} {'objective':>10} {'optimum':>10} {'law sum':>7} {'law comps':>9} "
        f"{'time s':>6}"
    )
    print(head)
    print("-" * len(head))
    rows = []
    for name, N, start in CASES:
        r = run(name, N, start)
        comps = [v for k, v in r["law"].items() if k != "sum" and v is not None]
        print(
            f"{name:<16} {N:>4} {str(r['start']):>9} {r['status'] + ' [' + r['reason'] + ']':<18} "
            f"{r['theta']:>6.2f} {r['steps']:>5} {r['max_violation']:>8.1e} "
            f"{r['objective']:>10.6g} {r['optimum']:>10.6g} {r['law']['sum']:>7.2f} "
            f"{max(comps):>9.2f} {r['time_s']:>6.3f}",
            flush=True,
        )
        rows.append(r)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0 if all(r["max_violation"] <= 1e-6 for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
