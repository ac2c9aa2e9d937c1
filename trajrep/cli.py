"""The ``trajrep`` command line: reproduce the paper's simulations, or solve one.

Usage::

    trajrep reproduce [1|2|3|all] [--out DIR] [--samples N] [--quiet] [--verbose] [--no-cache]
    trajrep solve K [--method NAME] [--samples N] [--gamma G] [--rho R]
                  [--multistart K --seed S] [--json FILE] [--quiet] [--verbose] [--no-cache]
    trajrep plan [NAME | --list] [--solver NAME] [--samples N] [--json [FILE]] [--out DIR]
                 [--gif FILE [--frames K]] [--quiet] [--verbose] [--no-cache]

``reproduce`` writes the figures of the paper's Figs. 3-15 as PNG
(``sim1_controls.png``, ``sim1_path.png``, ...) and ``summary.json`` into
``--out``; ``solve`` prints a short table and optionally writes the same
per-simulation record as JSON (``trajrep solve --simulation K`` is the same as
``trajrep solve K``); ``plan`` solves one of the ready-made constrained problems
of :mod:`trajrep.planning` with :class:`trajrep.InteriorPoint` and prints a
summary, or with ``--json`` its record (:func:`plan_record`), and optionally
writes its figures (``--out``) and an animated GIF (``--gif``). The command sets
up its own process in :func:`main`
(:func:`trajrep.setup_application`: float64, XLA:CPU's small-loop threshold unless
``XLA_FLAGS`` is set, the persistent compilation cache unless ``--no-cache`` or
``TRAJREP_NO_CACHE``), never when the library is imported.

Exit status (:data:`EXIT_CODES`): 0 every solve converged, saturated or stopped at the
grid's resolution (unresolved) and passed its certificate; 1 an internal error (a
traceback); 2 a usage error, one line on stderr (a bad argument, an output path that
cannot be written, a solve that cannot fit in memory, or trajrep's input
checks rejected the problem: found before anything is solved; or a write that fails
later, e.g. on a full disk); 3 a solve did not
succeed (stalled, max_steps, theta_max, diverged); 4 a solve succeeded but its result
failed the certificate (:func:`trajrep.certify`); 5 out of memory; 130 interrupted
(SIGINT), one line on stderr. 3 wins over 4. ``plan``: 0 converged, 3 any other end
(infeasible, stalled, max_steps, diverged). Every file is written to a temporary file
beside it and renamed over it once complete: a failure or an interrupt never leaves a
file half-written, nor destroys the previous one.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import math
import os
import re
import sys
import textwrap
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import diffrax
import equinox as eqx
import jax
import numpy as np
import optax

import trajrep
from trajrep._app import ApplicationSetup, setup_application
from trajrep._cache import CacheDirectoryError
from trajrep._exported import ProgramStore
from trajrep._io import atomic_write, probe_directory
from trajrep._problem import DEFAULT_NUM_STEPS
from trajrep._solve import check_entry
from trajrep._solver._iterate import history_length


def _process_age() -> float | None:
    """Wall seconds since this process started (Linux ``/proc``; ``None`` elsewhere)."""
    try:
        with open("/proc/self/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        started = int(fields[19]) / os.sysconf("SC_CLK_TCK")  # field 22: starttime, in ticks
        return max(time.clock_gettime(time.CLOCK_BOOTTIME) - started, 0.0)
    except (OSError, ValueError, IndexError, AttributeError):
        return None


STARTUP_S = _process_age()
"""Wall seconds from the process start to this module loaded: Python and the imports of
jax, diffrax, equinox, optax and trajrep (``--verbose`` reports it)."""

DEFAULT_SAMPLES = DEFAULT_NUM_STEPS
"""Grid intervals N: ``trajrep reproduce all`` stays well within 2 minutes on 2 CPU cores."""

EULER_DECAY_PER_STEP = 0.05
"""The paper's explicit fixed-Δθ Euler uses Δθ = 0.05/γ: each step asks for a 5% fall of
e_T, ~460 steps per decade-10 of decay, close to the paper's ~500 steps."""

IMPLICIT_EULER_STEP = 1.0
"""The linearly implicit Euler classes use Δθ = 1/γ: each step is a Levenberg-Marquardt
step on the flow, which then follows its own discrete law ``e_T(0) (1 + γΔθ)^-k``."""

LEGENDRE_DEGREE = 12

GAMMA_RANGE = (1e-6, 1e6)
"""Accepted ``--gamma``. The θ-flow depends on γθ alone (every θ-scale, Δθ, θ_max, the
floor, is a multiple of 1/γ), so results do not change with γ in this range; far outside
it θ runs into float64's under- and overflow (γ = 1e300 puts θ near 1e-300)."""

EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_USAGE = 2
EXIT_UNSUCCESSFUL = 3
EXIT_UNCERTIFIED = 4
EXIT_MEMORY = 5
EXIT_INTERRUPTED = 130
EXIT_CODES = {
    EXIT_OK: "success: every solve converged, saturated or ended unresolved (at the grid's "
    "resolution), and its result passed the certificate (plan: the solve converged)",
    EXIT_INTERNAL: "an internal error (a bug: the traceback is printed; please report it)",
    EXIT_USAGE: "usage error, one line on stderr: a bad argument, an output path that cannot "
    "be written (--out, --json, --gif: checked before anything is solved; or a write that "
    "fails later, e.g. on a full disk), a solve that cannot fit in memory (--multistart, "
    "--samples), or trajrep's input checks rejected the problem (e.g. a K1-only method on "
    "Simulation 2)",
    EXIT_UNSUCCESSFUL: "a solve did not succeed: it ended stalled, max_steps, theta_max, "
    "diverged or (plan) infeasible (the table's status and stop columns, or plan's summary, say "
    "how; reproduce and plan still write their files)",
    EXIT_UNCERTIFIED: "every solve succeeded, but a result failed its certificate: its error "
    "does not survive an accurate re-integration (the table's certified column says FAIL)",
    EXIT_MEMORY: "out of memory, one line on stderr: the solve needed more memory than the "
    "device had (try a smaller --multistart or --samples)",
    EXIT_INTERRUPTED: "interrupted (Ctrl-C, SIGINT), one line on stderr; files already "
    "written are complete, none is left half-written",
}
"""The exit statuses of ``trajrep``; 3 wins over 4 when both apply."""

SUCCESSFUL = ("converged", "saturated", "unresolved")
"""The statuses that count as a success (``trajrep.Status.successful``)."""


# --------------------------------------------------------------------------- methods


@dataclasses.dataclass(frozen=True)
class Method:
    """A way to solve a paper simulation: a control representation and θ-flow options.

    Attributes:
        name: the ``--method`` name.
        paper_class: the paper's computation class (Sec. 4), 1-4.
        description: one line for ``--help``.
        control: builds the control representation (``None``: sampled, non-parametric).
        solver_options: ``gamma -> ThetaFlow`` keyword options (besides ``gamma``).
        make_solver: for methods other than the θ-flow, ``simulation -> solver``.
        k1_only: the method minimises the scalar task map K1 (a sum of squares), so it
            does not apply to Simulation 2 (the vector map K2); the solver's own
            ``check`` says so too (``tests/test_cli.py`` keeps the two in step).
    """

    name: str
    paper_class: int | None
    description: str
    control: Callable[[], trajrep.AbstractControl | None]
    solver_options: Callable[[float], dict[str, Any]] | None = None
    make_solver: Callable[[trajrep.paper.Simulation], trajrep.AbstractSolver] | None = None
    k1_only: bool = False

    @property
    def is_theta_flow(self) -> bool:
        """A θ-flow (``--gamma`` applies; the history is over θ)."""
        return self.make_solver is None

    def simulation(self, k: int, samples: int) -> trajrep.paper.Simulation:
        return trajrep.paper.simulation(k, num_steps=samples, control=self.control())

    def solver(self, sim: trajrep.paper.Simulation) -> trajrep.AbstractSolver:
        if self.make_solver is not None:
            return self.make_solver(sim)
        return sim.solver(**self.solver_options(sim.gamma))


def _adaptive(gamma: float) -> dict[str, Any]:
    return {"theta_solver": trajrep.RosenbrockW()}  # linearly implicit ROS34PW2, adaptive Δθ


def _euler(gamma: float) -> dict[str, Any]:
    # The linearly implicit Euler step with a fixed Δθ (each step an LM step on the flow).
    return {"theta_solver": trajrep.RosenbrockW("euler"), "dtheta": IMPLICIT_EULER_STEP / gamma}


def _explicit(gamma: float) -> dict[str, Any]:
    return {"theta_solver": diffrax.Tsit5()}  # the paper's ode45: adaptive explicit RK


def _explicit_euler(gamma: float) -> dict[str, Any]:
    return {"theta_solver": diffrax.Euler(), "dtheta": EULER_DECAY_PER_STEP / gamma}


def _legendre() -> trajrep.AbstractControl:
    return trajrep.LegendreControl(degree=LEGENDRE_DEGREE)


METHODS: dict[str, Method] = {
    "flow": Method(
        "flow",
        4,
        "adaptive linearly implicit θ-flow (ROS34PW2), sampled control (paper class 4)",
        lambda: None,
        _adaptive,
    ),
    "euler": Method(
        "euler",
        2,
        "fixed-Δθ linearly implicit Euler, sampled control (class 2)",
        lambda: None,
        _euler,
    ),
    "flow-legendre": Method(
        "flow-legendre",
        3,
        f"adaptive linearly implicit θ-flow, Legendre control of degree "
        f"{LEGENDRE_DEGREE} (class 3)",
        _legendre,
        _adaptive,
    ),
    "euler-legendre": Method(
        "euler-legendre",
        1,
        f"fixed-Δθ linearly implicit Euler, Legendre control of degree {LEGENDRE_DEGREE} (class 1)",
        _legendre,
        _euler,
    ),
    "flow-explicit": Method(
        "flow-explicit",
        4,
        "the paper's explicit adaptive Tsit5 (ode45) θ-flow, sampled "
        "control (class 4; stops where the flow turns stiff)",
        lambda: None,
        _explicit,
    ),
    "euler-explicit": Method(
        "euler-explicit",
        2,
        "the paper's fixed-Δθ explicit Euler, sampled control (class 2)",
        lambda: None,
        _explicit_euler,
    ),
    "gauss-newton": Method(
        "gauss-newton",
        None,
        "Gauss-Newton on the instantaneous map, exact O(N) Riccati steps",
        lambda: None,
        make_solver=lambda sim: trajrep.GaussNewton(),
        k1_only=True,
    ),
    "lm": Method(
        "lm",
        None,
        "Levenberg-Marquardt on the instantaneous map",
        lambda: None,
        make_solver=lambda sim: trajrep.LevenbergMarquardt(),
        k1_only=True,
    ),
    "multiple-shooting": Method(
        "multiple-shooting",
        None,
        "lifted (multiple-shooting) Newton/SQP, O(N) Riccati steps, filter",
        lambda: None,
        make_solver=lambda sim: trajrep.MultipleShooting(),
        k1_only=True,
    ),
    "lbfgs": Method(
        "lbfgs",
        None,
        "optax L-BFGS on trajrep's gradient in the L2 geometry",
        lambda: None,
        make_solver=lambda sim: trajrep.OptaxMinimiser(max_steps=2000),
    ),
    "adam": Method(
        "adam",
        None,
        "optax Adam on trajrep's gradient in the L2 geometry",
        lambda: None,
        make_solver=lambda sim: trajrep.OptaxMinimiser(optax.adam(1e-2), max_steps=2000),
    ),
}
"""The ``--method`` registry."""

K1_ONLY = tuple(m.name for m in METHODS.values() if m.k1_only)
"""The methods that minimise K1 only (Simulations 1 and 3)."""


# --------------------------------------------------------------------------- records


def decay_rate(theta: np.ndarray, errors: np.ndarray, gamma: float) -> float | None:
    """The realised rate ``-d log e_T / dθ`` on the exponential stretch.

    The stretch is the leading part of the history where the error follows the
    decay law (11) within 5%, ``|log(e_T/e_T(0)) + γθ| < 0.05`` (at least 3
    points); the rate is the least-squares slope of ``log e_T`` there.

    Args:
        theta: θ of the saved points, ``(H,)``.
        errors: ``e_T`` there, ``(H,)`` (for K2 the sum of the components).
        gamma: the commanded rate γ.

    Returns:
        The rate, or ``None`` where there is none to fit: fewer than 2 finite points,
        a non-finite or non-positive γ, θ all at one value, or values that overflow.
    """
    theta = np.asarray(theta, dtype=np.float64)
    errors = np.asarray(errors, dtype=np.float64)
    if not (math.isfinite(gamma) and gamma > 0):
        return None
    ok = np.isfinite(theta) & np.isfinite(errors) & (errors > 0)
    theta, errors = theta[ok], errors[ok]
    if theta.size < 2:
        return None
    with np.errstate(all="ignore"):  # overflow and underflow become inf/0/NaN: tested below
        log_e = np.log(errors / errors[0])
        lag = log_e + gamma * theta
        outside = np.flatnonzero(~(np.abs(lag) < 0.05))  # NaN counts as outside
        n = int(outside[0]) if outside.size else theta.size
        n = min(max(n, 3), theta.size)
        # The slope in θ scaled to [0, 1] (θ may be tiny or huge), closed-form least squares.
        t, y = theta[:n], log_e[:n]
        scale = float(np.max(np.abs(t)))
        if not (math.isfinite(scale) and scale > 0):
            return None
        x = t / scale
        x = x - x.mean()
        denominator = float(x @ x)
        if not (math.isfinite(denominator) and denominator > 0):
            return None
        rate = -float(x @ (y - y.mean())) / denominator / scale
    return rate if math.isfinite(rate) else None


def _number(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None  # JSON has no NaN/inf


RESULT_FIELDS = (
    "objective",
    "error_final",
    "error_final_components",
    "error_certified",
    "certified",
    "certificate_gap",
    "max_control",
    "max_tracking_error",
    "decay_rate",
)
"""The fields that describe the result; ``null`` for a diverged solve (no result)."""


def record(
    sim: trajrep.paper.Simulation,
    sol: trajrep.Solution,
    method: Method,
    *,
    first_call_s: float,
    solve_s: float,
    cert: trajrep.Certificate | None = None,
    certify_s: float | None = None,
) -> dict[str, Any]:
    """The JSON record of one solve (the fields ``summary.json`` and ``solve --json`` share).

    A diverged solve has no result: its :data:`RESULT_FIELDS` are ``None`` (``null``);
    ``status``, ``reason`` and ``message`` say what happened.
    """
    theta, err = sol.history()
    total = err.sum(axis=1)
    tracking = np.linalg.norm(np.asarray(sol.outputs) - np.asarray(sol.desired), axis=1)
    steps = int(sol.num_steps)
    rec = {
        "simulation": sim.number,
        "title": sim.title,
        "method": method.name,
        "paper_class": method.paper_class,
        "status": sol.status_name,
        "reason": sol.reason_name,
        "message": sol.message,
        "error_initial": _number(np.sum(sol.error_initial)),
        "error_initial_components": [_number(e) for e in np.asarray(sol.error_initial)],
        "objective": _number(np.sum(sol.error_final)),
        "error_final": _number(np.sum(sol.tracking_error_final)),
        "error_final_components": [_number(e) for e in np.asarray(sol.tracking_error_final)],
        "error_certified": None if cert is None else _number(np.sum(cert.error_certified)),
        "certified": None if cert is None else bool(cert.ok),
        "certificate_gap": None if cert is None else _number(cert.relative_gap),
        "max_control": _number(np.max(np.abs(np.asarray(sol.controls)))),
        "rho": float(np.asarray(sim.problem.task.control_penalty)),
        "theta_final": _number(sol.progress_final) if sol.progress_label == "theta" else None,
        "iterations": int(sol.num_steps + sol.num_rejected),
        "steps": steps,
        "rejected": int(sol.num_rejected),
        "evaluations": int(sol.num_evaluations),
        "first_call_s": first_call_s,
        "compile_s": max(first_call_s - solve_s, 0.0),
        "solve_s": solve_s,
        "solve_s_per_step": solve_s / steps if steps else None,
        "certify_s": certify_s,
        "max_tracking_error": _number(tracking.max()),
        "decay_rate": (
            decay_rate(theta, total, float(sim.gamma)) if method.is_theta_flow else None
        ),
        "gamma": float(sim.gamma),
        "samples": int(sim.problem.grid.num_steps),
    }
    if rec["status"] == "diverged":
        for key in RESULT_FIELDS:
            rec[key] = [None] * len(rec[key]) if isinstance(rec[key], list) else None
    return rec


def exit_status(records: Sequence[dict[str, Any]]) -> int:
    """The exit status of a command that produced ``records`` (see :data:`EXIT_CODES`)."""
    if any(rec["status"] not in SUCCESSFUL for rec in records):
        return EXIT_UNSUCCESSFUL
    if any(rec["certified"] is not True for rec in records):
        return EXIT_UNCERTIFIED
    return EXIT_OK


class UsageError(Exception):
    """A user error found after argument parsing (trajrep's input checks): exit status 2."""


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


def _check(k: int, method: Method, sim: trajrep.paper.Simulation, rho: float):
    """The method's solver for ``sim``, after trajrep's input checks (before anything is
    traced); a ``TypeError``/``ValueError`` of theirs becomes a :class:`UsageError` naming
    the argument at fault."""
    k1 = sim.problem.task.is_sum_of_squares
    try:
        solver = method.solver(sim)
        check_entry(sim.problem, solver)
    except (TypeError, ValueError) as exc:
        where, hint = f"Simulation {k} with --method {method.name}: ", ""
        if rho and not k1:
            where = f"argument --rho: the penalty does not apply to Simulation {k}: "
        elif method.k1_only and not k1:
            where = f"argument --method: {method.name} does not apply to Simulation {k}: "
            hint = f"; K1-only methods: {', '.join(K1_ONLY)}"
        raise UsageError(where + _one_line(exc) + hint) from None
    return solver


def prepare(
    k: int, method: Method, samples: int, gamma: float | None = None, *, rho: float = 0.0
) -> tuple[trajrep.paper.Simulation, trajrep.AbstractSolver]:
    """Simulation ``k`` and the method's solver, checked by trajrep's input checks.

    Raises:
        UsageError: the checks rejected the problem or the method (nothing is traced),
            e.g. a K1-only method on Simulation 2.
    """
    sim = method.simulation(k, samples)
    if gamma is not None:
        sim = dataclasses.replace(sim, gamma=gamma)
    if rho:
        problem = eqx.tree_at(lambda p: p.task.control_penalty, sim.problem, float(rho))
        sim = dataclasses.replace(sim, problem=problem)
    return sim, _check(k, method, sim, rho)


def run(
    k: int,
    method: Method,
    samples: int,
    gamma: float | None = None,
    progress: Callable[[str], None] = lambda phase: None,
    *,
    rho: float = 0.0,
    multistart: int = 1,
    seed: int = 0,
    programs: ProgramStore | None = None,
) -> tuple[trajrep.paper.Simulation, trajrep.Solution, dict[str, Any]]:
    """Solve Simulation ``k`` twice (compile + solve, then solve) and time both.

    With ``rho > 0`` the task map gets the control penalty ``(rho/2)||u||^2``;
    with ``multistart > 1`` that many initial controls are solved as one batch
    and the best is kept. The final control is certified by an accurate
    re-integration (:func:`trajrep.certify`), timed too (``certify_s``). With
    ``programs`` (the application's store) the solve and the certificate run as exported
    programs, traced in the first run only.

    Returns:
        ``(simulation, solution, record)``.

    Raises:
        UsageError: trajrep's input checks rejected the problem or the method
            (before anything is traced), e.g. a K1-only method on Simulation 2.
    """
    sim, solver = prepare(k, method, samples, gamma, rho=rho)

    def once():
        if multistart > 1:
            best, _ = trajrep.multistart(sim.problem, solver, num_starts=multistart, seed=seed)
            return jax.block_until_ready(best)
        if programs is not None:
            return jax.block_until_ready(programs.call(trajrep.solve, sim.problem, solver))
        return jax.block_until_ready(trajrep.solve(sim.problem, solver))

    progress("compiling")
    before = _JAX_TIMES.snapshot()
    t0 = time.perf_counter()
    sol = once()
    first = time.perf_counter() - t0
    first_parts = _JAX_TIMES.since(before)
    progress("solving")
    t0 = time.perf_counter()
    sol = once()
    second = time.perf_counter() - t0
    progress("certifying")
    t0 = time.perf_counter()
    if programs is not None:
        cert = programs.call(trajrep.certify, sim.problem, sol.control)
    else:
        cert = trajrep.certify(sim.problem, sol.control)
    cert = jax.block_until_ready(cert)
    certify_s = time.perf_counter() - t0
    rec = record(
        sim, sol, method, first_call_s=first, solve_s=second, cert=cert, certify_s=certify_s
    )
    rec["multistart"] = multistart
    rec["first_call_parts"] = first_parts
    return sim, sol, rec


class _JaxTimes:
    """JAX's own timings of tracing, lowering, XLA compilation and cache loads, summed
    (``jax.monitoring`` events; the listener is registered on first use)."""

    EVENTS: dict[str, str] = {
        "/jax/core/compile/jaxpr_trace_duration": "trace_s",
        "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
        "/jax/core/compile/backend_compile_duration": "xla_compile_s",
        "/jax/compilation_cache/cache_retrieval_time_sec": "cache_load_s",
    }

    def __init__(self):
        self.totals = dict.fromkeys(self.EVENTS.values(), 0.0)
        self.registered = False

    def _listen(self, event: str, seconds: float, **kwargs) -> None:
        key = self.EVENTS.get(event)
        if key is not None:
            self.totals[key] += seconds

    def snapshot(self) -> dict[str, float]:
        if not self.registered:
            jax.monitoring.register_event_duration_secs_listener(self._listen)
            self.registered = True
        return dict(self.totals)

    def since(self, before: dict[str, float]) -> dict[str, float]:
        return {k: self.totals[k] - before[k] for k in self.totals}


_JAX_TIMES = _JaxTimes()


def _certified(ok: bool | None) -> str:
    return "-" if ok is None else ("ok" if ok else "FAIL")


def format_table(records: Sequence[dict[str, Any]]) -> str:
    """A plain-text table, one row per record, then a note for each record that is not a
    certified success (its status and stop rule in words, or the certificate's gap).

    ``-`` marks a value that does not exist (a diverged solve has no result).
    """
    columns = [
        ("sim", "simulation", "{}"),
        ("method", "method", "{}"),
        ("status", "status", "{}"),
        ("stop", "reason", "{}"),
        ("steps", "steps", "{}"),
        ("evals", "evaluations", "{}"),
        ("e_T(0)", "error_initial", "{:.3e}"),
        ("e_T final", "error_final", "{:.3e}"),
        ("e_T certified", "error_certified", "{:.3e}"),
        ("certified", "certified", _certified),
        ("θ final", "theta_final", "{:.3f}"),
        ("rate", "decay_rate", "{:.3f}"),
        ("max|y-y_d|", "max_tracking_error", "{:.3e}"),
        ("compile s", "compile_s", "{:.2f}"),
        ("solve s", "solve_s", "{:.3f}"),
    ]

    def cell(value, fmt):
        if callable(fmt):
            return fmt(value)
        return "-" if value is None else fmt.format(value)

    rows = [[head for head, _, _ in columns]]
    for rec in records:
        rows.append([cell(rec.get(key), fmt) for _, key, fmt in columns])
    widths = [max(len(row[i]) for row in rows) for i in range(len(columns))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)) for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    for rec in records:
        who = f"simulation {rec['simulation']} ({rec['method']})"
        if rec["status"] == "diverged":
            lines.append(f"{who}: {rec['message']}; no result (shown as -)")
        elif rec["status"] not in SUCCESSFUL:
            lines.append(f"{who}: did not succeed: {rec['message']}")
        if rec["status"] != "diverged" and rec["certified"] is False:
            gap = rec.get("certificate_gap")
            gap = "not finite" if gap is None else f"{gap:.1e}"
            lines.append(
                f"{who}: certificate FAILED: e_T {cell(rec['error_final'], '{:.3e}')} on the "
                f"solver's grid, {cell(rec['error_certified'], '{:.3e}')} re-integrated "
                f"accurately (relative gap {gap}): the result does not survive re-integration"
            )
    return "\n".join(line.rstrip() for line in lines)


# --------------------------------------------------------------------------- planning


@dataclasses.dataclass(frozen=True)
class PlanSolver:
    """A solver of ``trajrep plan``: the ``--solver`` name, one line for ``--help``, and
    how to build it."""

    name: str
    description: str
    make: Callable[[], trajrep.AbstractSolver]


PLAN_SOLVERS: dict[str, PlanSolver] = {
    "interior-point": PlanSolver(
        "interior-point",
        "primal-dual interior point, Newton steps with the exact Hessian of the Lagrangian, "
        "each one O(N) Riccati sweep (trajrep.InteriorPoint())",
        lambda: trajrep.InteriorPoint(),
    ),
    "interior-point-gn": PlanSolver(
        "interior-point-gn",
        "the same with the Gauss-Newton Hessian: cheaper steps, linear convergence, so up "
        "to 1000 iterations (InteriorPoint(hessian='gauss-newton', max_steps=1000))",
        lambda: trajrep.InteriorPoint(hessian="gauss-newton", max_steps=1000),
    ),
}
"""The ``trajrep plan --solver`` registry."""


def plan_problems() -> list[dict[str, Any]]:
    """The ready-made problems of :data:`trajrep.planning.PROBLEMS`: ``name``, ``N`` (its
    default grid intervals) and ``description`` (its docstring's first line)."""
    rows = []
    for name, make in trajrep.planning.PROBLEMS.items():
        default = inspect.signature(make).parameters.get("num_steps")
        n = None if default is None or default.default is inspect.Parameter.empty else default
        doc = (inspect.getdoc(make) or "").strip().splitlines()
        rows.append(
            {
                "name": name,
                "N": None if n is None else int(n.default),
                "description": _plain(doc[0]) if doc else "",
            }
        )
    return rows


def _plain(text: str) -> str:
    """A docstring line without its reST markup: ````x```` and ``:class:`~a.b.C``` read
    ``x`` and ``C``."""
    text = re.sub(r":\w+:`~?(?:[\w.]*\.)?([^`]+)`", r"\1", text)
    return text.replace("``", "")


def format_plan_list(rows: Sequence[dict[str, Any]]) -> str:
    """One line per problem: its name, default N and description."""
    width = max(len(r["name"]) for r in rows)
    ns = [("-" if r["N"] is None else f"N = {r['N']}") for r in rows]
    n_width = max(map(len, ns))
    return "\n".join(
        f"{r['name']:<{width}}  {n:<{n_width}}  {r['description']}".rstrip()
        for r, n in zip(rows, ns, strict=True)
    )


INFLATION = {"three_obstacles": trajrep.planning.CAR_RADIUS}
"""How much of the obstacles' radii is the car's, by problem (``three_obstacles`` grows its
posts by :data:`trajrep.planning.CAR_RADIUS`; the others give their obstacles as the
constraints keep the reference point out of them): the figures fill each obstacle to its
own radius, the constraint's disc dashed around."""

GIF_FRAMES = 40
"""Frames of ``trajrep plan --gif`` (4 s at 10 frames per second, a few hundred KB)."""

PLAN_RESULT_FIELDS = ("objective", "max_violation", "violations")
"""The fields of a plan record that describe the result; ``null`` for a diverged solve."""


def plan_record(
    name: str,
    problem: trajrep.Problem,
    sol: trajrep.Solution,
    solver: PlanSolver,
    *,
    first_call_s: float,
    time_s: float,
) -> dict[str, Any]:
    """The JSON record of one ``trajrep plan`` solve.

    ``objective`` is the final e_T (``sol.error_final[0]``: running cost, control penalty
    and terminal cost); ``violations`` the largest violation of each kind on the grid
    (:meth:`trajrep.Constraints.violations` of the solution's states and controls) and
    ``max_violation`` the largest of them; ``iterations`` the accepted plus the rejected
    steps; ``time_s`` a second, compiled call and ``first_call_s`` the first (trace,
    compile and solve). ``success`` is the status's :attr:`trajrep.Status.successful`: a
    solve that did not succeed (infeasible, stalled, ...) is no plan, whatever its fields
    say. A diverged solve has no result: :data:`PLAN_RESULT_FIELDS` are ``None``.
    """
    cons = problem.constraints
    viol = {}
    if cons is not None:
        viol = {k: _number(v) for k, v in cons.violations(sol.states, sol.controls, sol.ts).items()}
    finite = [v for v in viol.values() if v is not None]
    rec = {
        "problem": name,
        "N": int(problem.grid.num_steps),
        "solver": solver.name,
        "status": sol.status_name,
        "success": bool(trajrep.Status(int(sol.status)).successful),
        "reason": sol.reason_name,
        "message": sol.message,
        "objective": _number(sol.error_final[0]),
        "max_violation": (None if len(finite) < len(viol) else max(finite, default=0.0)),
        "violations": viol,
        "iterations": int(sol.num_steps + sol.num_rejected),
        "steps": int(sol.num_steps),
        "rejected": int(sol.num_rejected),
        "time_s": time_s,
        "first_call_s": first_call_s,
        "compile_s": max(first_call_s - time_s, 0.0),
    }
    if rec["status"] == "diverged":
        for key in PLAN_RESULT_FIELDS:
            rec[key] = None
    return rec


def _g(x: float | None, fmt: str = ".3g") -> str:
    return "-" if x is None else format(x, fmt)


def format_plan(rec: dict[str, Any]) -> str:
    """The short human summary of a plan record. A solve that did not succeed shows how
    it ended and how far its end point is from feasible, never an objective."""
    who = f"{rec['problem']} (N = {rec['N']}, {rec['solver']})"
    runs = f"{rec['iterations']} iterations ({rec['steps']} steps, {rec['rejected']} rejected)"
    kinds = ", ".join(f"{k} {_g(v)}" for k, v in rec["violations"].items())
    if rec["success"]:
        lines = [
            f"{who}: {rec['status']} [{rec['reason']}] after {runs}",
            f"  objective      {_g(rec['objective'], '.10g')}",
            f"  max violation  {_g(rec['max_violation'])}" + (f" ({kinds})" if kinds else ""),
        ]
    else:
        lines = [
            f"{who}: did not succeed: {rec['status']} [{rec['reason']}] after {runs}",
            f"  {rec['message']}",
        ]
        if rec["status"] == "diverged":
            lines.append("  no result")
        elif rec["max_violation"]:
            lines.append(
                f"  no plan: the constraints are violated by {_g(rec['max_violation'])}"
                + (f" ({kinds})" if kinds else "")
            )
        else:
            lines.append("  no plan: the constraints hold, but the solve did not reach an optimum")
    lines.append(
        f"  time           solve {_seconds(rec['time_s'], 3)} (a second, compiled call), "
        f"first call {_seconds(rec['first_call_s'])} (with compilation)"
    )
    return "\n".join(lines)


# --------------------------------------------------------------------------- arguments


class _Parser(argparse.ArgumentParser):
    commands: dict[str, argparse.ArgumentParser]  # the sub-command parsers (top level only)

    def error(self, message: str):
        # One line on stderr, exit status 2 (argparse prints the whole usage otherwise).
        message = " ".join(message.split())
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


class _HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Wraps at spaces only: argparse's default breaks after hyphens ("gauss-" / "newton").

    Arguments' help is refilled; the description and epilog keep their lines, each wrapped
    on its own, a table row (``  name  text``) with its text's indent.
    """

    _ROW = re.compile(r"(\s*\S+\s{2,})(\S.*)")

    def _split_lines(self, text, width):
        text = self._whitespace_matcher.sub(" ", text).strip()
        return textwrap.wrap(text, width, break_on_hyphens=False, break_long_words=False)

    def _fill_text(self, text, width, indent):
        out = []
        for line in text.splitlines():
            row = self._ROW.fullmatch(line)
            if row:
                head, body = row.groups()
            else:
                head, body = line[: len(line) - len(line.lstrip())], line.strip()
            out.append(
                textwrap.fill(
                    body,
                    width,
                    initial_indent=indent + head,
                    subsequent_indent=indent + " " * len(head),
                    break_on_hyphens=False,
                    break_long_words=False,
                )
                if body
                else ""
            )
        return "\n".join(out)


def _table(rows: Sequence[tuple[str, str]]) -> str:
    width = max(len(name) for name, _ in rows) + 2
    return "\n".join(f"  {name:<{width}}{text}" for name, text in rows)


EXIT_EPILOG = (
    "process setup: float64; XLA:CPU's small-loop threshold raised through XLA_FLAGS "
    "unless XLA_FLAGS is already set (set it, even empty, to keep your own); JAX's "
    "persistent compilation cache in $TRAJREP_CACHE_DIR or ~/.cache/trajrep/jax, and the "
    "solves' exported programs in its exported/ subdirectory, so a second run skips "
    "compilation and tracing (both off with --no-cache or TRAJREP_NO_CACHE=1).\n\n"
    "exit status:\n" + _table([(str(code), text) for code, text in EXIT_CODES.items()])
)


def _simulation_number(text: str) -> int:
    if text.strip() not in ("1", "2", "3"):
        raise argparse.ArgumentTypeError(
            f"unknown simulation {text!r}: the paper has simulations 1, 2 and 3"
        )
    return int(text)


def _simulation_set(text: str) -> tuple[int, ...]:
    if text.strip().lower() == "all":
        return (1, 2, 3)
    try:
        return (_simulation_number(text),)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(
            f"unknown simulation {text!r}: choose 1, 2, 3 or all"
        ) from None


def _samples(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer N >= 2, got {text!r}") from None
    if n < 2:
        raise argparse.ArgumentTypeError(f"N must be at least 2, got {n}")
    return n


def _gamma(text: str) -> float:
    try:
        g = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a number γ in [{GAMMA_RANGE[0]:g}, {GAMMA_RANGE[1]:g}], got {text!r}"
        ) from None
    if not (math.isfinite(g) and g > 0):
        raise argparse.ArgumentTypeError(f"γ must be a finite number > 0, got {text!r}")
    low, high = GAMMA_RANGE
    if not low <= g <= high:
        raise argparse.ArgumentTypeError(
            f"γ must lie in [{low:g}, {high:g}], got {text!r}: the θ-flow depends on γθ only, "
            "so other values change nothing but push θ toward float64's limits"
        )
    return g


def _rho(text: str) -> float:
    try:
        r = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number ρ >= 0, got {text!r}") from None
    if not (math.isfinite(r) and r >= 0):
        raise argparse.ArgumentTypeError(f"ρ must be a finite number >= 0, got {text!r}")
    return r


def _positive_int(name: str, low: int = 1):
    def parse(text: str) -> int:
        try:
            k = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{name} expects an integer >= {low}, got {text!r}"
            ) from None
        if k < low:
            raise argparse.ArgumentTypeError(f"{name} must be >= {low}, got {k}")
        return k

    return parse


def _method(text: str) -> Method:
    try:
        return METHODS[text]
    except KeyError:
        raise argparse.ArgumentTypeError(
            f"unknown method {text!r}: choose from {', '.join(METHODS)}"
        ) from None


def _plan_name(text: str) -> str:
    if text not in trajrep.planning.PROBLEMS:
        raise argparse.ArgumentTypeError(
            f"unknown planning problem {text!r}: choose from "
            f"{', '.join(trajrep.planning.PROBLEMS)} (trajrep plan --list)"
        )
    return text


def _plan_solver(text: str) -> PlanSolver:
    try:
        return PLAN_SOLVERS[text]
    except KeyError:
        raise argparse.ArgumentTypeError(
            f"unknown solver {text!r}: choose from {', '.join(PLAN_SOLVERS)}"
        ) from None


def _add_process_options(parser: argparse.ArgumentParser, verbose_help: str) -> None:
    parser.add_argument("--quiet", action="store_true", help="no progress bar on stderr")
    parser.add_argument(
        "--no-cache",
        action="store_true",
        help="leave JAX's persistent compilation cache off (as TRAJREP_NO_CACHE=1 does)",
    )
    parser.add_argument("--verbose", action="store_true", help=verbose_help)


def _add_plan_parser(commands) -> argparse.ArgumentParser:
    problems = _table([(r["name"], f"N = {r['N']}: {r['description']}") for r in plan_problems()])
    solvers = _table([(m.name, m.description) for m in PLAN_SOLVERS.values()])
    plan = commands.add_parser(
        "plan",
        help="solve a ready-made constrained planning problem; print a summary or JSON, "
        "write figures and a GIF",
        description="Solve one of the ready-made constrained motion-planning problems of "
        "trajrep.planning (control and state bounds, obstacles, a goal pose) with the "
        "interior-point method and print a short summary: the status, the objective, the "
        "largest constraint violation on the grid (per kind: control, state, path, terminal), "
        "the iterations and the solve time (a second, compiled call). A solve that did not "
        "succeed (e.g. infeasible) is reported as no plan. Without NAME (or with --list): "
        "list the problems.",
        usage="trajrep plan [-h] [NAME | --list] [--solver NAME] [--samples N] "
        "[--json [FILE]]\n"
        "                    [--out DIR] [--gif FILE [--frames K]] [--quiet] [--verbose] "
        "[--no-cache]",
        formatter_class=_HelpFormatter,
        epilog=f"problems (NAME):\n{problems}\n\nsolvers (--solver NAME):\n{solvers}\n\n"
        "--json: the record's fields are problem, N, solver, status, success, reason, "
        "message, objective, max_violation, violations (control, state, path, terminal), "
        "iterations (steps + rejected), steps, rejected, time_s (the solve, compiled), "
        "first_call_s (with compilation), compile_s, and figures and gif (the files "
        "written).\n\n" + EXIT_EPILOG,
    )
    plan.add_argument(
        "name",
        nargs="?",
        type=_plan_name,
        default=None,
        metavar="NAME",
        help=f"the problem: {', '.join(trajrep.planning.PROBLEMS)} (none: list them)",
    )
    plan.add_argument(
        "--list", action="store_true", help="list the problems, one line each (with --json: JSON)"
    )
    plan.add_argument(
        "--solver",
        type=_plan_solver,
        default=PLAN_SOLVERS["interior-point"],
        metavar="NAME",
        help=f"one of {', '.join(PLAN_SOLVERS)} (default interior-point)",
    )
    plan.add_argument(
        "--samples",
        type=_samples,
        default=None,
        metavar="N",
        help="time-grid intervals N, N + 1 control samples (default: the problem's own, "
        "see the list)",
    )
    plan.add_argument(
        "--json",
        nargs="?",
        const="-",
        default=None,
        metavar="FILE",
        help="print the record as JSON on stdout instead of the summary; --json FILE "
        "writes it to FILE and prints the summary",
    )
    plan.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="DIR",
        help="write the figures NAME_path.png (the path among the obstacles and bounds, "
        "with the vehicle drawn along it) and NAME_controls.png (the controls and their "
        "bounds) into DIR",
    )
    plan.add_argument(
        "--gif",
        type=Path,
        default=None,
        metavar="FILE",
        help="write an animated GIF of the vehicle moving along the path",
    )
    plan.add_argument(
        "--frames",
        type=_positive_int("--frames", 2),
        default=GIF_FRAMES,
        metavar="K",
        help=f"frames of the GIF, evenly spaced in time, at 10 per second (default {GIF_FRAMES})",
    )
    _add_process_options(
        plan,
        "print where the time goes on stderr: the startup, the first call (trace + compile "
        "+ solve), the solve alone (a second, compiled call), the figures",
    )
    return plan


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``trajrep``."""
    parser = _Parser(
        prog="trajrep",
        description="Trajectory reproduction and tracking by the Jacobian pseudo-inverse θ-flow.",
        formatter_class=_HelpFormatter,
        epilog=EXIT_EPILOG,
    )
    parser.add_argument("--version", action="version", version=f"trajrep {trajrep.__version__}")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    common = _Parser(add_help=False)
    common.add_argument(
        "--samples",
        type=_samples,
        default=DEFAULT_SAMPLES,
        metavar="N",
        help=f"time-grid intervals N, N + 1 control samples (default {DEFAULT_SAMPLES})",
    )
    common.add_argument("--quiet", action="store_true", help="no progress bar on stderr")
    common.add_argument(
        "--no-cache",
        action="store_true",
        help="leave JAX's persistent compilation cache off (as TRAJREP_NO_CACHE=1 does)",
    )
    common.add_argument(
        "--verbose",
        action="store_true",
        help="print where the time goes on stderr: the startup (Python and the imports of "
        "jax and trajrep) and, per simulation, the first call (trace + compile + solve), the "
        "solve alone (a second, compiled call) and the certification",
    )

    rep = commands.add_parser(
        "reproduce",
        parents=[common],
        help="run the paper's simulations; write figures and summary.json",
        description="Run the paper's simulations (θ-flow, class 4) and write the figures "
        "of its Figs. 3-15 as PNG plus summary.json. The files are written whatever the "
        "outcome; the exit status reports any simulation that did not succeed.",
        formatter_class=_HelpFormatter,
        epilog=EXIT_EPILOG,
    )
    rep.add_argument(
        "simulation",
        nargs="?",
        default="all",
        type=_simulation_set,
        help="1, 2, 3 or all (default all)",
    )
    rep.add_argument(
        "--out", type=Path, default=Path("results"), metavar="DIR", help="default results/"
    )

    k1 = ", ".join(K1_ONLY)
    method_rows = [
        (m.name, m.description + (" [K1 only]" if m.k1_only else "")) for m in METHODS.values()
    ]
    sol = commands.add_parser(
        "solve",
        parents=[common],
        help="solve one simulation and print a short table",
        description="Solve one of the paper's simulations and print a short table: the "
        "status and the stop rule that fired, the errors, whether the result survives an "
        "accurate re-integration (certified ok/FAIL), the timings. '-' marks a value that "
        "does not exist (a diverged solve has no result).",
        usage="trajrep solve [-h] K [--method NAME] [--samples N] [--gamma G] [--rho R]\n"
        "                     [--multistart K] [--seed S] [--json FILE] [--quiet] [--verbose]\n"
        "                     [--no-cache]\n"
        "       (K = 1, 2 or 3; --simulation K is the same)",
        formatter_class=_HelpFormatter,
        epilog="methods (--method NAME):\n"
        + _table(method_rows)
        + "\n[K1 only]: minimises the scalar task map K1, so Simulations 1 and 3 only "
        "(Simulation 2 tracks with the vector map K2).\n\n" + EXIT_EPILOG,
    )
    sol.add_argument(
        "simulation",
        nargs="?",
        type=_simulation_number,
        default=None,
        metavar="K",
        help="the paper's simulation: 1, 2 or 3",
    )
    sol.add_argument(
        "--simulation",
        dest="simulation_option",
        type=_simulation_number,
        default=None,
        metavar="K",
        help="the same as the positional K",
    )
    sol.add_argument(
        "--method",
        type=_method,
        default=METHODS["flow"],
        metavar="NAME",
        help=f"one of {', '.join(METHODS)} (default flow); {k1} minimise K1: Simulations 1 "
        "and 3 only",
    )
    sol.add_argument(
        "--gamma",
        type=_gamma,
        default=None,
        metavar="G",
        help=f"decay rate γ of the θ-flow methods, in [{GAMMA_RANGE[0]:g}, {GAMMA_RANGE[1]:g}] "
        "(default: the paper's, 3 for Simulation 1, 4 for Simulations 2 and 3)",
    )
    sol.add_argument(
        "--rho",
        type=_rho,
        default=0.0,
        metavar="R",
        help="control penalty (ρ/2)||u||² on K1, ρ ≥ 0 (default 0; Simulations 1 and 3 only)",
    )
    sol.add_argument(
        "--multistart",
        type=_positive_int("--multistart"),
        default=1,
        metavar="K",
        help="solve K initial controls (u0 and seeded perturbations) as a batch, keep the best",
    )
    sol.add_argument(
        "--seed", type=_positive_int("--seed", 0), default=0, metavar="S", help="multistart seed"
    )
    sol.add_argument("--json", type=Path, default=None, metavar="FILE", help="write the record")
    plan = _add_plan_parser(commands)
    parser.commands = {"reproduce": rep, "solve": sol, "plan": plan}
    return parser


def _resolve_solve_arguments(args, sub: argparse.ArgumentParser) -> None:
    """One simulation from the positional K and ``--simulation K``; the checks that need
    several arguments. Errors go through ``sub.error`` (one line, exit status 2)."""
    positional, option = args.simulation, args.simulation_option
    if positional is None and option is None:
        sub.error("the simulation is required: trajrep solve K or --simulation K (K = 1, 2, 3)")
    if positional is not None and option is not None and positional != option:
        sub.error(
            f"argument --simulation: {option} conflicts with the positional simulation "
            f"{positional}: give one"
        )
    args.simulation = positional if positional is not None else option
    if args.gamma is not None and not args.method.is_theta_flow:
        flows = ", ".join(m.name for m in METHODS.values() if m.is_theta_flow)
        sub.error(
            f"argument --gamma: the decay rate applies to the θ-flow methods ({flows}); "
            f"--method {args.method.name} has none"
        )


def _resolve_plan_arguments(args, sub: argparse.ArgumentParser) -> None:
    """``--json NAME`` (the problem's name taken as the JSON file) means ``NAME --json``;
    the checks of the output paths. Errors go through ``sub.error`` (exit status 2)."""
    if (
        args.name is None
        and args.json not in (None, "-")
        and args.json in trajrep.planning.PROBLEMS
    ):
        args.name, args.json = args.json, "-"
    if args.list and args.name is not None:
        sub.error(f"--list lists the problems; give it without a NAME (got {args.name!r})")
    if args.name is None:
        extra = [o for o, v in (("--out", args.out), ("--gif", args.gif)) if v is not None]
        if extra:
            sub.error(
                f"argument {extra[0]}: needs a problem NAME (trajrep plan NAME {extra[0]} ...)"
            )
        return


# --------------------------------------------------------------------------- commands


def _progress_bar(total: int, quiet: bool):
    from tqdm.auto import tqdm

    return tqdm(total=total, disable=quiet, file=sys.stderr, unit="phase", leave=False)


def _say(text: str) -> None:
    """A ``--verbose`` line on stderr (through tqdm, which keeps a live bar intact)."""
    from tqdm.auto import tqdm

    tqdm.write(f"trajrep: {text}", file=sys.stderr)


def _seconds(x: float | None, digits: int = 2) -> str:
    return "?" if x is None else f"{x:.{digits}f} s"


def _startup(args, setup: ApplicationSetup) -> None:
    """``--verbose``: the startup, the process setup, and the JAX backend's initialisation
    (timed here)."""
    if not args.verbose:
        return
    _say(f"setup: {setup.describe()}")
    t0 = time.perf_counter()
    backend = jax.default_backend()
    backend_s = time.perf_counter() - t0
    _say(
        f"startup {_seconds(STARTUP_S)} (process start to the CLI loaded: Python and the "
        f"imports of jax and trajrep); jax {backend} backend initialised in "
        f"{_seconds(backend_s, 3)}"
    )


def _first_call_parts(rec: dict[str, Any]) -> str:
    parts = rec.get("first_call_parts")
    if not parts:
        return "trace + compile + solve"
    compiled = (
        f"XLA compile {_seconds(parts['xla_compile_s'])}"
        if parts["xla_compile_s"] >= parts["cache_load_s"]
        else f"loaded from the compilation cache {_seconds(parts['cache_load_s'])}"
    )
    return (
        f"trace {_seconds(parts['trace_s'])} + lower {_seconds(parts['lower_s'])} + "
        f"{compiled} + solve and the rest"
    )


def _timings(args, rec: dict[str, Any], extra: str = "") -> None:
    if args.verbose:
        _say(
            f"simulation {rec['simulation']} ({rec['method']}): first call "
            f"{_seconds(rec['first_call_s'])} ({_first_call_parts(rec)}), solve "
            f"{_seconds(rec['solve_s'], 3)} (a second, compiled call), certification "
            f"{_seconds(rec['certify_s'])} (compile + accurate re-integration){extra}"
        )


def _finish(args) -> None:
    if args.verbose:
        _say(f"total {_seconds(_process_age())} since the process started")


def _write_error(option: str, path: Path, exc: OSError) -> UsageError:
    return UsageError(f"argument {option}: cannot write {str(path)!r}: {_one_line(exc)}")


def _write(path: Path, text: str, option: str) -> None:
    """Write ``text`` to ``path`` (its directories created), replacing a previous file only
    once complete (:func:`trajrep._io.atomic_write`)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(path, "w") as f:
            f.write(text)
    except OSError as exc:
        raise _write_error(option, path, exc) from None


def _save_png(fig, path: Path, option: str) -> None:
    """``fig`` as a PNG at ``path``, replacing a previous file only once complete."""
    import matplotlib.pyplot as plt

    try:
        with atomic_write(path, "wb") as f:
            fig.savefig(f, format="png", dpi=100)
    except OSError as exc:
        raise _write_error(option, path, exc) from None
    finally:
        plt.close(fig)


def _render(plot, sim, sol, certified, out: Path, k: int) -> tuple[list[str], float]:
    """Simulation ``k``'s figures, written to ``out`` as PNG: their names and the seconds."""
    t0 = time.perf_counter()
    names = []
    for name, fig in plot.figures_for(sim, sol, certified=certified).items():
        path = out / f"sim{k}_{name}.png"
        _save_png(fig, path, "--out")
        names.append(path.name)
    return names, time.perf_counter() - t0


def _directory_error(option: str, path: Path) -> str | None:
    """Why ``path`` cannot take new files (it is created if missing), or ``None``."""
    if path.exists() and not path.is_dir():
        return f"argument {option}: {str(path)!r} is a file, expected a directory"
    try:
        probe_directory(path)
    except OSError as exc:
        return f"argument {option}: cannot write into {str(path)!r}: {_one_line(exc)}"
    return None


def _file_error(option: str, path: Path, suffix: str | None = None) -> str | None:
    """Why ``path`` cannot be written (its directory is created if missing), or ``None``."""
    if path.is_dir():
        return f"argument {option}: {str(path)!r} is a directory, expected a file name"
    if suffix is not None and path.suffix.lower() != suffix:
        return (
            f"argument {option}: {str(path)!r} must end in {suffix} (the file format is "
            f"{suffix[1:].upper()})"
        )
    parent = path.parent
    if parent.exists() and not parent.is_dir():
        return f"argument {option}: cannot write {str(path)!r}: {str(parent)!r} is a file"
    error = _directory_error(option, parent)
    if error is not None:
        return f"argument {option}: cannot write {str(path)!r}: " + error.split(": ", 1)[1]
    return None


def _check_outputs(args, sub: argparse.ArgumentParser) -> None:
    """Every output path checked before anything is solved: a directory that can take
    files (created if missing), a file name in a writable directory, a known extension.
    Errors go through ``sub.error`` (one line, exit status 2)."""
    checks = []
    if args.command == "reproduce":
        checks.append(_directory_error("--out", args.out))
    elif args.command == "solve":
        if args.json is not None:
            checks.append(_file_error("--json", args.json))
    else:
        if args.json not in (None, "-"):
            checks.append(_file_error("--json", Path(args.json)))
        if args.out is not None:
            checks.append(_directory_error("--out", args.out))
        if args.gif is not None:
            checks.append(_file_error("--gif", args.gif, ".gif"))
    for error in checks:
        if error is not None:
            sub.error(error)


def _reproduce(args) -> int:
    import concurrent.futures

    import matplotlib

    matplotlib.use("Agg")  # headless; before pyplot is imported through trajrep.plot

    from . import plot

    method = METHODS["flow"]
    out: Path = args.out  # checked (and created) by _check_outputs
    records, written = [], []
    start = time.perf_counter()
    # The figures are drawn by one thread of their own, while the next simulation solves:
    # a compiled solve runs without Python's global lock, so on two cores the two overlap.
    # Only that thread uses matplotlib.
    with (
        _progress_bar(3 * len(args.simulation), args.quiet) as bar,
        concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="trajrep-figures") as pool,
    ):
        pending = []
        try:
            for k in args.simulation:

                def phase(name, k=k):
                    bar.set_description(f"simulation {k}: {name}")
                    if name == "solving":
                        bar.update()

                sim, sol, rec = run(k, method, args.samples, progress=phase, programs=args.programs)
                bar.update()
                certified = rec.get("error_certified")
                pending.append((rec, pool.submit(_render, plot, sim, sol, certified, out, k)))
            for rec, figures in pending:
                bar.set_description(f"simulation {rec['simulation']}: plotting")
                rec["figures"], seconds = figures.result()
                _timings(args, rec, f", figures {_seconds(seconds)}")
                written += rec["figures"]
                records.append(rec)
                bar.update()
        except BaseException:
            # An interrupt or an error: the figures not yet drawn are not drawn.
            pool.shutdown(wait=False, cancel_futures=True)
            raise
    summary = {
        "trajrep": trajrep.__version__,
        "method": method.name,
        "samples": args.samples,
        "wall_s": time.perf_counter() - start,
        "exit_status": exit_status(records),
        "simulations": records,
    }
    _write(out / "summary.json", json.dumps(summary, indent=2) + "\n", "--out")
    print(format_table(records))
    print(f"wrote {len(written)} figures and summary.json to {out}/")
    return exit_status(records)


def start_bytes(
    problem: trajrep.Problem, solver: trajrep.AbstractSolver, num_steps: int | None = None
) -> int:
    """A lower bound on the memory one start of a multistart batch takes: its initial
    control (the perturbation and the start) and its :class:`trajrep.Solution` (the
    histories, the control, the trajectories), before any of the solver's working memory.

    ``num_steps``: for the same problem on a grid of ``num_steps`` intervals instead of its
    own (so that a huge grid is sized without building it; a sampled control, one row per
    node, grows with it).
    """
    grid, system = problem.grid, problem.system
    nodes = (grid.num_steps if num_steps is None else num_steps) + 1
    s = int(problem.task.num_components(system.output_dim))
    history = history_length(solver.max_steps) if hasattr(solver, "max_steps") else 1
    shape = np.shape(problem.u0)
    sampled = bool(shape) and shape[0] == grid.num_steps + 1
    control = int(np.prod(shape[1:]) * nodes if sampled else np.prod(shape))
    floats = (
        history * (1 + s)  # progress, error_history
        + 3 * control  # the perturbation, the start, the solution's control
        + nodes * (1 + system.control_dim + system.state_dim + 2 * system.output_dim)
        + 3 * s
        + 1
    )
    return floats * np.dtype(problem.u0.dtype).itemsize + 4 * 5  # and five int32 codes


def device_memory() -> tuple[int | None, str]:
    """The memory of the device a solve runs on: the bytes (``None`` where unknown) and
    its name in words: a GPU's or TPU's own, a CPU's the machine's physical memory."""
    device = jax.devices()[0]
    if device.platform != "cpu":
        stats = device.memory_stats() or {}
        limit = stats.get("bytes_limit")
        return (int(limit) if limit else None), f"{device.platform.upper()} {device.id}"
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"), "machine"
    except (OSError, ValueError, AttributeError):
        return None, "machine"


def _gib(x: float) -> str:
    return f"{x / 2**30:.3g} GiB"


def _check_memory(problem: trajrep.Problem, solver, samples: int, multistart: int) -> None:
    """Refuse a solve that cannot fit, before the grid is built: a :class:`UsageError`
    naming ``--multistart`` (or ``--samples`` for one start) when even :func:`start_bytes`
    at ``samples`` intervals times the starts exceeds the device's memory."""
    have, device = device_memory()
    each = start_bytes(problem, solver, samples)
    need = multistart * each
    if have is None or need <= have:
        return
    alone = "the start and its solution alone"
    if multistart > 1:
        raise UsageError(
            f"argument --multistart: {multistart} starts need at least {_gib(need)} "
            f"({each / 2**10:.0f} KiB each at N = {samples}: {alone}), more than the "
            f"{device}'s {_gib(have)}; at most {have // each} starts could fit, fewer with "
            "the solver's working memory"
        )
    raise UsageError(
        f"argument --samples: N = {samples} needs at least {_gib(need)} ({alone}), more than "
        f"the {device}'s {_gib(have)}"
    )


def _solve(args) -> int:
    # The input checks first: a usage error is one line, with no progress bar around it.
    # The memory a solve needs, from the problem's dimensions on a small grid (a huge one
    # would take the memory it is checked for).
    small = min(args.samples, 64)
    small, solver = prepare(args.simulation, args.method, small, args.gamma, rho=args.rho)
    _check_memory(small.problem, solver, args.samples, args.multistart)
    prepare(args.simulation, args.method, args.samples, args.gamma, rho=args.rho)
    with _progress_bar(3, args.quiet) as bar:

        def phase(name):
            bar.set_description(f"simulation {args.simulation}: {name}")
            if name in ("solving", "certifying"):
                bar.update()

        _, _, rec = run(
            args.simulation,
            args.method,
            args.samples,
            args.gamma,
            progress=phase,
            rho=args.rho,
            multistart=args.multistart,
            seed=args.seed,
            programs=args.programs,
        )
        bar.update()
    _timings(args, rec)
    print(format_table([rec]))
    if args.json is not None:
        _write(args.json, json.dumps(rec, indent=2) + "\n", "--json")
    return exit_status([rec])


def _plan_list(args) -> int:
    rows = plan_problems()
    print(json.dumps(rows, indent=2) if args.json == "-" else format_plan_list(rows))
    if args.json not in (None, "-"):
        _write(Path(args.json), json.dumps(rows, indent=2) + "\n", "--json")
    return EXIT_OK


def _plan(args) -> int:
    name, method = args.name, args.solver
    problem = trajrep.planning.problem(name, args.samples)
    solver = method.make()
    try:
        check_entry(problem, solver)
    except (TypeError, ValueError) as exc:
        raise UsageError(f"{name} with --solver {method.name}: {_one_line(exc)}") from None
    out: Path | None = args.out  # checked (and created) by _check_outputs
    drawing = out is not None or args.gif is not None
    with _progress_bar(2 + drawing, args.quiet) as bar:
        bar.set_description(f"{name}: compiling")
        before = _JAX_TIMES.snapshot()
        t0 = time.perf_counter()
        sol = jax.block_until_ready(trajrep.solve(problem, solver))
        first = time.perf_counter() - t0
        parts = _JAX_TIMES.since(before)
        bar.update()
        bar.set_description(f"{name}: solving")
        t0 = time.perf_counter()
        sol = jax.block_until_ready(trajrep.solve(problem, solver))
        second = time.perf_counter() - t0
        bar.update()
        rec = plan_record(name, problem, sol, method, first_call_s=first, time_s=second)
        rec["first_call_parts"] = parts
        rec["figures"], rec["gif"] = [], None
        if drawing:
            bar.set_description(f"{name}: plotting")
            t0 = time.perf_counter()
            rec["figures"], rec["gif"] = _plan_files(args, problem, sol)
            rec["plot_s"] = time.perf_counter() - t0
            bar.update()
    if args.verbose:
        plotted = f", figures {_seconds(rec['plot_s'])}" if drawing else ""
        _say(
            f"{name} ({method.name}): first call {_seconds(first)} ({_first_call_parts(rec)}), "
            f"solve {_seconds(second, 3)} (a second, compiled call){plotted}"
        )
    if args.json == "-":
        print(json.dumps(rec, indent=2))
    else:
        print(format_plan(rec))
        if rec["figures"]:
            print(f"wrote {len(rec['figures'])} figures to {out}/")
        if rec["gif"]:
            print(f"wrote {rec['gif']}")
        if args.json is not None:
            _write(Path(args.json), json.dumps(rec, indent=2) + "\n", "--json")
    return EXIT_OK if rec["success"] else EXIT_UNSUCCESSFUL


def _plan_files(args, problem, sol) -> tuple[list[str], str | None]:
    """Write the figures into ``--out`` and the GIF to ``--gif`` (whatever the outcome: a
    solve that did not succeed says so in the titles)."""
    import matplotlib

    matplotlib.use("Agg")  # headless; before pyplot is imported through trajrep.plot

    from . import plot

    figures, gif = [], None
    inflation = INFLATION.get(args.name, 0.0)
    if args.out is not None:
        figs = plot.planning_figures(problem, sol, name=args.name, inflation=inflation)
        for key, fig in figs.items():
            path = args.out / f"{args.name}_{key}.png"
            _save_png(fig, path, "--out")
            figures.append(path.name)
    if args.gif is not None:
        try:
            args.gif.parent.mkdir(parents=True, exist_ok=True)
            plot.save_plan_gif(
                problem, sol, args.gif, name=args.name, inflation=inflation, frames=args.frames
            )
        except OSError as exc:
            raise UsageError(
                f"argument --gif: cannot write {str(args.gif)!r}: {_one_line(exc)}"
            ) from None
        gif = str(args.gif)
    return figures, gif


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``trajrep`` console script and ``python -m trajrep``.

    Args:
        argv: the arguments (default ``sys.argv[1:]``).

    Returns:
        The exit status (:data:`EXIT_CODES`): 0 success, 3 a solve did not succeed
        (``plan``: did not converge), 4 a result failed its certificate, 5 out of memory,
        130 interrupted (the last two with one line on stderr). Usage errors (bad
        arguments, output paths that cannot be written, trajrep's input checks rejecting
        the problem) print one line on stderr and raise ``SystemExit(2)``. Called without
        ``argv`` (the console script, ``python -m trajrep``), an interrupt ends the process
        at once (``os._exit(130)``): an XLA compilation may still run on its own threads,
        and the interpreter's teardown under it can crash the process.
    """
    try:
        return _main(argv)
    except KeyboardInterrupt:
        print("trajrep: interrupted", file=sys.stderr)
        if argv is None:
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(EXIT_INTERRUPTED)
        return EXIT_INTERRUPTED
    except Exception as exc:
        if not _out_of_memory(exc):
            raise
        print(f"trajrep: out of memory: {_first_line(exc)} ({_MEMORY_HINT})", file=sys.stderr)
        return EXIT_MEMORY


def _main(argv: Sequence[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    sub = parser.commands[args.command]
    if args.command == "solve":
        _resolve_solve_arguments(args, sub)
    if args.command == "plan":
        _resolve_plan_arguments(args, sub)
    _check_outputs(args, sub)  # before anything is solved: no run lost to a bad path
    if args.command == "plan" and (args.list or args.name is None):
        try:
            return _plan_list(args)  # nothing to compute: no process setup
        except UsageError as exc:
            sub.error(str(exc))
    # Float64 (the paper's errors fall by 10 decades), XLA:CPU's loop threshold unless
    # the user set XLA_FLAGS, the compilation cache unless opted out: trajrep._app.
    try:
        setup = setup_application(cache=not args.no_cache)
    except CacheDirectoryError as exc:
        sub.error(str(exc))
    args.programs = setup.programs
    _startup(args, setup)
    try:
        command = {"reproduce": _reproduce, "solve": _solve, "plan": _plan}[args.command]
        status = command(args)
    except UsageError as exc:
        sub.error(str(exc))
    _finish(args)
    return status


_MEMORY_HINT = "try a smaller --multistart or --samples"


def _out_of_memory(exc: BaseException) -> bool:
    """Whether ``exc`` says an allocation failed: NumPy's ``MemoryError``, or XLA's
    ``RESOURCE_EXHAUSTED`` (a JAX runtime error)."""
    if isinstance(exc, MemoryError):
        return True
    return isinstance(exc, RuntimeError) and "RESOURCE_EXHAUSTED" in str(exc)


def _first_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    line = " ".join(lines[0].split()) if lines else type(exc).__name__
    return line if len(line) <= 300 else line[:297] + "..."
