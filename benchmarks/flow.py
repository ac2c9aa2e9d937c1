"""Benchmark: the θ-flow to its end, linearly implicit against the paper's explicit integrator.

``python -m benchmarks.flow [--samples N] [--repeats R] [--json FILE]``

(1) The paper's three simulations with the default θ integrator
(``trajrep.RosenbrockW``, ROS34PW2) and the paper's explicit adaptive Tsit5, side
by side in one process: status and stop rule, e_T at the end, θ at the end, how far
the decay law (11) held (lag below 0.1 in log units), accepted and rejected
θ-steps, rollout + adjoint evaluations, the certified gap (:func:`trajrep.certify`)
and the time of a compiled call. (2) The four computation classes on Simulation 2.
(3) A kinematic car with steering, written as a user would: an admissible lane
change and a figure-eight from a straight-line start, against Gauss-Newton.
Times are medians of ``--repeats`` compiled calls.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import trajrep  # noqa: E402

WHEELBASE = 0.5


def car() -> trajrep.FunctionSystem:
    """A kinematic car (x, y, heading, steering angle), controls speed and steering rate."""
    return trajrep.FunctionSystem(
        drift=lambda q: jnp.zeros(4),
        control_matrix=lambda q: jnp.array(
            [
                [jnp.cos(q[2]), 0.0],
                [jnp.sin(q[2]), 0.0],
                [jnp.tan(q[3]) / WHEELBASE, 0.0],
                [0.0, 1.0],
            ]
        ),
        output=lambda q: q[:2],
        state_dim=4,
        control_dim=2,
    )


class Sampled(eqx.Module):
    """``y_d(t)`` by linear interpolation of values on the grid."""

    ts: jax.Array
    values: jax.Array

    def __call__(self, t):
        return jax.vmap(lambda col: jnp.interp(t, self.ts, col), in_axes=1)(self.values)


class FigureEight(eqx.Module):
    """The lemniscate of Gerono, ``(sin wt, sin wt cos wt)``, ``w = 2π/T``."""

    period: float = 10.0

    def __call__(self, t):
        w = 2 * jnp.pi / self.period
        return jnp.stack([jnp.sin(w * t), jnp.sin(w * t) * jnp.cos(w * t)])


def lane_change(num_steps: int, horizon: float = 5.0) -> tuple[trajrep.Problem, jax.Array]:
    """An admissible lane change (``y_d`` is the rollout of a smooth control on the same
    grid, so the optimal error is 0), from a straight-line start; and the exact control."""
    system = car()

    def exact(t):
        steer = 0.2 * jnp.pi / horizon * jnp.cos(2 * jnp.pi * t / horizon)
        return jnp.stack([2.0 + 0.0 * t, steer])

    zero = trajrep.ScalarTaskMap(lambda t: jnp.zeros(2))
    ref = trajrep.Problem(system, zero, jnp.zeros(4), exact, horizon, num_steps)
    ys = jax.vmap(system.output)(trajrep.RK4().rollout(ref, ref.u0))
    task = trajrep.ScalarTaskMap(Sampled(ref.grid.ts, ys))

    def straight(t):
        return jnp.stack([2.0 + 0.0 * t, 0.0 * t])

    return trajrep.Problem(system, task, jnp.zeros(4), straight, horizon, num_steps), ref.u0


def figure_eight(num_steps: int) -> trajrep.Problem:
    """The figure-eight from a straight line (constant speed, no steering)."""

    def straight(t):
        return jnp.stack([0.53 + 0.0 * t, 0.0 * t])

    q0 = jnp.array([0.0, 0.0, jnp.pi / 4, 0.0])
    return trajrep.Problem(car(), trajrep.ScalarTaskMap(FigureEight()), q0, straight, 10.0,
                           num_steps)  # fmt: skip


def _timed(problem, solver, repeats):
    sol = jax.block_until_ready(trajrep.solve(problem, solver))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        sol = jax.block_until_ready(trajrep.solve(problem, solver))
        times.append(time.perf_counter() - t0)
    return sol, statistics.median(times)


def law_until(sol, gamma: float, tol: float = 0.1) -> tuple[float, float]:
    """θ and e_T up to which ``log(e_T/e_T(0)) + γθ`` stays below ``tol``."""
    theta, e = sol.history()
    e = e.sum(axis=1)
    lag = np.log(e / e[0]) + gamma * theta
    bad = np.flatnonzero(lag > tol)
    i = bad[0] - 1 if bad.size else len(theta) - 1
    return float(theta[max(i, 0)]), float(e[max(i, 0)])


def row(name, problem, solver, repeats, gamma=None) -> dict:
    sol, t = _timed(problem, solver, repeats)
    cert = trajrep.certify(problem, sol.control)
    out = dict(
        run=name,
        status=sol.status_name,
        reason=sol.reason_name,
        e0=float(np.sum(sol.error_initial)),
        e=float(np.sum(sol.error_final)),
        steps=int(sol.num_steps),
        rejected=int(sol.num_rejected),
        evaluations=int(sol.num_evaluations),
        certified_gap=float(cert.relative_gap),
        time_s=t,
    )
    if sol.progress_label == "theta":
        out["theta"] = float(sol.theta_final)
        if gamma is not None:
            out["law_until"] = law_until(sol, gamma)
            theta, e = sol.history()
            out["fitted_rate"] = float(-np.polyfit(theta, np.log(e.sum(axis=1)), 1)[0])
    return out


def print_rows(title, rows):
    print(f"\n{title}")
    head = "run status reason e0 e theta law_until steps rejected evaluations gap time_s"
    print("  ".join(f"{h:>12}" for h in head.split()))
    for r in rows:
        law = r.get("law_until")
        cells = [
            r["run"], r["status"], r["reason"], f"{r['e0']:.4g}", f"{r['e']:.4g}",
            f"{r.get('theta', float('nan')):.3f}",
            "-" if law is None else f"{law[0]:.2f}/{law[1]:.2g}",
            r["steps"], r["rejected"], r["evaluations"], f"{r['certified_gap']:.1e}",
            f"{r['time_s']:.3f}",
        ]  # fmt: skip
        print("  ".join(f"{c!s:>12}" for c in cells))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.flow", description=__doc__)
    parser.add_argument("--samples", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", metavar="FILE")
    args = parser.parse_args(argv)
    N, R = args.samples, args.repeats
    out: dict = {"samples": N, "jax": jax.__version__, "devices": str(jax.devices())}

    paper = []
    for k in (1, 2, 3):
        sim = trajrep.paper.simulation(k, N)
        for name, solver in (
            (f"sim{k} explicit", sim.solver(theta_solver=diffrax.Tsit5())),
            (f"sim{k} implicit", sim.solver(theta_solver=trajrep.RosenbrockW())),
        ):
            paper.append(row(name, sim.problem, solver, R, sim.gamma))
    print_rows(f"(1) paper simulations, N = {N}: explicit Tsit5 against ROS34PW2", paper)
    out["paper"] = paper

    classes = []
    for ctrl, label in ((None, "sampled"), (trajrep.LegendreControl(12), "legendre12")):
        sim = trajrep.paper.simulation(2, N, control=ctrl)
        fixed = dict(theta_solver=trajrep.RosenbrockW("euler"), dtheta=1.0 / sim.gamma)
        adaptive = dict(theta_solver=trajrep.RosenbrockW())
        for cls, options in (("adaptive", adaptive), ("fixed", fixed)):
            number = {"adaptive": {"sampled": 4, "legendre12": 3},
                      "fixed": {"sampled": 2, "legendre12": 1}}[cls][label]  # fmt: skip
            r = row(f"class {number} ({label})", sim.problem, sim.solver(**options), R, sim.gamma)
            classes.append(r)
    print_rows(f"(2) the four computation classes on Simulation 2, N = {N}", classes)
    out["classes"] = classes

    cars = []
    problem, _ = lane_change(N)
    implicit = trajrep.RosenbrockW()
    cars.append(row("lane flow", problem, trajrep.ThetaFlow(4.0, implicit), R, 4.0))
    flow = trajrep.ThetaFlow(4.0, implicit, damping=1e-10)
    cars.append(row("lane flow 1e-10", problem, flow, R, 4.0))
    cars.append(row("lane GN", problem, trajrep.GaussNewton(), R))
    eight = figure_eight(N)
    cars.append(row("eight flow", eight, trajrep.ThetaFlow(4.0, implicit), R, 4.0))
    cars.append(row("eight GN", eight, trajrep.GaussNewton(max_steps=50), R))
    print_rows(f"(3) kinematic car, N = {N}: the θ-flow against Gauss-Newton", cars)
    ratio = cars[0]["time_s"] / cars[2]["time_s"]
    print(f"lane change: flow / Gauss-Newton time = {ratio:.1f}")
    out["car"] = cars
    out["lane_change_time_ratio"] = ratio
    out["ln(1e10)/gamma (Sim 2)"] = math.log(1e10) / 4.0
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
