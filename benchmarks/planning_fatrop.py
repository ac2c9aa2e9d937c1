"""Constrained planning: trajrep's interior point, FATROP (with and without JIT) and IPOPT.

``python -m benchmarks.planning_fatrop [--rounds R] [--only NAME ...] [--suite] [--no-jit]
[--jit-expand] [--json FILE]``

FATROP (L. Vanroye, A. Sathya, J. De Schutter, W. Decré, "FATROP: A Fast Constrained Optimal
Control Problem Solver for Robot Trajectory Optimization and Control", IROS 2023) is an
interior point method that, like trajrep's, solves its Newton systems by a Riccati recursion
over the stages of the horizon; CasADi ships it as the ``fatrop`` nlpsol plugin. This
benchmark solves every problem of :func:`benchmarks.planning_ipopt.problems` (and, with
``--suite``, the problems of :mod:`benchmarks.planning_suite` with ``N <= 200``) by

* trajrep's ``InteriorPoint()`` (defaults, float64; ``benchmarks.planning.trajrep_problem``
  or ``benchmarks.planning_suite.trajrep_problem``);
* FATROP on the stage-wise transcription below, its CasADi functions JIT-compiled
  (:data:`JIT_OPTIONS`: ``jit=True``, the ``shell`` compiler, ``-O1``; the code of the MX
  graph, whose size does not grow with ``N``, or with ``--jit-expand`` that of the expanded
  SX functions, see :func:`build_fatrop`), and the same solver with the expanded SX
  functions evaluated by CasADi's virtual machine (no JIT);
* IPOPT on :func:`benchmarks.planning_ipopt._build`'s multiple-shooting transcription
  (:data:`benchmarks.planning_ipopt.IPOPT_OPTIONS`).

Each solver is built (trajrep: its first call, compilation included; FATROP: ``nlpsol``
including the JIT compilation; IPOPT: ``nlpsol``) before the timed rounds, and that time is
reported apart. Each round then solves once with each of them, in turn, from the problem's
initial guess; the table reports the median time of each, the time per iteration, and the
medians of the per-round ratios ``trajrep / FATROP-JIT``, ``trajrep / FATROP`` and
``trajrep / IPOPT`` (above 1: trajrep is slower). A speed ratio compares like with like only
where both reach the same optimum: a pair whose objectives differ by more than
:data:`SAME_OPTIMUM_RTOL` relative is flagged.

All solutions are judged by the same NumPy code: the returned control is rolled out from
``q0`` by the NumPy RK4 step (:func:`benchmarks.planning_problems.rollout`), and the
objective (:func:`~benchmarks.planning_problems.objective`) and the largest constraint
violation on the grid (:func:`~benchmarks.planning_problems.violations`) are those of the
rollout, for every solver alike.

Stage-wise transcription (:func:`stagewise`). FATROP needs the NLP ordered stage by stage,
the variables of stage ``k`` being its state ``x_k`` and then its control, and the dynamics
written as ``x_{k+1} - f(x_k, w_k) = 0`` with the identity in front of ``x_{k+1}`` and
nothing else of stage ``k + 1`` in the row. trajrep's discretisation (one RK4 step per
interval, the control linear between its ``N + 1`` samples) steps
``q_{k+1} = RK4(q_k, u_k, u_{k+1})``: the step needs the *next* sample, which with the stage
variables ``(q_k, u_k)`` would put the control of stage ``k + 1`` into the defect of stage
``k`` (not FATROP's structure). So the samples are carried as states: stage ``k < N`` has
the state ``x_k = (q_k, u_k)`` and the control ``v_k`` (the next sample), with the dynamics

    q_{k+1} = RK4(q_k, u_k, v_k),    u_{k+1} = v_k;

stage ``N`` has the state ``x_N = (q_N, u_N)`` and no control. Eliminating ``v_k = u_{k+1}``
gives back exactly the IPOPT transcription: the same RK4 step (stage controls ``(u_k,
(u_k + u_{k+1})/2, (u_k + u_{k+1})/2, u_{k+1})``, ``benchmarks.casadi_peer.rk4_step``), the
same objective (the formula of :func:`~benchmarks.planning_problems.objective`: trapezoid
weights, reference, ``Qf`` on the last node), ``q_0`` fixed by equal bounds, the control
bounds at every sample and the state bounds at every node as variable bounds (``v_k``
unbounded: it equals a bounded sample), the obstacles ``r² - |p - c|² <= 0`` at nodes
``1..N`` and the goal ``q_N = q_f`` as constraints, and the same initial guess (``v_k`` is
guessed as the guess of ``u_{k+1}``). The constraint rows are ordered as FATROP's CasADi
interface expects: the ``n + m`` dynamics rows of stage 0, then for ``k = 1..N-1`` the
dynamics rows of stage ``k`` followed by the stage's path constraints (the obstacles at
node ``k``), and last the path constraints of stage ``N`` (the obstacles at node ``N``, the
goal). The structure is given explicitly (``structure_detection='manual'`` with
``N``, ``nx = n + m`` at every stage, ``nu = m`` for ``k < N`` and 0 at ``N``, and ``ng`` the
path-constraint rows per stage); :func:`structure` lists it, and
``structure_detection='auto'`` (with the ``equality`` flags that ``casadi.Opti`` would pass)
detects the same (``tests/test_fatrop_bench.py`` checks it).

FATROP runs with :data:`FATROP_OPTIONS` (``tol = 1e-9``, the rest FATROP's defaults);
IPOPT with ``tol = constr_viol_tol = 1e-10`` and ``bound_relax_factor = 0``.

This is an application: it sets up the process as the ``trajrep`` CLI does (float64, XLA's
small-loop threshold unless ``XLA_FLAGS`` is set, the compilation cache unless
``TRAJREP_NO_CACHE`` is set).
"""

from __future__ import annotations

import argparse
import atexit
import json
import os
import sys
import tempfile
import time

import numpy as np

from .casadi_peer import rk4_step
from .planning_ipopt import _build, casadi_field, problems
from .planning_problems import PlanningProblem, objective, rollout, violations

__all__ = [
    "FATROP_OPTIONS",
    "JIT_OPTIONS",
    "SAME_OPTIMUM_RTOL",
    "SOLVERS",
    "available",
    "build_fatrop",
    "main",
    "run",
    "stagewise",
    "structure",
    "suite_problems",
]

FATROP_OPTIONS = {"tol": 1e-9, "max_iter": 3000, "print_level": 0}
"""Options passed to FATROP (``nlpsol`` option ``fatrop``); the others are FATROP's defaults."""

JIT_OPTIONS = {
    "jit": True,
    "compiler": "shell",
    "jit_options": {"flags": ["-O1"], "verbose": False},
}
"""CasADi's JIT code generation of the NLP's functions (a C compiler on the path as ``gcc``)."""

SAME_OPTIMUM_RTOL = 1e-6
"""Objectives within this relative difference count as the same local optimum."""

SOLVERS = ("trajrep", "fatrop_jit", "fatrop", "ipopt")
"""The solvers of a record, in the order a round runs them."""

SUITE_MAX_N = 200
"""``--suite`` takes the suite's problems with ``N <=`` this."""


def available() -> bool:
    """Whether CasADi with the ``fatrop`` nlpsol plugin can be loaded."""
    try:
        import casadi as ca

        return bool(ca.has_nlpsol("fatrop"))
    except Exception:  # not installed, or the plugin's shared library fails to load
        return False


def structure(problem: PlanningProblem) -> dict:
    """The stage structure of :func:`stagewise`: ``N``, ``nx``, ``nu``, ``ng`` (lists of
    length ``N + 1``, ``ng`` counting the path-constraint rows of each stage)."""
    n, m, N = problem.state_dim, problem.control_dim, problem.num_steps
    n_obs = len(problem.obstacles)
    goal = n if problem.goal is not None else 0
    return dict(
        N=N,
        nx=[n + m] * (N + 1),
        nu=[m] * N + [0],
        ng=[0] + [n_obs] * (N - 1) + [n_obs + goal],
    )


def stagewise(problem: PlanningProblem, mx: bool = False):
    """The stage-wise NLP of ``problem`` (see the module docstring).

    Returns ``(nlp, args, unpack)``: the ``nlpsol`` problem ``{"x", "f", "g"}`` in SX (with
    ``mx``: in MX, the stage functions called through ``map``), the solver's arguments
    ``x0``, ``lbx``, ``ubx``, ``lbg``, ``ubg``, and ``unpack(z) -> (states (N + 1, n),
    control (N + 1, m))``.
    """
    import casadi as ca

    n, m, N, h = problem.state_dim, problem.control_dim, problem.num_steps, problem.step
    step = rk4_step(ca, casadi_field(ca, problem), n, m, h)
    width = n + 2 * m  # the variables of stage k < N: (q_k, u_k, v_k)

    sym = ca.MX if mx else ca.SX
    W = sym.sym("w", width, N)
    last = sym.sym("xN", n + m)
    Q = ca.horzcat(W[:n, :], last[:n])
    U = ca.horzcat(W[n : n + m, :], last[n:])
    V = W[n + m :, :]

    q, r, u = ca.SX.sym("q", n), ca.SX.sym("r", n), ca.SX.sym("u", m)
    e = q - r
    stage_cost = ca.Function(
        "stage", [q, u, r], [ca.mtimes([e.T, problem.Q, e]) + ca.mtimes([u.T, problem.R, u])]
    )
    eN = Q[:, N] - problem.reference[-1]
    cost = (
        0.5
        * h
        * ca.mtimes(stage_cost.map(N + 1)(Q, U, problem.reference.T), problem.trapezoid_pattern)
    )
    cost = cost + 0.5 * ca.mtimes([eN.T, problem.Qf, eN])

    # Dynamics of every stage, one column per stage: x_{k+1} - f(x_k, v_k).
    dyn = ca.vertcat(Q[:, 1:] - step.map(N)(Q[:, :-1], U[:, :-1], V), U[:, 1:] - V)
    n_obs = len(problem.obstacles)
    zeros = lambda k: np.zeros(k)  # noqa: E731
    if n_obs:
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
        path = obs.map(N + 1)(Q[:2, :])  # column k: the obstacles at node k
    else:
        path = sym(0, N + 1)
    # Rows: dyn_0; [dyn_k; path_k] for k = 1..N-1; path_N (obstacles, goal).
    g = [dyn[:, 0], ca.vec(ca.vertcat(dyn[:, 1:], path[:, 1:N]))]
    per_stage = np.concatenate([zeros(n + m), np.full(n_obs, -np.inf)])
    lbg = [zeros(n + m), np.tile(per_stage, N - 1)]
    ubg = [zeros(n + m), zeros((n + m + n_obs) * (N - 1))]
    g.append(path[:, N])
    lbg.append(np.full(n_obs, -np.inf))
    ubg.append(zeros(n_obs))
    if problem.goal is not None:
        g.append(Q[:, N] - problem.goal)
        lbg.append(zeros(n))
        ubg.append(zeros(n))

    free = np.full(m, np.inf)
    lbw = np.tile(np.concatenate([problem.q_lower, problem.u_lower, -free]), (N, 1))
    ubw = np.tile(np.concatenate([problem.q_upper, problem.u_upper, free]), (N, 1))
    lbw[0, :n] = ubw[0, :n] = problem.q0
    q_guess = problem.q_guess.copy()
    q_guess[0] = problem.q0
    u_guess = problem.u_guess
    w0 = np.concatenate([q_guess[:N], u_guess[:N], u_guess[1:]], axis=1)

    args = dict(
        x0=np.concatenate([w0.ravel(), q_guess[N], u_guess[N]]),
        lbx=np.concatenate([lbw.ravel(), problem.q_lower, problem.u_lower]),
        ubx=np.concatenate([ubw.ravel(), problem.q_upper, problem.u_upper]),
        lbg=np.concatenate(lbg),
        ubg=np.concatenate(ubg),
    )
    nlp = {"x": ca.vertcat(ca.vec(W), last), "f": cost, "g": ca.vertcat(*g)}

    def unpack(z):
        z = np.asarray(z, dtype=float).ravel()
        # ca.vec stacks W column by column: stage k is z[width k : width (k + 1)].
        stages, tail = z[: width * N].reshape(N, width), z[width * N :]
        X = np.concatenate([stages[:, :n], tail[None, :n]])
        return X, np.concatenate([stages[:, n : n + m], tail[None, n:]])

    return nlp, args, unpack


def build_fatrop(
    problem: PlanningProblem,
    jit: bool = False,
    jit_expand: bool = False,
    detection: str = "manual",
    **fatrop_options,
):
    """FATROP's ``nlpsol`` on :func:`stagewise`: ``(solver, args, unpack, build_s)``.

    Args:
        problem: a :class:`~benchmarks.planning_problems.PlanningProblem`.
        jit: JIT-compile the NLP's functions (:data:`JIT_OPTIONS`); ``build_s`` includes it.
            The generated code is that of the MX graph of :func:`stagewise` (``mx=True``):
            one function per stage kind, called in loops (``map``), and CasADi's MX
            derivatives of it, so that the C source does not grow with ``N``.
        jit_expand: with ``jit``, generate the code of the expanded SX functions instead
            (the functions that FATROP without JIT evaluates): straight-line code of every
            nonzero, whose C source grows with ``N`` (megabytes at ``N = 1000``) and takes
            the C compiler minutes.
        detection: ``"manual"`` (the structure of :func:`structure`) or ``"auto"``
            (FATROP's interface detects it from the Jacobian's sparsity and the
            ``equality`` flags).
        fatrop_options: FATROP options over :data:`FATROP_OPTIONS`.
    """
    import casadi as ca

    t0 = time.perf_counter()
    nlp, args, unpack = stagewise(problem, mx=jit and not jit_expand)
    opts = {"print_time": False, "fatrop": {**FATROP_OPTIONS, **fatrop_options}}
    if detection == "manual":
        opts.update(structure_detection="manual", **structure(problem))
    elif detection == "auto":
        opts.update(
            structure_detection="auto",
            equality=[bool(b) for b in np.asarray(args["lbg"]) == np.asarray(args["ubg"])],
        )
    else:
        raise ValueError(f"detection must be 'manual' or 'auto', not {detection!r}")
    name = f"{problem.name}_fatrop"
    if not jit:
        solver = ca.nlpsol(name, "fatrop", nlp, opts)
        return solver, args, unpack, time.perf_counter() - t0
    # CasADi writes the generated C file to the working directory and the compiled library
    # to the compiler's "directory": both go to a temporary directory. CasADi removes the
    # files when the solver goes; the directory, then empty, at exit.
    directory = tempfile.mkdtemp(prefix="trajrep_fatrop_jit_")
    atexit.register(_remove_if_empty, directory)
    opts.update(JIT_OPTIONS)
    opts["jit_options"] = {**JIT_OPTIONS["jit_options"], "directory": directory + os.sep}
    cwd = os.getcwd()
    try:
        os.chdir(directory)
        solver = ca.nlpsol(name, "fatrop", nlp, opts)
    finally:
        os.chdir(cwd)
    return solver, args, unpack, time.perf_counter() - t0


def _remove_if_empty(directory: str) -> None:
    try:
        os.rmdir(directory)
    except OSError:
        pass


def _solve_casadi(solver, args, unpack) -> dict:
    t0 = time.perf_counter()
    out = solver(**args)
    dt = time.perf_counter() - t0
    stats = solver.stats()
    X, U = unpack(out["x"])
    return dict(time_s=dt, states=X, control=U, stats=stats)


_FATROP_FLAGS = {
    0: "Success",
    1: "MaxIterExceeded",
    2: "StopAtAcceptablePoint",
    4: "Infeasible (flag 4)",
}
"""FATROP's return flags as they were observed here (its C interface gives numbers only): 2
where the acceptable tolerance stopped it (``tol_acceptable``, ``acceptable_iter``), which
CasADi reports as ``success = False``; 4 where it stopped in its restoration phase without
reducing the constraint violation."""


def _fatrop_status(stats: dict) -> str:
    flag = stats.get("fatrop", {}).get("return_flag")
    if stats.get("return_status") == -1:
        return "exception"
    return _FATROP_FLAGS.get(flag, f"return flag {flag}")


def _judge(ref: PlanningProblem, U) -> dict:
    """Objective and largest violation of the rollout of the control ``U``."""
    U = np.asarray(U, dtype=float)
    X = rollout(ref, U)
    viol = violations(ref, X, U)
    return dict(objective=objective(ref, X, U), max_violation=max(viol.values()), violations=viol)


def _trajrep_problem(ref: PlanningProblem):
    if ref.dynamics.startswith("suite:"):
        from .planning_suite import trajrep_problem
    else:
        from .planning import trajrep_problem
    return trajrep_problem(ref)


def _condensed(exc: Exception) -> str:
    return " ".join(str(exc).split())


def _rel(a: float, b: float) -> float:
    return abs(a - b) / max(abs(b), 1e-300)


def run(ref: PlanningProblem, rounds: int, jit: bool = True, jit_expand: bool = False) -> dict:
    """Build the solvers, then ``rounds`` paired rounds on ``ref``: one record (see the
    module docstring; per solver ``status``, ``objective``, ``max_violation``,
    ``iterations``, ``time_s`` (median), ``per_iteration_s``, ``build_s``; ``ratio`` the
    medians of the per-round ``trajrep / solver`` times; ``rel_diff`` and ``same_optimum``
    per pair)."""
    import jax

    import trajrep

    names = [s for s in SOLVERS if jit or s != "fatrop_jit"]
    problem = _trajrep_problem(ref)
    solver = trajrep.InteriorPoint()
    t0 = time.perf_counter()
    jax.block_until_ready(trajrep.solve(problem, solver))
    build = {"trajrep": time.perf_counter() - t0}

    casadi_solvers, errors = {}, {}
    for name in names[1:]:
        try:
            if name == "ipopt":
                t0 = time.perf_counter()
                s, bounds, x0, unpack = _build(ref, {})
                casadi_solvers[name] = (s, dict(x0=x0, **bounds), unpack)
                build[name] = time.perf_counter() - t0
            else:
                s, args, unpack, build[name] = build_fatrop(
                    ref, jit=name == "fatrop_jit", jit_expand=jit_expand
                )
                casadi_solvers[name] = (s, args, unpack)
        except Exception as exc:  # a build failure is a result of this benchmark
            errors[name] = f"build failed: {type(exc).__name__}: {_condensed(exc)}"
    times = {name: [] for name in names}
    last = {}
    for _ in range(max(1, rounds)):
        t0 = time.perf_counter()
        sol = jax.block_until_ready(trajrep.solve(problem, solver))
        times["trajrep"].append(time.perf_counter() - t0)
        last["trajrep"] = sol
        for name, (s, args, unpack) in casadi_solvers.items():
            try:
                r = _solve_casadi(s, args, unpack)
            except Exception as exc:
                errors[name] = f"solve failed: {type(exc).__name__}: {_condensed(exc)}"
                times[name].append(float("nan"))
                continue
            times[name].append(r["time_s"])
            last[name] = r

    rec = dict(problem=ref.name, N=ref.num_steps, solvers={})
    for name in names:
        if name not in last:
            rec["solvers"][name] = dict(status=errors.get(name, "no result"), success=False)
            continue
        if name == "trajrep":
            sol = last[name]
            out = _judge(ref, sol.controls)
            out.update(
                status=sol.status_name,
                success=sol.status_name == "converged",
                iterations=int(sol.num_steps + sol.num_rejected),
            )
        else:
            r = last[name]
            out = _judge(ref, r["control"])
            stats = r["stats"]
            out.update(
                status=(
                    _fatrop_status(stats)
                    if name.startswith("fatrop")
                    else str(stats.get("return_status", ""))
                ),
                success=bool(stats.get("success", False)),
                iterations=int(stats.get("iter_count", -1)),
            )
        if name in errors:
            out["status"] = errors[name]
            out["success"] = False
        out["time_s"] = float(np.nanmedian(times[name]))
        out["times_s"] = times[name]
        out["per_iteration_s"] = out["time_s"] / max(out["iterations"], 1)
        out["build_s"] = build.get(name)
        rec["solvers"][name] = out

    tr = rec["solvers"]["trajrep"]
    rec["ratio"], rec["rel_diff"], rec["same_optimum"] = {}, {}, {}
    for name in names[1:]:
        other = rec["solvers"][name]
        if "objective" not in other:
            continue
        ratios = np.asarray(times["trajrep"]) / np.asarray(times[name])
        rec["ratio"][name] = float(np.nanmedian(ratios))
        d = _rel(tr["objective"], other["objective"])
        rec["rel_diff"][f"trajrep/{name}"] = d
        rec["same_optimum"][f"trajrep/{name}"] = bool(d <= SAME_OPTIMUM_RTOL)
    for a, b in (("fatrop_jit", "ipopt"), ("fatrop", "ipopt"), ("fatrop_jit", "fatrop")):
        if "objective" in rec["solvers"].get(a, {}) and "objective" in rec["solvers"].get(b, {}):
            d = _rel(rec["solvers"][a]["objective"], rec["solvers"][b]["objective"])
            rec["rel_diff"][f"{a}/{b}"] = d
            rec["same_optimum"][f"{a}/{b}"] = bool(d <= SAME_OPTIMUM_RTOL)
    return rec


def suite_problems() -> list[PlanningProblem]:
    """The problems of :mod:`benchmarks.planning_suite` with ``N <=`` :data:`SUITE_MAX_N`."""
    from .planning_suite import problems as suite

    return [p for p in suite() if p.num_steps <= SUITE_MAX_N]


_LABEL = {"trajrep": "trajrep", "fatrop_jit": "FATROP-JIT", "fatrop": "FATROP", "ipopt": "IPOPT"}


def _print_record(r: dict) -> None:
    head = f"{r['problem']} (N = {r['N']})"
    flags = [k for k, same in r["same_optimum"].items() if not same]
    if flags:
        head += "   DIFFERENT OPTIMA: " + ", ".join(f"{k} {r['rel_diff'][k]:.1e}" for k in flags)
    print(head)
    for name, s in r["solvers"].items():
        if "objective" not in s:
            print(f"  {_LABEL[name]:<11} {s['status'][:200]}")
            continue
        ratio = r["ratio"].get(name)
        ratio_s = f"{ratio:8.2f}" if ratio is not None else f"{'':8}"
        build = s["build_s"]
        print(
            f"  {_LABEL[name]:<11} {s['objective']:>19.13g} {s['max_violation']:>8.1e} "
            f"{s['iterations']:>5} {s['time_s']:>9.4f} {1e3 * s['per_iteration_s']:>8.3f} "
            f"{ratio_s} {build if build is not None else float('nan'):>8.2f}  {s['status']}",
            flush=True,
        )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3, help="paired solves per problem")
    parser.add_argument("--only", nargs="+", metavar="NAME", help="problem names to run")
    parser.add_argument(
        "--suite", action="store_true", help=f"add the suite's problems with N <= {SUITE_MAX_N}"
    )
    parser.add_argument("--no-jit", action="store_true", help="skip FATROP with JIT")
    parser.add_argument(
        "--jit-expand",
        action="store_true",
        help="JIT-compile the expanded SX functions (slow to build at large N)",
    )
    parser.add_argument("--json", metavar="FILE", help="write the records")
    args = parser.parse_args(argv)
    if args.rounds < 1:
        parser.error("--rounds must be at least 1")
    refs = problems() + (suite_problems() if args.suite else [])
    if args.only:
        known = {p.name for p in refs}
        unknown = [name for name in args.only if name not in known]
        if unknown:
            hint = "" if args.suite else " (the suite's problems need --suite)"
            parser.error(
                f"unknown problem name(s) {', '.join(unknown)}{hint}; known: "
                + ", ".join(sorted(known))
            )
        refs = [p for p in refs if p.name in args.only]
    if not available():
        print("casadi with the fatrop plugin is not available", file=sys.stderr)
        return 2

    import jax

    import trajrep

    trajrep.setup_application()
    print(
        f"jax {jax.__version__}, {jax.devices()[0].device_kind}; {args.rounds} paired rounds; "
        f"FATROP options {FATROP_OPTIONS}" + ("" if args.no_jit else f", JIT {JIT_OPTIONS}")
    )
    print(
        f"  {'solver':<11} {'objective':>19} {'max viol':>8} {'iters':>5} {'time s':>9} "
        f"{'ms/iter':>8} {'tr/this':>8} {'build s':>8}  status"
    )
    rows = []
    for ref in refs:
        r = run(ref, args.rounds, jit=not args.no_jit, jit_expand=args.jit_expand)
        _print_record(r)
        rows.append(r)
        if args.json:  # after every problem: a long run leaves what it has done
            tmp = args.json + ".tmp"
            with open(tmp, "w") as f:
                json.dump(rows, f, indent=1, default=float)
            os.replace(tmp, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
