"""The cost of one gradient through a solve against the cost of the solve itself.

``python -m benchmarks.grad [--samples N ...] [--repeats R] [--theta θ] [--json FILE]``

The scalar is the final tracking error of the paper's Simulation 1; the
gradient is taken with respect to three kinds of parameter at once (the RR̄
link length ``l1``, ``q0`` and the desired line's length), so one reverse pass
serves them all. Two routes:

* ``implicit``: :func:`trajrep.implicit_solve` on Simulation 1 with the
  control penalty ``ρ = 1e-2`` (a well-posed objective), forward by
  Levenberg-Marquardt or by optax L-BFGS; the backward pass is one CG solve
  on Hessian-vector products. ``solve`` times ``trajrep.solve`` with the same
  solver; ``grad`` times ``jax.value_and_grad`` (forward solve included).
* ``flow``: the paper's θ-flow (ρ = 0, γ = 3) stopped at a fixed θ
  (``ThetaFlow(theta_max=θ, stop_rules=False)``), differentiated by diffrax's
  adjoint through the θ integration.

Times are medians over repeats of the jitted call, compile time apart
(``benchmarks._timing.time_jax``).
"""

from __future__ import annotations

import argparse
import json
import time

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import trajrep  # noqa: E402

from ._timing import time_jax  # noqa: E402

try:  # the lead exports it; the module path works either way
    from trajrep import implicit_solve
except ImportError:  # pragma: no cover
    from trajrep._implicit import implicit_solve

RHO = 1e-2


def _params():
    f64 = jnp.float64
    return (jnp.asarray(0.5, f64), jnp.zeros(4, f64), jnp.asarray(1.0, f64))


def _with(problem, params):
    l1, q0, length = params
    return eqx.tree_at(
        lambda pr: (pr.system.l1, pr.q0, pr.task.desired.length), problem, (l1, q0, length)
    )


def _row(route, method, n, solve_fn, grad_fn, repeats):
    params = _params()
    solve_t = time_jax(solve_fn, params, repeats=repeats)
    grad_t = time_jax(grad_fn, params, repeats=repeats)
    (_, status), grads = jax.jit(grad_fn)(params)
    ratio = grad_t["median_s"] / solve_t["median_s"]
    row = dict(
        kind="grad",
        route=route,
        method=method,
        samples=n,
        solve_s=solve_t["median_s"],
        solve_iqr_s=solve_t["iqr_s"],
        grad_s=grad_t["median_s"],
        grad_iqr_s=grad_t["iqr_s"],
        ratio=ratio,
        solve_compile_s=solve_t["compile_s"],
        grad_compile_s=grad_t["compile_s"],
        repeats=repeats,
        status=trajrep.Status(int(status)).name.lower(),
        grad_l1=float(grads[0]),
    )
    print(
        f"  {route:<9} {method:<22} N={n:<5} solve {1e3 * row['solve_s']:9.2f} ms   "
        f"grad {1e3 * row['grad_s']:9.2f} ms   grad/solve {ratio:5.2f}   "
        f"(compile {row['solve_compile_s']:.0f} s + {row['grad_compile_s']:.0f} s, "
        f"{row['status']})"
    )
    return row


def implicit_rows(n: int, repeats: int) -> list[dict]:
    sim = trajrep.paper.simulation(1, num_steps=n)
    problem = eqx.tree_at(lambda pr: pr.task.control_penalty, sim.problem, RHO)
    rows = []
    solvers = {
        "LevenbergMarquardt": trajrep.LevenbergMarquardt(),
        "OptaxMinimiser(lbfgs)": trajrep.OptaxMinimiser(max_steps=2000),
    }
    for name, solver in solvers.items():

        def solve_fn(params, solver=solver):
            sol = trajrep.solve(_with(problem, params), solver)
            return sol.tracking_error_final[0], sol.status

        def value(params, solver=solver):
            sol = implicit_solve(_with(problem, params), solver)
            return sol.tracking_error_final[0], sol.status

        grad_fn = jax.value_and_grad(value, has_aux=True)
        rows.append(_row("implicit", name, n, solve_fn, grad_fn, repeats))
    return rows


def flow_rows(n: int, repeats: int, theta: float) -> list[dict]:
    sim = trajrep.paper.simulation(1, num_steps=n)
    solver = sim.solver(theta_max=theta, stop_rules=False)

    def value(params):
        sol = trajrep.solve(_with(sim.problem, params), solver)
        return sol.tracking_error_final[0], sol.status

    grad_fn = jax.value_and_grad(value, has_aux=True)
    return [_row("flow", f"ThetaFlow(θ={theta:g})", n, value, grad_fn, repeats)]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.grad", description=__doc__)
    parser.add_argument("--samples", type=int, nargs="+", default=[200, 1000], help="N values")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--theta", type=float, default=1.0, help="θ of the fixed-θ flow")
    parser.add_argument("--skip", nargs="*", default=[], choices=["implicit", "flow"])
    parser.add_argument("--json", metavar="FILE", help="write the rows as JSON")
    args = parser.parse_args(argv)
    started = time.perf_counter()
    dev = jax.devices()[0]
    print(
        "one gradient of the final tracking error (w.r.t. l1, q0, line length) vs one solve, "
        f"Simulation 1, on {dev.platform} (median of {args.repeats})"
    )
    rows: list[dict] = []
    for n in args.samples:
        if "implicit" not in args.skip:
            rows += implicit_rows(n, args.repeats)
        if "flow" not in args.skip:
            rows += flow_rows(n, args.repeats, args.theta)
    elapsed = time.perf_counter() - started
    print(f"total wall time {elapsed:.1f} s")
    if args.json:
        info = dict(device=f"{dev.platform}:{getattr(dev, 'device_kind', '')}", jax=jax.__version__)
        with open(args.json, "w") as fh:
            json.dump({"machine": info, "wall_s": elapsed, "rows": rows}, fh, indent=1)
        print(f"wrote {args.json}")
    return 0 if np.all([r["status"] != "diverged" for r in rows]) else 1


if __name__ == "__main__":
    raise SystemExit(main())
