"""The ``trajrep`` command line: reproduce the paper's simulations, or solve one.

Usage::

    trajrep reproduce [1|2|3|all] [--out DIR] [--samples N] [--quiet]
    trajrep solve --simulation K [--method NAME] [--samples N] [--gamma G] [--json FILE] [--quiet]

``reproduce`` writes the figures of the paper's Figs. 3-15 as PNG
(``sim1_controls.png``, ``sim1_path.png``, ...) and ``summary.json`` into
``--out``; ``solve`` prints a short table and optionally writes the same
per-simulation record as JSON. Float64 is enabled here, in :func:`main`, never
when the library is imported.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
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

DEFAULT_SAMPLES = 1000
"""Grid intervals N: ``trajrep reproduce all`` stays well within 2 minutes on 2 CPU cores."""

EULER_DECAY_PER_STEP = 0.05
"""Fixed-Δθ Euler uses Δθ = 0.05/γ: each step asks for a 5% fall of e_T, ~460 steps per
decade-10 of decay, close to the paper's ~500 steps."""

LEGENDRE_DEGREE = 12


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
    """

    name: str
    paper_class: int | None
    description: str
    control: Callable[[], trajrep.AbstractControl | None]
    solver_options: Callable[[float], dict[str, Any]] | None = None
    make_solver: Callable[[trajrep.paper.Simulation], trajrep.AbstractSolver] | None = None

    def simulation(self, k: int, samples: int) -> trajrep.paper.Simulation:
        return trajrep.paper.simulation(k, num_steps=samples, control=self.control())

    def solver(self, sim: trajrep.paper.Simulation) -> trajrep.AbstractSolver:
        if self.make_solver is not None:
            return self.make_solver(sim)
        return sim.solver(**self.solver_options(sim.gamma))


def _adaptive(gamma: float) -> dict[str, Any]:
    return {}  # ThetaFlow's defaults: Tsit5 with a PID controller, like MATLAB's ode45.


def _euler(gamma: float) -> dict[str, Any]:
    return {"theta_solver": diffrax.Euler(), "dtheta": EULER_DECAY_PER_STEP / gamma}


def _legendre() -> trajrep.AbstractControl:
    return trajrep.LegendreControl(degree=LEGENDRE_DEGREE)


METHODS: dict[str, Method] = {
    "flow": Method(
        "flow", 4, "adaptive Tsit5 θ-flow, sampled control (paper class 4)", lambda: None, _adaptive
    ),
    "euler": Method(
        "euler", 2, "fixed-Δθ explicit Euler, sampled control (class 2)", lambda: None, _euler
    ),
    "flow-legendre": Method(
        "flow-legendre",
        3,
        f"adaptive Tsit5, Legendre control of degree {LEGENDRE_DEGREE} (class 3)",
        _legendre,
        _adaptive,
    ),
    "euler-legendre": Method(
        "euler-legendre",
        1,
        f"fixed-Δθ Euler, Legendre control of degree {LEGENDRE_DEGREE} (class 1)",
        _legendre,
        _euler,
    ),
    "gauss-newton": Method(
        "gauss-newton",
        None,
        "Gauss-Newton on the instantaneous map, exact O(N) Riccati steps (K1 only)",
        lambda: None,
        make_solver=lambda sim: trajrep.GaussNewton(),
    ),
    "lm": Method(
        "lm",
        None,
        "Levenberg-Marquardt on the instantaneous map (K1 only)",
        lambda: None,
        make_solver=lambda sim: trajrep.LevenbergMarquardt(),
    ),
    "multiple-shooting": Method(
        "multiple-shooting",
        None,
        "lifted (multiple-shooting) Newton/SQP, O(N) Riccati steps, filter (K1 only)",
        lambda: None,
        make_solver=lambda sim: trajrep.MultipleShooting(),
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
    """
    ok = np.isfinite(theta) & np.isfinite(errors) & (errors > 0)
    theta, errors = theta[ok], errors[ok]
    if theta.size < 2:
        return None
    lag = np.log(errors / errors[0]) + gamma * theta
    outside = np.flatnonzero(np.abs(lag) >= 0.05)
    n = int(outside[0]) if outside.size else theta.size
    n = min(max(n, 3), theta.size)
    slope = np.polyfit(theta[:n], np.log(errors[:n]), 1)[0]
    return float(-slope)


def _number(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None  # JSON has no NaN/inf


def record(
    sim: trajrep.paper.Simulation,
    sol: trajrep.Solution,
    method: Method,
    *,
    first_call_s: float,
    solve_s: float,
    cert: trajrep.Certificate | None = None,
) -> dict[str, Any]:
    """The JSON record of one solve (the fields ``summary.json`` and ``solve --json`` share)."""
    theta, err = sol.history()
    total = err.sum(axis=1)
    tracking = np.linalg.norm(np.asarray(sol.outputs) - np.asarray(sol.desired), axis=1)
    steps = int(sol.num_steps)
    return {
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
        "max_tracking_error": _number(tracking.max()),
        "decay_rate": (
            decay_rate(theta, total, float(sim.gamma)) if method.make_solver is None else None
        ),
        "gamma": float(sim.gamma),
        "samples": int(sim.problem.grid.num_steps),
    }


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
) -> tuple[trajrep.paper.Simulation, trajrep.Solution, dict[str, Any]]:
    """Solve Simulation ``k`` twice (compile + solve, then solve) and time both.

    With ``rho > 0`` the task map gets the control penalty ``(rho/2)||u||^2``;
    with ``multistart > 1`` that many initial controls are solved as one batch
    and the best is kept. The final control is certified by an accurate
    re-integration (:func:`trajrep.certify`).

    Returns:
        ``(simulation, solution, record)``.
    """
    sim = method.simulation(k, samples)
    if gamma is not None:
        sim = dataclasses.replace(sim, gamma=gamma)
    if rho:
        problem = eqx.tree_at(lambda p: p.task.control_penalty, sim.problem, float(rho))
        sim = dataclasses.replace(sim, problem=problem)
    solver = method.solver(sim)

    def once():
        if multistart > 1:
            best, _ = trajrep.multistart(sim.problem, solver, num_starts=multistart, seed=seed)
            return jax.block_until_ready(best)
        return jax.block_until_ready(trajrep.solve(sim.problem, solver))

    progress("compiling")
    t0 = time.perf_counter()
    sol = once()
    first = time.perf_counter() - t0
    progress("solving")
    t0 = time.perf_counter()
    sol = once()
    second = time.perf_counter() - t0
    progress("certifying")
    cert = trajrep.certify(sim.problem, sol.control)
    rec = record(sim, sol, method, first_call_s=first, solve_s=second, cert=cert)
    rec["multistart"] = multistart
    return sim, sol, rec


def format_table(records: Sequence[dict[str, Any]]) -> str:
    """A plain-text table, one row per record."""
    columns = [
        ("sim", "simulation", "{}"),
        ("method", "method", "{}"),
        ("status", "status", "{}"),
        ("steps", "steps", "{}"),
        ("evals", "evaluations", "{}"),
        ("e_T(0)", "error_initial", "{:.3e}"),
        ("e_T final", "error_final", "{:.3e}"),
        ("e_T certified", "error_certified", "{:.3e}"),
        ("θ final", "theta_final", "{:.3f}"),
        ("rate", "decay_rate", "{:.3f}"),
        ("max|y-y_d|", "max_tracking_error", "{:.3e}"),
        ("compile s", "compile_s", "{:.2f}"),
        ("solve s", "solve_s", "{:.3f}"),
    ]
    rows = [[head for head, _, _ in columns]]
    for rec in records:
        rows.append(["-" if rec[key] is None else fmt.format(rec[key]) for _, key, fmt in columns])
    widths = [max(len(row[i]) for row in rows) for i in range(len(columns))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)) for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(line.rstrip() for line in lines)


# --------------------------------------------------------------------------- arguments


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):
        # One line on stderr, exit status 2 (argparse prints the whole usage otherwise).
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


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
        raise argparse.ArgumentTypeError(f"expected a number γ > 0, got {text!r}") from None
    if not (math.isfinite(g) and g > 0):
        raise argparse.ArgumentTypeError(f"γ must be a finite number > 0, got {text!r}")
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


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``trajrep``."""
    parser = _Parser(
        prog="trajrep",
        description="Trajectory reproduction and tracking by the Jacobian pseudo-inverse θ-flow.",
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

    rep = commands.add_parser(
        "reproduce",
        parents=[common],
        help="run the paper's simulations; write figures and summary.json",
        description="Run the paper's simulations (θ-flow, class 4) and write the figures "
        "of its Figs. 3-15 as PNG plus summary.json.",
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

    sol = commands.add_parser(
        "solve",
        parents=[common],
        help="solve one simulation and print a short table",
        description="Solve one of the paper's simulations and print a short table.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="methods:\n" + "\n".join(f"  {m.name:<16}{m.description}" for m in METHODS.values()),
    )
    sol.add_argument(
        "--simulation",
        type=_simulation_number,
        required=True,
        metavar="K",
        help="the paper's simulation: 1, 2 or 3",
    )
    sol.add_argument(
        "--method",
        type=_method,
        default=METHODS["flow"],
        metavar="NAME",
        help=f"one of {', '.join(METHODS)} (default flow)",
    )
    sol.add_argument(
        "--gamma", type=_gamma, default=None, metavar="G", help="decay rate γ (default: paper's)"
    )
    sol.add_argument(
        "--rho", type=_rho, default=0.0, metavar="R", help="control penalty ρ ≥ 0 (default 0)"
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
    return parser


# --------------------------------------------------------------------------- commands


def _progress_bar(total: int, quiet: bool):
    from tqdm.auto import tqdm

    return tqdm(total=total, disable=quiet, file=sys.stderr, unit="phase", leave=False)


def _reproduce(args) -> int:
    import matplotlib

    matplotlib.use("Agg")  # headless; before pyplot is imported through trajrep.plot
    import matplotlib.pyplot as plt

    from . import plot

    method = METHODS["flow"]
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    records, written = [], []
    start = time.perf_counter()
    with _progress_bar(3 * len(args.simulation), args.quiet) as bar:
        for k in args.simulation:

            def phase(name, k=k):
                bar.set_description(f"simulation {k}: {name}")
                if name == "solving":
                    bar.update()

            sim, sol, rec = run(k, method, args.samples, progress=phase)
            bar.update()
            bar.set_description(f"simulation {k}: plotting")
            rec["figures"] = []
            for name, fig in plot.figures_for(sim, sol).items():
                path = out / f"sim{k}_{name}.png"
                fig.savefig(path, dpi=100)
                plt.close(fig)
                rec["figures"].append(path.name)
            written += rec["figures"]
            records.append(rec)
            bar.update()
    summary = {
        "trajrep": trajrep.__version__,
        "method": method.name,
        "samples": args.samples,
        "wall_s": time.perf_counter() - start,
        "simulations": records,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(format_table(records))
    print(f"wrote {len(written)} figures and summary.json to {out}/")
    return 0


def _solve(args) -> int:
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
        )
        bar.update()
    print(format_table([rec]))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rec, indent=2) + "\n")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``trajrep`` console script and ``python -m trajrep``.

    Args:
        argv: the arguments (default ``sys.argv[1:]``).

    Returns:
        The exit status (0); argument errors exit with status 2.
    """
    args = build_parser().parse_args(argv)
    # The paper's errors fall by 10 decades: float32 cannot follow them.
    jax.config.update("jax_enable_x64", True)
    if args.command == "reproduce":
        return _reproduce(args)
    return _solve(args)
