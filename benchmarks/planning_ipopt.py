"""CasADi + IPOPT reference solutions of the constrained planning benchmarks.

``python -m benchmarks.planning_ipopt [--json FILE]`` solves every problem of
:mod:`benchmarks.planning_problems` and prints one table row per problem.

Transcription (multiple shooting on trajrep's discretisation, the conventions of
``benchmarks/casadi_peer.py``): the decision variables are the states ``X`` at the ``N + 1``
nodes and the control samples ``U``; one classical RK4 step per interval, stage controls
``(u_k, (u_k + u_{k+1})/2, (u_k + u_{k+1})/2, u_{k+1})``, is the defect constraint; ``q_0`` is
fixed by equal bounds; control bounds at every sample and state bounds at every node are
variable bounds (the trailer's jack-knife limit among them); the obstacles are
``r² - |p - c|² <= 0`` at nodes ``1..N``; the vector field is the problem's
(:func:`casadi_field`: the unicycle or the car with a trailer); the goal is the
equality ``q_N = q_f``; the objective is :func:`benchmarks.planning_problems.objective`.

IPOPT runs with ``tol = constr_viol_tol = 1e-10`` and ``bound_relax_factor = 0``. By default
IPOPT relaxes every bound, of the variables and of the inequalities ``g``, by
``1e-8 max(1, |bound|)`` internally; the variables are put back inside their bounds at the end,
the inequalities are not (three obstacles: the obstacle constraints end 1e-10 outside, the
objective 1e-10 relative lower). With 0 the iterates stay strictly inside every bound.

Everything reported is recomputed from the returned arrays, not taken from IPOPT: the objective
by the NumPy formula, the constraint violations by
:func:`benchmarks.planning_problems.violations`; and :func:`certify` re-integrates the returned
control accurately (``solve_ivp`` DOP853, ``rtol = 1e-12``, interval by interval, the control
linear between samples) and reports the terminal-state error and the constraints along that
trajectory.

Reference values (IPOPT 3.14.19 with MUMPS 5.8.2, through CasADi 3.8, from each problem's own
initial guess; ``max viol`` on the grid, ``cert`` from the accurate re-integration)::

    problem            N  objective          max viol  cert terminal  cert path  iterations
    parallel_park     50  0.03562073681086   1e-15     7.7e-07        8.3e-05    49
    parallel_park    100  0.035520198724199  3e-13     5.7e-08        1.3e-06    40
    three_obstacles  100  9.2133055235951    2e-14     2.5e-06        1.5e-03    232
    simulation3     1000  0.31238387954993   3e-12     -              0          24
    car_escape       100  0.33162806769015   4e-13     4.3e-07        2.3e-03    81
    trailer_dock     100  0.19064484695009   2e-11     2.0e-04        0          220

The certified numbers are the discretisation's, not IPOPT's: the exact flow of the returned
control leaves the RK4 nodes by ``O(h^4)`` (the terminal error), and the node-wise state and
obstacle constraints say nothing about the path between the nodes (``cert path``: the park's
``x`` box, ``r² - |p - c|²`` for the obstacles, 1.8 mm deep in distance). The trailer dock's
terminal error is larger (2e-4) because its step ``h = 0.12`` is four times the others'.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
from scipy.integrate import solve_ivp

from .casadi_peer import rk4_step
from .planning_problems import (
    PlanningProblem,
    car_escape,
    objective,
    parallel_park,
    simulation3,
    three_obstacles,
    trailer_dock,
    violations,
)

__all__ = ["IPOPT_OPTIONS", "casadi_field", "certify", "main", "problems", "solve_ipopt"]

IPOPT_OPTIONS = {
    "ipopt.tol": 1e-10,
    "ipopt.constr_viol_tol": 1e-10,
    "ipopt.bound_relax_factor": 0.0,
    "ipopt.max_iter": 3000,
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
}


def problems() -> list[PlanningProblem]:
    """The benchmark set: parallel park (N = 50, 100), three obstacles, bounded Simulation 3,
    car escape, the car with a trailer backing into a dock."""
    return [
        parallel_park(50),
        parallel_park(100),
        three_obstacles(100),
        simulation3(1000),
        car_escape(100),
        trailer_dock(100),
    ]


def casadi_field(ca, problem: PlanningProblem):
    """``F(q, u)`` of ``problem.dynamics`` in CasADi symbols (as
    :data:`benchmarks.planning_problems.FIELDS`)."""
    if problem.dynamics == "unicycle":

        def field(q, u):
            return ca.vertcat(u[0] * ca.cos(q[2]), u[0] * ca.sin(q[2]), u[1])

    elif problem.dynamics == "trailer_car":
        (d,) = problem.parameters

        def field(q, u):
            turn = u[0] * ca.sin(q[3]) / d
            along = u[0] * ca.cos(q[3])
            return ca.vertcat(along * ca.cos(q[2]), along * ca.sin(q[2]), turn, u[1] - turn)

    elif problem.dynamics.startswith("suite:"):
        from .planning_suite import SYSTEMS, _casadi_field

        field = _casadi_field(ca, SYSTEMS[problem.dynamics[6:]], problem.parameters)
    else:
        raise ValueError(f"no CasADi vector field for dynamics {problem.dynamics!r}")
    return field


def _build(problem: PlanningProblem, options: dict):
    """The CasADi NLP of ``problem``: ``(solver, bounds, x0, unpack)``."""
    import casadi as ca

    n, m, N, h = problem.state_dim, problem.control_dim, problem.num_steps, problem.step

    step = rk4_step(ca, casadi_field(ca, problem), n, m, h)

    q, r, u = ca.SX.sym("q", n), ca.SX.sym("r", n), ca.SX.sym("u", m)
    e = q - r
    stage = ca.Function(
        "stage", [q, u, r], [ca.mtimes([e.T, problem.Q, e]) + ca.mtimes([u.T, problem.R, u])]
    )

    X = ca.MX.sym("X", n, N + 1)
    U = ca.MX.sym("U", m, N + 1)
    w = problem.trapezoid_pattern
    eN = X[:, N] - problem.reference[-1]
    cost = 0.5 * h * ca.mtimes(stage.map(N + 1)(X, U, problem.reference.T), w)
    cost = cost + 0.5 * ca.mtimes([eN.T, problem.Qf, eN])

    g, lbg, ubg = [ca.vec(step.map(N)(X[:, :-1], U[:, :-1], U[:, 1:]) - X[:, 1:])], [], []
    lbg.append(np.zeros(n * N))
    ubg.append(np.zeros(n * N))
    if problem.obstacles:
        p = ca.SX.sym("p", 2)
        obs = ca.Function(
            "obs",
            [p],
            [
                ca.vertcat(
                    *[c.radius**2 - ca.sumsqr(p - np.asarray(c.center)) for c in problem.obstacles]
                )
            ],
        )
        g.append(ca.vec(obs.map(N)(X[:2, 1:])))
        lbg.append(np.full(len(problem.obstacles) * N, -np.inf))
        ubg.append(np.zeros(len(problem.obstacles) * N))
    if problem.goal is not None:
        g.append(X[:, N] - problem.goal)
        lbg.append(np.zeros(n))
        ubg.append(np.zeros(n))

    lbx = np.tile(problem.q_lower, (N + 1, 1))
    ubx = np.tile(problem.q_upper, (N + 1, 1))
    lbx[0] = ubx[0] = problem.q0
    lbu = np.tile(problem.u_lower, (N + 1, 1))
    ubu = np.tile(problem.u_upper, (N + 1, 1))
    bounds = dict(
        lbx=np.concatenate([lbx.ravel(), lbu.ravel()]),
        ubx=np.concatenate([ubx.ravel(), ubu.ravel()]),
        lbg=np.concatenate(lbg),
        ubg=np.concatenate(ubg),
    )
    nlp = {"x": ca.veccat(X, U), "f": cost, "g": ca.vertcat(*g)}
    opts = {"expand": True, "print_time": False, **IPOPT_OPTIONS, **options}
    solver = ca.nlpsol(problem.name, "ipopt", nlp, opts)
    q_guess = problem.q_guess.copy()
    q_guess[0] = problem.q0
    x0 = np.concatenate([q_guess.ravel(), problem.u_guess.ravel()])

    def unpack(z):
        z = np.asarray(z, dtype=float).ravel()
        # ca.veccat stacks X then U column by column: X[:, k] is z[n k : n k + n].
        return z[: n * (N + 1)].reshape(N + 1, n), z[n * (N + 1) :].reshape(N + 1, m)

    return solver, bounds, x0, unpack


def solve_ipopt(problem: PlanningProblem, repeats: int = 3, **options) -> dict:
    """Solve ``problem`` by CasADi + IPOPT from its initial guess.

    Args:
        problem: a :class:`~benchmarks.planning_problems.PlanningProblem`.
        repeats: the number of (identical, cold) solves whose median wall time is reported.
        options: extra ``nlpsol`` options (``"ipopt.<name>"``), over :data:`IPOPT_OPTIONS`.

    Returns:
        A dict: ``objective`` (the NumPy formula at the returned point), ``ipopt_objective``,
        ``max_violation`` and ``violations`` (per kind, computed here), ``iterations``,
        ``time_s`` (median of ``repeats`` solves), ``times_s``, ``setup_s``, ``status``,
        ``success``, ``states`` ``(N + 1, n)`` and ``control`` ``(N + 1, m)``.
    """
    t0 = time.perf_counter()
    solver, bounds, x0, unpack = _build(problem, options)
    setup_s = time.perf_counter() - t0
    times, out = [], None
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        out = solver(x0=x0, **bounds)
        times.append(time.perf_counter() - t0)
    stats = solver.stats()
    X, U = unpack(out["x"])
    viol = violations(problem, X, U)
    return dict(
        problem=problem.name,
        num_steps=problem.num_steps,
        objective=objective(problem, X, U),
        ipopt_objective=float(out["f"]),
        max_violation=max(viol.values()),
        violations=viol,
        iterations=int(stats.get("iter_count", -1)),
        time_s=float(np.median(times)),
        times_s=times,
        setup_s=setup_s,
        status=str(stats.get("return_status", "")),
        success=bool(stats.get("success", False)),
        guess=problem.guess,
        states=X,
        control=U,
    )


def _accurate_trajectory(problem: PlanningProblem, U: np.ndarray, per_interval: int):
    """The exact-ish solution of ``q' = F(q, u(t))``, ``u`` linear between the samples.

    Integrated interval by interval (the control has a kink at every node) by DOP853, rtol
    1e-12, atol 1e-12. Returns the states at the nodes ``(N + 1, n)`` and at
    ``per_interval`` equispaced points inside each interval, ``(N per_interval + 1, n)``.
    """
    N, h = problem.num_steps, problem.step
    nodes = np.empty((N + 1, problem.state_dim))
    nodes[0] = problem.q0
    dense = [problem.q0[None]]
    s = np.linspace(0.0, 1.0, per_interval + 1)[1:]
    for k in range(N):
        ua, ub = U[k], U[k + 1]

        def rhs(t, q, ua=ua, ub=ub):
            return problem.field(q, ua + (t / h) * (ub - ua))

        sol = solve_ivp(
            rhs, (0.0, h), nodes[k], method="DOP853", rtol=1e-12, atol=1e-12, dense_output=True
        )
        nodes[k + 1] = sol.y[:, -1]
        dense.append(sol.sol(s * h).T)
    return nodes, np.concatenate(dense)


def certify(problem: PlanningProblem, U: np.ndarray, states=None, per_interval: int = 20) -> dict:
    """Re-integrate the control ``U`` accurately and check the constraints on that trajectory.

    Returns ``terminal_error`` (``max |q(T) - goal|``, ``None`` without a goal),
    ``node_deviation`` (``max |q(t_k) - X_k|`` against ``states``, the RK4 nodes, if given),
    ``state_violation`` and ``obstacle_violation`` (the largest excess over the state bounds
    and the largest ``r² - |p - c|²`` along the accurate trajectory, at the nodes and at
    ``per_interval`` points inside every interval; 0 when satisfied), ``obstacle_depth``
    (the same in distance, ``max(r - |p - c|)``, 0 when clear), ``control_violation``
    (at the samples, which is the whole control: it is linear between them), ``max_violation``
    (the largest of these), and ``objective_accurate`` (:func:`objective` on the accurate
    node states: the discrete cost with the RK4 nodes replaced by the exact flow).
    """
    U = np.asarray(U, dtype=float)
    nodes, dense = _accurate_trajectory(problem, U, per_interval)
    with np.errstate(invalid="ignore"):
        state = np.maximum(dense - problem.q_upper, problem.q_lower - dense)
        control = np.maximum(U - problem.u_upper, problem.u_lower - U)
    state_v = float(max(np.max(state), 0.0))
    control_v = float(max(np.max(control), 0.0))
    obst_v, depth = 0.0, 0.0
    for c in problem.obstacles:
        obst_v = max(obst_v, float(np.max(c.value(dense))))
        dist = np.linalg.norm(dense[:, :2] - np.asarray(c.center), axis=1)
        depth = max(depth, float(np.max(c.radius - dist)))
    terminal = float(np.max(np.abs(nodes[-1] - problem.goal))) if problem.goal is not None else None
    return dict(
        terminal_error=terminal,
        node_deviation=(
            float(np.max(np.abs(nodes - np.asarray(states)))) if states is not None else None
        ),
        state_violation=state_v,
        obstacle_violation=obst_v,
        obstacle_depth=depth,
        control_violation=control_v,
        max_violation=max(state_v, obst_v, control_v, terminal or 0.0),
        objective_accurate=objective(problem, nodes, U),
    )


def _fmt(x, width: int = 9) -> str:
    return f"{'-':>{width}}" if x is None else f"{x:>{width}.1e}"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", metavar="FILE", help="write the results (arrays included)")
    parser.add_argument("--repeats", type=int, default=3, help="solves per problem (median time)")
    args = parser.parse_args(argv)

    rows = []
    head = (
        f"{'problem':<16} {'N':>5} {'objective':>20} {'max viol':>9} {'cert term':>9} "
        f"{'cert path':>9} {'node dev':>9} {'iters':>5} {'time s':>8}  status"
    )
    print(head)
    print("-" * len(head))
    for problem in problems():
        res = solve_ipopt(problem, repeats=args.repeats)
        cert = certify(problem, res["control"], res["states"])
        res["certificate"] = cert
        path = max(cert["state_violation"], cert["obstacle_violation"])
        print(
            f"{problem.name:<16} {problem.num_steps:>5} {res['objective']:>20.14g} "
            f"{res['max_violation']:>9.1e} {_fmt(cert['terminal_error'])} "
            f"{path:>9.1e} {cert['node_deviation']:>9.1e} {res['iterations']:>5} "
            f"{res['time_s']:>8.3f}  {res['status']}",
            flush=True,
        )
        rows.append(res)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                [
                    {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in r.items()}
                    for r in rows
                ],
                f,
                indent=1,
            )
    return 0 if all(r["success"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
