"""Log-log plot of the θ-step time against N, one line per integrator kind."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def plot_steps(rows: list[dict], path: str) -> None:
    """Step time (median, IQR as error bars) against N for each (system, task, kind)."""
    timed = [r for r in rows if r.get("kind") in ("step", "baseline")]
    systems = sorted({r["system"] for r in timed})
    fig, axes = plt.subplots(1, len(systems), figsize=(5.5 * len(systems), 4.2), squeeze=False)
    for ax, system in zip(axes[0], systems, strict=True):
        lines = sorted({(r["task"], r["method"]) for r in timed if r["system"] == system})
        for task, method in lines:
            pts = sorted(
                (r["samples"], r["median_s"], r.get("iqr_s") or 0.0)
                for r in timed
                if (r["system"], r["task"], r["method"]) == (system, task, method)
            )
            n, t, iqr = zip(*pts, strict=True)
            marker = "s" if method == "scipy-baseline" else "o"
            ax.errorbar(n, t, yerr=iqr, marker=marker, capsize=2, label=f"{method} {task}")
        ax.axhline(4.0, color="k", ls=":", label="paper (MATLAB), 4 s")
        ax.set(xscale="log", yscale="log", xlabel="N (samples)", ylabel="θ-step time [s]")
        ax.set_title(system)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
