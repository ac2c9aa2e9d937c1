"""Matplotlib figures of a solve, after the paper's Figs. 3-15.

Every function takes the :class:`trajrep.paper.Simulation` (for the system,
the title and γ) and the :class:`trajrep.Solution`, and returns a new
:class:`matplotlib.figure.Figure`; nothing is shown or saved here. The module
never selects a backend, so it works inline in notebooks; the CLI selects Agg.

Example:
    >>> figs = trajrep.plot.figures_for(sim, sol)
    >>> figs["convergence"].savefig("convergence.png")

A custom problem can be plotted by wrapping it in a ``Simulation``:
``trajrep.paper.Simulation(0, "Kinematic car: circle", problem, gamma)``.
"""

from __future__ import annotations

import dataclasses

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from ._solution import Solution
from .paper import Simulation
from .systems import RRbarManipulator, Unicycle

__all__ = [
    "figures_for",
    "plot_controls",
    "plot_convergence",
    "plot_errors",
    "plot_outputs",
    "plot_path",
    "plot_states_orientation",
    "plot_states_position",
]

# The desired trajectory: black dashed and drawn on top, so it stays visible where the
# system follows it exactly (Simulation 2).
_DESIRED = dict(color="black", linestyle="--", linewidth=1.5, zorder=3)
_FIGSIZE = (6.4, 4.2)


@dataclasses.dataclass(frozen=True)
class _Labels:
    """Names and units of a system's controls and outputs, for axis labels."""

    controls: tuple[str, ...]
    control_units: tuple[str, ...]
    outputs: tuple[str, ...]
    output_units: tuple[str, ...]
    path_title: str


def _labels(sim: Simulation, sol: Solution) -> _Labels:
    system = sim.problem.system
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
    m, r = np.shape(sol.controls)[1], np.shape(sol.outputs)[1]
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


def _stacked(n: int, title: str) -> tuple[Figure, np.ndarray]:
    fig, axes = plt.subplots(n, 1, sharex=True, squeeze=False, figsize=(6.4, 1.2 + 1.6 * n))
    fig.suptitle(title)
    return fig, axes[:, 0]


def plot_controls(sim: Simulation, sol: Solution) -> Figure:
    """The resultant control functions u(t), with u_0 dotted (paper Figs. 3, 7, 10)."""
    lab = _labels(sim, sol)
    ts, us = np.asarray(sol.ts), np.asarray(sol.controls)
    # The initial control u_0 for reference: the flow's starting point (13).
    u0 = np.asarray(sim.problem.control_values(sim.problem.u0))
    fig, axes = _stacked(us.shape[1], f"{_prefix(sim)}: control functions")
    for i, ax in enumerate(axes):
        ax.plot(ts, us[:, i], color=f"C{i}", linewidth=2, label="resultant control")
        ax.plot(ts, u0[:, i], color="gray", linestyle=":", label="initial control $u_0$")
        ax.set_ylabel(_with_unit(lab.controls[i], lab.control_units[i]))
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize="small")
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    return fig


def plot_path(sim: Simulation, sol: Solution) -> Figure:
    """The path of the first two outputs with the desired one dashed (Figs. 4, 11)."""
    lab = _labels(sim, sol)
    ys, yd = np.asarray(sol.outputs), np.asarray(sol.desired)
    fig, ax = plt.subplots(figsize=(5.6, 5.2))
    ax.plot(yd[:, 0], yd[:, 1], label="desired $y_d$", **_DESIRED)
    ax.plot(ys[:, 0], ys[:, 1], color="C0", linewidth=3, alpha=0.8, label="system $y$")
    ax.plot(ys[0, 0], ys[0, 1], "o", color="C0", label="start")
    ax.plot(ys[-1, 0], ys[-1, 1], "s", color="C0", label="end")
    ax.plot(yd[0, 0], yd[0, 1], "o", mfc="none", color="black", label="desired start")
    ax.set_xlabel(_with_unit(lab.outputs[0], lab.output_units[0]))
    ax.set_ylabel(_with_unit(lab.outputs[1], lab.output_units[1]))
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    ax.set_title(f"{_prefix(sim)}: {lab.path_title}")
    fig.tight_layout()
    return fig


def plot_errors(sim: Simulation, sol: Solution) -> Figure:
    """The output (or state) errors ``y(t) - y_d(t)`` (Figs. 5, 8, 12)."""
    lab = _labels(sim, sol)
    ts = np.asarray(sol.ts)
    err = np.asarray(sol.outputs) - np.asarray(sol.desired)
    kind = "state" if isinstance(sim.problem.system, Unicycle) else "output"
    fig, axes = _stacked(err.shape[1], f"{_prefix(sim)}: {kind} errors")
    for i, ax in enumerate(axes):
        name = lab.outputs[i]
        ax.plot(ts, err[:, i], color=f"C{i}", label=f"{name} − {name}$_d$")
        ax.axhline(0.0, color="gray", linewidth=0.8)
        ax.set_ylabel(_with_unit(f"Δ{name}", lab.output_units[i]))
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize="small")
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    return fig


def _against_desired(sim: Simulation, sol: Solution, indices, title: str) -> Figure:
    lab = _labels(sim, sol)
    ts, ys, yd = np.asarray(sol.ts), np.asarray(sol.outputs), np.asarray(sol.desired)
    fig, axes = _stacked(len(indices), f"{_prefix(sim)}: {title}")
    for ax, i in zip(axes, indices, strict=True):
        name = lab.outputs[i]
        ax.plot(ts, ys[:, i], color=f"C{i}", linewidth=3, alpha=0.8, label=name)
        ax.plot(ts, yd[:, i], label=f"{name}$_d$ (desired)", **_DESIRED)
        ax.set_ylabel(_with_unit(name, lab.output_units[i]))
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize="small")
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    return fig


def plot_states_position(sim: Simulation, sol: Solution) -> Figure:
    """Unicycle positions x(t), y(t) against the desired ones (Fig. 13)."""
    return _against_desired(sim, sol, (0, 1), "state trajectories (position)")


def plot_states_orientation(sim: Simulation, sol: Solution) -> Figure:
    """Unicycle heading against the desired one (Fig. 14)."""
    return _against_desired(sim, sol, (2,), "state trajectories (orientation)")


def plot_outputs(sim: Simulation, sol: Solution) -> Figure:
    """Every output y_i(t) against y_d,i(t) (the RR̄ analogue of Figs. 13-14)."""
    r = np.shape(sol.outputs)[1]
    return _against_desired(sim, sol, tuple(range(r)), "output trajectories")


def plot_convergence(
    sim: Simulation, sol: Solution, gamma: float | None = None, certified: float | None = None
) -> Figure:
    """``e_T`` against θ on a log axis with the decay law ``e_T(0) e^{-γθ}`` (11).

    For the vector map K2 each component and their sum are drawn (Figs. 6, 9, 15). A
    dotted vertical line marks where the error leaves the law (by more than 0.1 in log
    units), the title says how the flow ended and by which rule, and ``certified`` (the
    tracking error of the final control re-integrated accurately, :func:`trajrep.certify`)
    is drawn beside the discrete one at the end.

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
            ax.semilogy(
                theta, err[:, i], color=f"C{i}", linewidth=1.2, label=f"$e_{{T,{i + 1}}}$ ({name})"
            )
        ax.semilogy(theta, total, color="C3", linewidth=2.2, marker=".", label=r"$\sum_i e_{T,i}$")
    else:
        ax.semilogy(theta, total, color="C0", linewidth=2, marker=".", label="$e_T$")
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
        ax.semilogy([theta[-1]], [certified], marker="x", color="k", markersize=9,
                    linestyle="none", label=f"certified {certified:.3g}")  # fmt: skip
    ax.set_xlabel("θ [-]")
    ax.set_ylabel("$e_T$ (log scale)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(loc="best", fontsize="small")
    ax.set_title(
        f"{_prefix(sim)}: algorithm convergence (γ = {gamma:g}, "
        f"{sol.status_name}: {sol.reason_name})"
    )
    fig.tight_layout()
    return fig


def figures_for(
    sim: Simulation, sol: Solution, gamma: float | None = None, certified: float | None = None
) -> dict[str, Figure]:
    """All figures of a solve, by name (``controls``, ``path``, ``errors``, ...);
    ``certified`` goes to :func:`plot_convergence`.

    The unicycle gets ``states_position`` and ``states_orientation`` (Figs.
    13-14); other systems get ``outputs``; ``path`` needs two outputs.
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
