"""Matplotlib figures of a solve, after the paper's Figs. 3-15, and of a planning solve.

Every figure of the paper's kind takes the :class:`trajrep.paper.Simulation`
(for the system, the title and γ) and the :class:`trajrep.Solution`, and
returns a new :class:`matplotlib.figure.Figure`; nothing is shown or saved
here (but by :func:`save_plan_gif`). The module never selects a backend, so it
works inline in notebooks; the CLI selects Agg.

The planning figures (:func:`planning_figures`, :func:`plot_plan_path`,
:func:`plot_plan_controls`, :func:`animate_plan`) take a constrained
:class:`trajrep.Problem` (its :class:`trajrep.Constraints`) and its solution:
the path in the plane of state components 0 and 1 among the obstacles and the
state bounds, with the vehicle drawn along it, and the controls within their
bounds.

A figure of one of the paper's simulations names the paper's figure it
reproduces in its title, e.g. "Simulation 3 — motion path in the XY plane
(paper Fig. 11)"; a figure the paper does not have (Simulation 1's outputs over
time, Simulation 2's path and state trajectories) names none.

The desired trajectory is drawn black, dashed and wide, under the system's
thinner solid line: where the two coincide (Simulation 2) both stay visible.

Example:
    >>> figs = trajrep.plot.figures_for(sim, sol)
    >>> figs["convergence"].savefig("convergence.png")

A custom problem can be plotted by wrapping it in a ``Simulation``:
``trajrep.paper.Simulation(0, "Kinematic car: circle", problem, gamma)``.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import matplotlib.pyplot as plt
import numpy as np
from matplotlib import patches
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.ticker import FuncFormatter

from ._constraints import AbstractObstacle, Box, Circle
from ._io import atomic_write
from ._problem import Problem
from ._solution import Solution, Status
from .paper import TITLES, Simulation
from .planning import CAR_RADIUS
from .systems import RRbarManipulator, Unicycle

__all__ = [
    "animate_plan",
    "figures_for",
    "planning_figures",
    "plot_controls",
    "plot_convergence",
    "plot_errors",
    "plot_outputs",
    "plot_path",
    "plot_plan_controls",
    "plot_plan_path",
    "plot_states_orientation",
    "plot_states_position",
    "save_plan_gif",
]

# The desired trajectory (and the decay law): black, dashed and wide, under the system's
# line, so that where the system follows it exactly (Simulation 2) the dashes show on
# both sides of the system's line.
_DESIRED = dict(color="black", linestyle="--", linewidth=3.6, zorder=2)
# The system's trajectory: solid, thinner, above the desired one.
_SYSTEM = dict(linewidth=1.6, zorder=3)
_FIGSIZE = (6.4, 4.2)

# The paper's figure each of ours reproduces, by simulation number and the name in
# figures_for (Sec. 4.2 of the paper). The paper shows Simulation 2 in Figs. 7-9 only
# (controls, state errors, convergence) and no output trajectories of Simulation 1, so
# those figures of ours have no number here.
_PAPER_FIGURES = {
    1: {"controls": 3, "path": 4, "errors": 5, "convergence": 6},
    2: {"controls": 7, "errors": 8, "convergence": 9},
    3: {
        "controls": 10,
        "path": 11,
        "errors": 12,
        "states_position": 13,
        "states_orientation": 14,
        "convergence": 15,
    },
}


@dataclasses.dataclass(frozen=True)
class _Labels:
    """Names and units of a system's controls and outputs, for axis labels."""

    controls: tuple[str, ...]
    control_units: tuple[str, ...]
    outputs: tuple[str, ...]
    output_units: tuple[str, ...]
    path_title: str


def _labels(sim: Simulation, sol: Solution) -> _Labels:
    return _system_labels(sim.problem.system, np.shape(sol.controls)[1], np.shape(sol.outputs)[1])


def _system_labels(system, m: int, r: int) -> _Labels:
    if isinstance(system, Unicycle):
        return _Labels(
            ("u1", "u2"),
            ("m/s", "rad/s"),
            ("x", "y", "heading"),
            ("m", "m", "rad"),
            "motion path in the XY plane",
        )
    if isinstance(system, RRbarManipulator):
        return _Labels(
            ("u",), ("rad/s²",), ("y1", "y2"), ("m", "m"), "end-effector path in task space"
        )
    return _Labels(
        tuple(f"u{i + 1}" for i in range(m)),
        ("",) * m,
        tuple(f"y{i + 1}" for i in range(r)),
        ("",) * r,
        "path in task space",
    )


def _with_unit(name: str, unit: str) -> str:
    return f"{name} [{unit}]" if unit else name


def _prefix(sim: Simulation) -> str:
    # "Simulation 3: unicycle, ..." -> "Simulation 3"; a custom title keeps its head.
    return sim.title.split(":")[0]


def _paper_figure(sim: Simulation, name: str) -> int | None:
    """The number of the paper's figure that figure ``name`` of ``sim`` reproduces, or
    ``None`` (no counterpart, or not one of the paper's simulations)."""
    if TITLES.get(sim.number) != sim.title:
        return None
    return _PAPER_FIGURES.get(sim.number, {}).get(name)


def _title(sim: Simulation, what: str, name: str) -> str:
    """``"Simulation 2 — control functions (paper Fig. 7)"``."""
    number = _paper_figure(sim, name)
    return f"{_prefix(sim)} — {what}" + (f" (paper Fig. {number})" if number else "")


def _stacked(n: int, title: str) -> tuple[Figure, np.ndarray]:
    fig, axes = plt.subplots(n, 1, sharex=True, squeeze=False, figsize=(6.4, 1.2 + 1.6 * n))
    fig.suptitle(title)
    return fig, axes[:, 0]


def _small_numbers(ax) -> None:
    # Errors of 1e-4 and 1e-5 get one "×10⁻⁴" over the axis instead of "0.00005" labels.
    ax.ticklabel_format(axis="y", style="sci", scilimits=(-3, 4), useMathText=True)


def plot_controls(sim: Simulation, sol: Solution) -> Figure:
    """The resultant control functions u(t), with u_0 dotted (paper Figs. 3, 7, 10)."""
    lab = _labels(sim, sol)
    ts, us = np.asarray(sol.ts), np.asarray(sol.controls)
    # The initial control u_0 for reference: the flow's starting point (13).
    u0 = np.asarray(sim.problem.control_values(sim.problem.u0))
    fig, axes = _stacked(us.shape[1], _title(sim, "control functions", "controls"))
    for i, ax in enumerate(axes):
        (initial,) = ax.plot(ts, u0[:, i], color="0.45", linestyle=":", linewidth=1.6,
                             zorder=2, label="initial control $u_0$")  # fmt: skip
        (final,) = ax.plot(ts, us[:, i], color=f"C{i}", linewidth=1.8, zorder=3,
                           label="resultant control")  # fmt: skip
        ax.set_ylabel(_with_unit(lab.controls[i], lab.control_units[i]))
        ax.grid(alpha=0.3)
        ax.legend(handles=[final, initial], loc="best", fontsize="small")
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    return fig


def plot_path(sim: Simulation, sol: Solution) -> Figure:
    """The path of the first two outputs with the desired one dashed (Figs. 4, 11).

    The system's line lies above the desired one; its start (filled circle) and end
    (open square) lie above the desired start (large open diamond), nested where they
    coincide. The legend sits outside the axes, right of the data.
    """
    lab = _labels(sim, sol)
    ys, yd = np.asarray(sol.outputs), np.asarray(sol.desired)
    fig, ax = plt.subplots(figsize=(7.4, 5.0))
    (desired,) = ax.plot(yd[:, 0], yd[:, 1], label="desired $y_d$", **_DESIRED)
    (system,) = ax.plot(ys[:, 0], ys[:, 1], color="C0", label="system $y$", **_SYSTEM)
    # Open markers, smaller ones above larger ones: nested, all visible, where they meet.
    point = dict(linestyle="none", mfc="none")
    (desired_start,) = ax.plot(*yd[0, :2], "D", ms=15, mec="black", mew=1.5, zorder=4,
                               label="desired start", **point)  # fmt: skip
    (end,) = ax.plot(*ys[-1, :2], "s", ms=8.5, mec="C3", mew=2, zorder=5,
                     label="system end", **point)  # fmt: skip
    (start,) = ax.plot(*ys[0, :2], "o", ms=5.5, color="C0", mfc="C0", zorder=6,
                       linestyle="none", label="system start")  # fmt: skip
    ax.set_xlabel(_with_unit(lab.outputs[0], lab.output_units[0]))
    ax.set_ylabel(_with_unit(lab.outputs[1], lab.output_units[1]))
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(handles=[system, desired, start, end, desired_start], loc="upper left",
              bbox_to_anchor=(1.03, 1.0), borderaxespad=0.0, fontsize="small")  # fmt: skip
    ax.set_title(_title(sim, lab.path_title, "path"))
    fig.tight_layout()
    return fig


def plot_errors(sim: Simulation, sol: Solution) -> Figure:
    """The output (or state) errors ``y(t) - y_d(t)`` (Figs. 5, 8, 12)."""
    lab = _labels(sim, sol)
    ts = np.asarray(sol.ts)
    err = np.asarray(sol.outputs) - np.asarray(sol.desired)
    kind = "state" if isinstance(sim.problem.system, Unicycle) else "output"
    fig, axes = _stacked(err.shape[1], _title(sim, f"{kind} errors", "errors"))
    for i, ax in enumerate(axes):
        name = lab.outputs[i]
        ax.plot(ts, err[:, i], color=f"C{i}", linewidth=1.6, label=f"{name} − {name}$_d$")
        ax.axhline(0.0, color="gray", linewidth=0.8)
        ax.set_ylabel(_with_unit(f"Δ{name}", lab.output_units[i]))
        ax.grid(alpha=0.3)
        _small_numbers(ax)
        ax.legend(loc="best", fontsize="small")
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    return fig


def _against_desired(sim: Simulation, sol: Solution, indices, what: str, name: str) -> Figure:
    lab = _labels(sim, sol)
    ts, ys, yd = np.asarray(sol.ts), np.asarray(sol.outputs), np.asarray(sol.desired)
    fig, axes = _stacked(len(indices), _title(sim, what, name))
    for ax, i in zip(axes, indices, strict=True):
        out = lab.outputs[i]
        (desired,) = ax.plot(ts, yd[:, i], label=f"{out}$_d$ (desired)", **_DESIRED)
        (system,) = ax.plot(ts, ys[:, i], color=f"C{i}", label=out, **_SYSTEM)
        ax.set_ylabel(_with_unit(out, lab.output_units[i]))
        ax.grid(alpha=0.3)
        ax.legend(handles=[system, desired], loc="best", fontsize="small")
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    return fig


def plot_states_position(sim: Simulation, sol: Solution) -> Figure:
    """Unicycle positions x(t), y(t) against the desired ones (Fig. 13)."""
    return _against_desired(sim, sol, (0, 1), "state trajectories, position", "states_position")


def plot_states_orientation(sim: Simulation, sol: Solution) -> Figure:
    """Unicycle heading against the desired one (Fig. 14)."""
    return _against_desired(sim, sol, (2,), "state trajectories, orientation", "states_orientation")


def plot_outputs(sim: Simulation, sol: Solution) -> Figure:
    """Every output y_i(t) against y_d,i(t) (the RR̄ analogue of Figs. 13-14)."""
    r = np.shape(sol.outputs)[1]
    return _against_desired(sim, sol, tuple(range(r)), "output trajectories", "outputs")


def _readable_log_y(ax) -> None:
    """Plain-number labels on a log y axis that shows few powers of ten.

    Matplotlib labels the minor ticks of an axis under a decade "4×10⁰, 3×10⁰, 2×10⁰",
    and labels only one or two powers of ten of an axis a little over a decade or two.
    Such an axis reads "4, 3, 2" here: every minor tick is labelled under half a
    decade, else those at 1, 2, 3, 5 or, past a decade, 1, 2, 5 times a power of ten;
    where fewer than two of those are in view, the limits widen to the next ones. An
    axis with two powers of ten in view gets this only where its numbers are short in
    plain form (0.001 to 10⁴); one with three or more keeps matplotlib's decades.
    """
    lo, hi = ax.get_ylim()
    if not (0.0 < lo < hi and math.isfinite(hi)):
        return
    powers = range(math.floor(math.log10(lo)), math.ceil(math.log10(hi)) + 1)
    visible = sum(lo <= 10.0**k <= hi for k in powers)
    if visible >= 3 or (visible == 2 and not (1e-3 <= lo and hi < 1e4)):
        return  # matplotlib's decades read well
    span = math.log10(hi / lo)
    keep = set(range(1, 10)) if span <= 0.5 else {1, 2, 3, 5} if span <= 1 else {1, 2, 5}

    def mantissa(v: float) -> tuple[int, float]:
        e = math.floor(math.log10(v) + 1e-9)
        return e, v / 10.0**e

    def label(v, _pos=None) -> str:
        if v <= 0:
            return ""
        m = mantissa(v)[1]
        return f"{v:.3g}" if abs(m - round(m)) < 1e-6 and round(m) in keep else ""

    labelled = [k * 10.0**e for e in powers for k in keep]
    if sum(lo <= v <= hi for v in labelled) < 2:  # widen to the labelled ticks around
        e, m = mantissa(lo)
        lo_new = 10.0**e * max(k for k in keep | {1} if k <= m + 1e-9)
        e, m = mantissa(hi)
        above = [k for k in sorted(keep) if k >= m - 1e-9]
        hi_new = 10.0**e * above[0] if above else 10.0 ** (e + 1)
        ax.set_ylim(min(lo, lo_new), max(hi, hi_new))
    fmt = FuncFormatter(label)
    ax.yaxis.set_major_formatter(fmt)
    ax.yaxis.set_minor_formatter(fmt)


def plot_convergence(
    sim: Simulation, sol: Solution, gamma: float | None = None, certified: float | None = None
) -> Figure:
    """``e_T`` against θ on a log axis with the decay law ``e_T(0) e^{-γθ}`` (11).

    For the vector map K2 each component and their sum are drawn (Figs. 6, 9, 15). A
    dotted vertical line marks where the error leaves the law (by more than 0.1 in log
    units), the title says how the flow ended and by which rule, and ``certified`` (the
    tracking error of the final control re-integrated accurately, :func:`trajrep.certify`)
    is drawn beside the discrete one at the end. A range of few decades gets
    plain-number tick labels ("0.05, 0.1, 0.2", not "4×10⁰, 3×10⁰").

    Args:
        sim: the simulation.
        sol: its solution.
        gamma: the γ the solve used (default ``sim.gamma``).
        certified: the certified final error, if known.
    """
    gamma = sim.gamma if gamma is None else gamma
    lab = _labels(sim, sol)
    theta, err = sol.history()
    total = err.sum(axis=1)
    fig, ax = plt.subplots(figsize=_FIGSIZE)
    if err.shape[1] > 1:
        for i in range(err.shape[1]):
            name = lab.outputs[i] if i < len(lab.outputs) else str(i + 1)
            ax.semilogy(theta, err[:, i], color=f"C{i}", linewidth=1.2, zorder=3,
                        label=f"$e_{{T,{i + 1}}}$ ({name})")  # fmt: skip
        ax.semilogy(theta, total, color="C3", linewidth=1.6, marker=".", markersize=4, zorder=4,
                    label=r"$\sum_i e_{T,i}$")  # fmt: skip
    else:
        ax.semilogy(theta, total, color="C0", linewidth=1.6, marker=".", markersize=4, zorder=4,
                    label="$e_T$")  # fmt: skip
    # The law: listed after e_T in the legend, drawn under it (zorder).
    grid = np.linspace(0.0, float(theta[-1]) if theta.size else 1.0, 200)
    ax.semilogy(
        grid,
        total[0] * np.exp(-gamma * grid),
        label=rf"$e_T(0)\,e^{{-{gamma:g}\theta}}$",
        **_DESIRED,
    )
    if theta.size > 1 and total[0] > 0:
        with np.errstate(divide="ignore", invalid="ignore"):
            lag = np.log(total / total[0]) + gamma * theta
        off = np.flatnonzero(~(lag <= 0.1))
        if off.size:
            ax.axvline(theta[off[0]], color="0.4", linestyle=":", linewidth=1.2,
                       label=f"leaves the law (θ = {theta[off[0]]:.2f})")  # fmt: skip
    if certified is not None and theta.size:
        ax.semilogy([theta[-1]], [certified], marker="x", color="k", markersize=9, mew=1.5,
                    linestyle="none", zorder=5, label=f"certified {certified:.3g}")  # fmt: skip
    ax.set_xlabel("θ [-]")
    ax.set_ylabel("$e_T$ (log scale)")
    ax.grid(alpha=0.3, which="both")
    _readable_log_y(ax)
    ax.legend(loc="best", fontsize="small")
    ax.set_title(
        _title(sim, "algorithm convergence", "convergence")
        + f"\nγ = {gamma:g}, {sol.status_name}: {sol.reason_name}",
        fontsize="medium",
    )
    fig.tight_layout()
    return fig


def figures_for(
    sim: Simulation, sol: Solution, gamma: float | None = None, certified: float | None = None
) -> dict[str, Figure]:
    """All figures of a solve, by name (``controls``, ``path``, ``errors``, ...);
    ``certified`` goes to :func:`plot_convergence`.

    The unicycle gets ``states_position`` and ``states_orientation`` (Figs.
    13-14); other systems get ``outputs``; ``path`` needs two outputs. Each title
    names the paper's figure it reproduces, where the paper has one.
    """
    figs = {"controls": plot_controls(sim, sol)}
    if np.shape(sol.outputs)[1] >= 2:
        figs["path"] = plot_path(sim, sol)
    figs["errors"] = plot_errors(sim, sol)
    if isinstance(sim.problem.system, Unicycle):
        figs["states_position"] = plot_states_position(sim, sol)
        figs["states_orientation"] = plot_states_orientation(sim, sol)
    else:
        figs["outputs"] = plot_outputs(sim, sol)
    figs["convergence"] = plot_convergence(sim, sol, gamma, certified)
    return figs


# --------------------------------------------------------------------------- planning

# Obstacles grey and filled; bounds dashed, the region outside them shaded; the vehicle's
# footprint an open circle with a heading tick, in the path's colour.
_OBSTACLE = dict(facecolor="0.6", edgecolor="0.3", alpha=0.6, linewidth=1.0, zorder=1)
_BOUND = dict(color="0.3", linestyle="--", linewidth=1.2, zorder=1.5)
_OUTSIDE = dict(color="0.88", zorder=0, linewidth=0)
_MARGIN = dict(facecolor="none", edgecolor="0.35", linestyle="--", linewidth=1.0, zorder=1.1)
_FOOTPRINT = dict(facecolor="none", edgecolor="C0", linewidth=1.0, alpha=0.75, zorder=4)
_LEGEND = dict(loc="upper left", bbox_to_anchor=(1.03, 1.0), borderaxespad=0.0, fontsize="small")
FOOTPRINTS = 12
"""How many footprints of the vehicle :func:`plot_plan_path` draws along the path."""


def _successful(sol: Solution) -> bool:
    return Status(int(np.asarray(sol.status))).successful


def _plan_title(name: str | None, what: str, sol: Solution) -> str:
    """``"three_obstacles — path in the XY plane"`` and a line on how the solve ended: a
    solve that did not succeed is marked as not a plan."""
    n = np.shape(sol.controls)[0] - 1
    if _successful(sol):
        end = f"{sol.status_name}, objective {float(np.asarray(sol.error_final)[0]):.6g}"
    else:
        end = f"{sol.status_name}: not a plan"
    return f"{name or 'Planning problem'} — {what}\nN = {n}, {end}"


def _position_labels(system) -> tuple[str, str]:
    if isinstance(system, Unicycle):
        return "x [m]", "y [m]"
    return "q1", "q2"


def _heading_index(system) -> int | None:
    """The state component that is the vehicle's heading (the unicycle's third), if any."""
    return 2 if isinstance(system, Unicycle) else None


def _plane(ob: AbstractObstacle) -> bool | None:
    """Whether the obstacle lives in the plane of state components (0, 1): ``False`` as
    given, ``True`` swapped (indices ``(1, 0)``), ``None`` in another plane (not drawn)."""
    return {(0, 1): False, (1, 0): True}.get(tuple(ob.indices))


def _obstacle_extent(ob: AbstractObstacle) -> np.ndarray | None:
    """``[[xmin, ymin], [xmax, ymax]]`` of the region the obstacle keeps out, if known."""
    swap = _plane(ob)
    if swap is None:
        return None
    c = np.asarray(ob.center, float)[::-1] if swap else np.asarray(ob.center, float)
    if isinstance(ob, Circle):
        centres, radii = _circles(ob, swap)
        return np.stack([(centres - radii[:, None]).min(0), (centres + radii[:, None]).max(0)])
    if isinstance(ob, Box):
        h = np.asarray(ob.half_size, float)
        half = (h[::-1] if swap else h) * 2.0 ** (1.0 / ob.power)
        return np.stack([c - half, c + half])
    return None


def _circles(ob: Circle, swap: bool) -> tuple[np.ndarray, np.ndarray]:
    """The centres ``(k, 2)`` and radii ``(k,)`` of a :class:`Circle` (one, or a vectorised
    block of ``k``), in the plane's order."""
    centres = np.atleast_2d(np.asarray(ob.center, float))
    centres = centres[:, ::-1] if swap else centres
    radii = np.broadcast_to(np.asarray(ob.radius, float), centres.shape[:1])
    return centres, radii


def _draw_obstacle(ax, ob: AbstractObstacle, state_dim: int, limits, inflation: float) -> list:
    """Draw one obstacle: a :class:`Circle` as its disc (or discs), a :class:`Box` as its rectangle
    with the smooth boundary that is imposed (dotted, just outside the corners), any other
    obstacle as the filled region where its value is positive. The filled artists have
    ``gid="obstacle"``; obstacles in another plane are skipped. A circle whose radius
    includes the vehicle's (``inflation > 0``) is filled to its own radius, the constraint's
    disc dashed around it (``gid="obstacle_margin"``)."""
    swap = _plane(ob)
    if swap is None:
        return []
    if isinstance(ob, Circle):  # one disc, or a vectorised block of them: one patch each
        drawn = []
        for c, r in zip(*_circles(ob, swap), strict=True):
            if 0 < inflation < r:
                drawn.append(ax.add_patch(patches.Circle(c, r, gid="obstacle_margin", **_MARGIN)))
                r = r - inflation
            drawn.append(ax.add_patch(patches.Circle(c, r, gid="obstacle", **_OBSTACLE)))
        return drawn
    c = np.asarray(ob.center, float)
    c = c[::-1] if swap else c
    if isinstance(ob, Box):
        h = np.asarray(ob.half_size, float)
        h = h[::-1] if swap else h
        box = patches.Rectangle(c - h, 2 * h[0], 2 * h[1], gid="obstacle", **_OBSTACLE)
        ax.add_patch(box)
        # The superellipse sum |x_i / (s h_i)|^p = 1 the constraint keeps the path out of.
        a = np.linspace(0.0, 2 * np.pi, 361)
        e = 2.0 / ob.power
        s = 2.0 ** (1.0 / ob.power)
        x = c[0] + s * h[0] * np.sign(np.cos(a)) * np.abs(np.cos(a)) ** e
        y = c[1] + s * h[1] * np.sign(np.sin(a)) * np.abs(np.sin(a)) ** e
        (edge,) = ax.plot(x, y, color="0.3", linestyle=":", linewidth=1.0, zorder=1.2,
                          gid="obstacle_boundary")  # fmt: skip
        return [box, edge]
    # Another obstacle: its region {value > 0} on a grid over the view.
    (x0, x1), (y0, y1) = limits
    X, Y = np.meshgrid(np.linspace(x0, x1, 200), np.linspace(y0, y1, 200))
    Q = np.zeros((X.size, state_dim))
    Q[:, 0], Q[:, 1] = X.ravel(), Y.ravel()
    V = np.asarray(jax.vmap(ob)(Q)).reshape(X.shape)
    region = ax.contourf(X, Y, V, levels=[0.0, np.inf], colors=[_OBSTACLE["facecolor"]],
                         alpha=_OBSTACLE["alpha"], zorder=1)  # fmt: skip
    region.set_gid("obstacle")
    return [region]


def _plan_limits(problem: Problem, sol: Solution, radius: float) -> np.ndarray:
    """The view ``[[xmin, xmax], [ymin, ymax]]``: the path with the vehicle, the start,
    the goal, the obstacles and the finite state bounds, with a margin."""
    cons = problem.constraints
    xy = np.asarray(sol.states, float)[:, :2]
    pts = [xy - radius, xy + radius, np.asarray(problem.q0, float)[None, :2]]
    if isinstance(problem.system, Unicycle):
        pts.append(np.asarray(sol.desired, float)[:, :2])
    if cons is not None:
        if cons.goal is not None:
            pts.append(np.asarray(cons.goal, float)[None, :2])
        pts += [e for e in map(_obstacle_extent, cons.obstacles) if e is not None]
        for bound in (cons.q_lower, cons.q_upper):
            b = np.asarray(bound, float)[:2]
            pts.append(np.where(np.isfinite(b), b, xy[0])[None])
    pts = np.concatenate([np.asarray(p, float).reshape(-1, 2) for p in pts])
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = np.maximum(0.06 * (hi - lo).max(), 0.05)
    return np.stack([lo - pad, hi + pad], axis=1)


def _plan_figure(problem: Problem, sol: Solution, radius: float, height: float):
    """A figure whose axes fit the view ``lims`` at equal aspect with ``height`` inches
    (its width between ``0.6 height`` and ``1.8 height``), the legend outside on the right;
    ``(fig, ax, lims)``. Constrained layout keeps the legend in."""
    lims = _plan_limits(problem, sol, radius)
    ratio = float(np.clip(np.ptp(lims[0]) / np.ptp(lims[1]), 0.6, 1.8))
    size = (height * ratio + 0.8 + 0.6 * height, height + 0.9)  # axes, labels, legend
    fig, ax = plt.subplots(figsize=size, layout="constrained")
    return fig, ax, lims


def _plan_scene(ax, problem: Problem, lims, sol: Solution, inflation: float) -> list:
    """The static part of the path figure and of the animation: the state bounds (dashed,
    the outside shaded), the obstacles, the desired path (if it moves), the start and the
    goal; the limits ``lims`` and the equal aspect. Returns the legend handles."""
    cons = problem.constraints
    handles = []
    if cons is not None:
        lower, upper = np.asarray(cons.q_lower, float), np.asarray(cons.q_upper, float)
        bound = None
        for i, (line, span, (l0, l1)) in enumerate(
            ((ax.axvline, ax.axvspan, lims[0]), (ax.axhline, ax.axhspan, lims[1]))
        ):
            if np.isfinite(lower[i]):
                bound = line(lower[i], gid="state_bound", **_BOUND)
                span(l0, lower[i], **_OUTSIDE)
            if np.isfinite(upper[i]):
                bound = line(upper[i], gid="state_bound", **_BOUND)
                span(upper[i], l1, **_OUTSIDE)
        if bound is not None:
            bound.set_label("state bounds")
            handles.append(bound)
        drawn = [
            a
            for ob in cons.obstacles
            for a in _draw_obstacle(ax, ob, problem.system.state_dim, lims, inflation)
        ]
        if drawn:
            handles.append(patches.Patch(label="obstacles", **_OBSTACLE))
        if any(a.get_gid() == "obstacle_margin" for a in drawn):
            handles.append(patches.Patch(label="obstacle + vehicle radius", **_MARGIN))
        if any(isinstance(ob, Box) for ob in cons.obstacles):
            handles.append(Line2D([], [], color="0.3", linestyle=":", label="imposed box boundary"))
    if isinstance(problem.system, Unicycle):
        yd = np.asarray(sol.desired, float)
        if np.ptp(yd[:, :2], axis=0).max() > 0:
            (desired,) = ax.plot(yd[:, 0], yd[:, 1], label="desired $y_d$", **_DESIRED)
            handles.append(desired)
    q0 = np.asarray(problem.q0, float)
    (start,) = ax.plot(q0[0], q0[1], "o", ms=8, color="C2", linestyle="none", zorder=6,
                       label="start")  # fmt: skip
    handles.append(start)
    if cons is not None and cons.goal is not None and {0, 1} <= set(cons.goal_indices):
        g = np.asarray(cons.goal, float)
        (goal,) = ax.plot(g[0], g[1], "*", ms=15, color="C3", mec="k", mew=0.6, linestyle="none",
                          zorder=6, label="goal")  # fmt: skip
        handles.append(goal)
    ax.set_xlim(*lims[0])
    ax.set_ylim(*lims[1])
    ax.set_aspect("equal", adjustable="box")
    xlabel, ylabel = _position_labels(problem.system)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    return handles


def _vehicle(ax, xy, heading, radius: float, tick_color=None, **style):
    """One footprint: a circle of ``radius`` and, where the state has a heading, a tick
    from the centre to the rim in the heading's direction."""
    disc = patches.Circle(xy, radius, gid="footprint", **(_FOOTPRINT | style))
    ax.add_patch(disc)
    tick = None
    if heading is not None:
        tip = np.asarray(xy) + radius * np.array([np.cos(heading), np.sin(heading)])
        color = disc.get_edgecolor() if tick_color is None else tick_color
        (tick,) = ax.plot(*np.stack([xy, tip]).T, color=color, linewidth=1.4, zorder=4.5,
                          gid="heading")  # fmt: skip
    return disc, tick


def _footprint_nodes(xy: np.ndarray, count: int) -> np.ndarray:
    """``count`` nodes evenly spaced along the path's arc length (the first and the last
    among them), fewer where they coincide; by index on a path that does not move."""
    if count <= 0:
        return np.zeros(0, int)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    if not s[-1] > 0:
        return np.unique(np.linspace(0, len(xy) - 1, count).round().astype(int))
    k = np.searchsorted(s, np.linspace(0.0, s[-1], count))
    return np.unique(np.clip(k, 0, len(xy) - 1))


def plot_plan_path(
    problem: Problem,
    sol: Solution,
    *,
    name: str | None = None,
    radius: float = CAR_RADIUS,
    footprints: int = FOOTPRINTS,
    inflation: float = 0.0,
) -> Figure:
    """The path in the plane of state components 0 and 1 among the constraints.

    The obstacles are filled grey (a :class:`~trajrep.Circle` as its disc, a
    :class:`~trajrep.Box` as its rectangle, with the smooth boundary that is imposed
    dotted); the finite state bounds of components 0 and 1 are dashed, the region outside
    them shaded; the path's nodes are dots, and the vehicle is drawn at ``footprints``
    nodes evenly spaced along it (by arc length): a circle of ``radius`` (the car's,
    :data:`trajrep.planning.CAR_RADIUS`) with a tick in its heading (the unicycle's state
    component 2). The start is a green
    dot, the goal a red star, the end an open square; a desired path that moves
    (Simulation 3's circle) is dashed. The title says how the solve ended, and marks one
    that did not succeed as not a plan.

    Args:
        problem: the constrained problem (its ``constraints`` may be ``None``).
        sol: its solution.
        name: the problem's name for the title (e.g. ``"three_obstacles"``).
        radius: the vehicle's radius.
        footprints: how many footprints to draw (0: none).
        inflation: how much of each :class:`~trajrep.Circle`'s radius is the vehicle's
            (the ready-made problems of :mod:`trajrep.planning` inflate their obstacles by
            :data:`~trajrep.planning.CAR_RADIUS`): the obstacle is then filled to its own
            radius and the constraint's disc, which the vehicle's centre keeps out of, is
            dashed around it. 0 (default): the constraint's disc is filled.
    """
    fig, ax, lims = _plan_figure(problem, sol, radius, 4.2)
    handles = _plan_scene(ax, problem, lims, sol, inflation)
    q = np.asarray(sol.states, float)
    (path,) = ax.plot(q[:, 0], q[:, 1], color="C0", marker=".", markersize=3.5,
                      label="path (nodes)", **_SYSTEM)  # fmt: skip
    h = _heading_index(problem.system)
    for k in _footprint_nodes(q[:, :2], footprints):
        _vehicle(ax, q[k, :2], None if h is None else q[k, h], radius)
    (end,) = ax.plot(q[-1, 0], q[-1, 1], "s", ms=8.5, mec="C3", mfc="none", mew=2,
                     linestyle="none", zorder=5, label="end")  # fmt: skip
    vehicle = Line2D([], [], marker="o", ms=9, mfc="none", mec="C0", linestyle="none",
                     label=f"vehicle, radius {radius:g}")  # fmt: skip
    handles = [path, *([vehicle] if footprints else []), *handles, end]
    ax.legend(handles=handles, **_LEGEND)
    lab = _system_labels(problem.system, np.shape(sol.controls)[1], np.shape(sol.outputs)[1])
    ax.set_title(_plan_title(name, lab.path_title, sol), fontsize="medium")
    return fig


def plot_plan_controls(problem: Problem, sol: Solution, *, name: str | None = None) -> Figure:
    """The controls over time, one panel per channel, the finite bounds dashed and the
    initial control ``u_0`` dotted; the legends sit outside the axes."""
    ts, us = np.asarray(sol.ts), np.asarray(sol.controls)
    lab = _system_labels(problem.system, us.shape[1], np.shape(sol.outputs)[1])
    u0 = np.asarray(problem.control_values(problem.u0))
    cons = problem.constraints
    m = us.shape[1]
    fig, axes = plt.subplots(m, 1, sharex=True, squeeze=False, figsize=(7.4, 1.4 + 1.7 * m))
    fig.suptitle(_plan_title(name, "control functions", sol), fontsize="medium")
    for i, ax in enumerate(axes[:, 0]):
        (initial,) = ax.plot(ts, u0[:, i], color="0.45", linestyle=":", linewidth=1.6,
                             zorder=2, label="initial control $u_0$")  # fmt: skip
        (final,) = ax.plot(ts, us[:, i], color=f"C{i}", linewidth=1.8, zorder=3,
                           label="resultant control")  # fmt: skip
        handles = [final, initial]
        if cons is not None:
            finite = [b for b in (cons.u_lower[i], cons.u_upper[i]) if np.isfinite(b)]
            for b in finite:
                bound = ax.axhline(float(b), gid="control_bound", **_BOUND)
            if finite:
                bound.set_label("bounds")
                handles.append(bound)
        ax.set_ylabel(_with_unit(lab.controls[i], lab.control_units[i]))
        ax.grid(alpha=0.3)
        ax.legend(handles=handles, **_LEGEND)
    axes[-1, 0].set_xlabel("t [s]")
    fig.tight_layout()
    return fig


def planning_figures(
    problem: Problem,
    sol: Solution,
    *,
    name: str | None = None,
    radius: float = CAR_RADIUS,
    inflation: float = 0.0,
) -> dict[str, Figure]:
    """The figures of a planning solve by name: ``path`` (:func:`plot_plan_path`, with
    ``radius`` and ``inflation``) and ``controls`` (:func:`plot_plan_controls`)."""
    return {
        "path": plot_plan_path(problem, sol, name=name, radius=radius, inflation=inflation),
        "controls": plot_plan_controls(problem, sol, name=name),
    }


def animate_plan(
    problem: Problem,
    sol: Solution,
    *,
    name: str | None = None,
    radius: float = CAR_RADIUS,
    inflation: float = 0.0,
    frames: int = 40,
    fps: float = 10.0,
    height: float = 3.4,
):
    """The vehicle moving along the path: a :class:`matplotlib.animation.FuncAnimation`
    of ``frames`` frames, evenly spaced in time (the states interpolated linearly between
    the nodes), over the scene of :func:`plot_plan_path` (``radius`` and ``inflation`` as
    there) with the path faint and the part driven so far drawn. Save it with
    ``anim.save(path, writer="pillow")`` or :func:`save_plan_gif`; its figure is
    ``anim._fig``. ``height``: of the axes, in inches."""
    from matplotlib.animation import FuncAnimation

    if frames < 2:
        raise ValueError(f"frames must be >= 2; got {frames}")
    ts, q = np.asarray(sol.ts, float), np.asarray(sol.states, float)
    h = _heading_index(problem.system)
    times = np.linspace(ts[0], ts[-1], frames)
    at = np.stack([np.interp(times, ts, q[:, j]) for j in range(q.shape[1])], axis=1)
    fig, ax, lims = _plan_figure(problem, sol, radius, height)
    handles = _plan_scene(ax, problem, lims, sol, inflation)
    ax.plot(q[:, 0], q[:, 1], color="C0", alpha=0.25, linewidth=1.0, zorder=2)
    (trail,) = ax.plot([], [], color="C0", label="path", **_SYSTEM)
    disc, tick = _vehicle(ax, at[0, :2], None if h is None else at[0, h], radius,
                          tick_color="k", facecolor="C0", alpha=0.5)  # fmt: skip
    lab = _system_labels(problem.system, np.shape(sol.controls)[1], np.shape(sol.outputs)[1])
    title = _plan_title(name, lab.path_title, sol)
    ax.legend(handles=[trail, *handles], **_LEGEND)
    label = ax.set_title(f"{title}, t = {times[-1]:.2f} s", fontsize="small")
    # Lay the figure out once (the longest title), then keep it: a frame only moves the car.
    fig.canvas.draw()
    fig.set_layout_engine("none")

    def draw(f):
        trail.set_data(
            np.append(q[ts < times[f], 0], at[f, 0]), np.append(q[ts < times[f], 1], at[f, 1])
        )
        disc.set_center(at[f, :2])
        if tick is not None:
            tip = at[f, :2] + radius * np.array([np.cos(at[f, h]), np.sin(at[f, h])])
            tick.set_data(*np.stack([at[f, :2], tip]).T)
        label.set_text(f"{title}, t = {times[f]:.2f} s")
        return trail, disc, tick, label

    return FuncAnimation(fig, draw, frames=frames, interval=1000.0 / fps, blit=False)


def save_plan_gif(
    problem: Problem,
    sol: Solution,
    path,
    *,
    name: str | None = None,
    radius: float = CAR_RADIUS,
    inflation: float = 0.0,
    frames: int = 40,
    fps: float = 10.0,
    dpi: float = 80,
):
    """Write :func:`animate_plan` as an animated GIF (matplotlib's Pillow writer) and
    close its figure; returns ``path``. 40 frames at 80 dpi are a few hundred KB. The GIF
    replaces ``path`` only once complete (:func:`trajrep._io.atomic_write`): a failure
    leaves a previous file intact."""
    from matplotlib.animation import PillowWriter

    anim = animate_plan(
        problem, sol, name=name, radius=radius, inflation=inflation, frames=frames, fps=fps
    )
    try:
        with atomic_write(path, "wb") as f:
            # Pillow writes the temporary file by its name (its ".gif" suffix picks GIF).
            anim.save(f.name, writer=PillowWriter(fps=fps), dpi=dpi)
    finally:
        plt.close(anim._fig)
    return path
