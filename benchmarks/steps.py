"""Step time: one θ-step (rollout + α + pseudo-inverse) per integrator kind and N.

A θ-step is ``trajrep.linearise`` (the rollout, ``e_T``, ``J`` and
``α = M⁻¹ Jᵀ``) followed by ``trajrep.pseudo_inverse`` (the direction
``du/dθ = -γ α Γ⁻¹ e_T`` of (13)/(16)), jitted: the work that the paper's DAE
(19) does for one value of θ.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import trajrep

from . import scipy_baseline
from ._timing import time_interleaved, time_jax

# (system, task) -> the paper simulation it comes from. RR̄ with K2 is Simulation 1
# with the vector task map (the paper only runs K1 on it).
CONFIGS: dict[tuple[str, str], int] = {
    ("rrbar", "K1"): 1,
    ("rrbar", "K2"): 1,
    ("unicycle", "K1"): 3,
    ("unicycle", "K2"): 2,
}

PAPER_MATLAB_STEP_S = 4.0
"""The paper's reported cost of one θ-step (one solve of (19)), MATLAB, 3.2 GHz PC."""


def integrator_kinds() -> dict[str, trajrep.AbstractIntegrator]:
    """The trajrep integrator kinds, by the name used in the tables."""
    return {
        "RK4": trajrep.RK4(),
        "RK4-autodiff": trajrep.RK4(adjoint="autodiff"),
        "RK4-checkpoint": trajrep.RK4(adjoint="checkpoint"),
        "Diffrax": trajrep.DiffraxIntegrator(),
    }


def make_problem(system: str, task: str, num_steps: int) -> tuple[trajrep.Problem, float]:
    """The trajrep problem for ``(system, task)`` on ``num_steps`` intervals, and its γ."""
    sim = trajrep.paper.simulation(CONFIGS[system, task], num_steps=num_steps)
    problem = sim.problem
    if isinstance(problem.task, trajrep.ScalarTaskMap) != (task == "K1"):
        cls = trajrep.ScalarTaskMap if task == "K1" else trajrep.VectorTaskMap
        new_task = cls(problem.task.desired, problem.task.weights)
        problem = eqx.tree_at(lambda p: p.task, problem, new_task)
    return problem, sim.gamma


def theta_step(problem: trajrep.Problem, integrator: trajrep.AbstractIntegrator, gamma: float):
    """``p -> du/dθ``: one θ-step of (13) with the exact L2 right inverse (16)."""

    def step(p):
        lin = trajrep.linearise(problem, integrator, p)
        return -gamma * trajrep.pseudo_inverse(lin, lin.errors)

    return step


def perturbed_controls(problem: trajrep.Problem, batch: int, seed: int = 0) -> jax.Array:
    """``batch`` initial controls: ``u_0`` plus small smooth random perturbations."""
    ts = problem.grid.ts / problem.grid.horizon
    key = jax.random.PRNGKey(seed)
    amp = 0.05 * jax.random.normal(key, (batch, 1, problem.u0.shape[1]))
    phase = jax.random.uniform(jax.random.fold_in(key, 1), (batch, 1, 1)) * 2 * jnp.pi
    return problem.u0 + amp * jnp.sin(2 * jnp.pi * ts[None, :, None] + phase)


def step_rows(
    samples: list[int],
    kinds: list[str],
    tasks: list[str],
    systems: list[str],
    repeats: int,
    log=print,
) -> list[dict]:
    """Step-time rows for every (system, task, kind, N)."""
    rows = []
    all_kinds = integrator_kinds()
    for system in systems:
        for task in tasks:
            for kind in kinds:
                for n in samples:
                    problem, gamma = make_problem(system, task, n)
                    step = theta_step(problem, all_kinds[kind], gamma)
                    t = time_jax(step, problem.u0, repeats=repeats)
                    row = dict(
                        kind="step", system=system, task=task, method=kind, samples=n, batch=1
                    )
                    row.update(t)
                    rows.append(row)
                    log(_fmt(row))
    return rows


def vmap_rows(
    batches: list[int], samples: int, tasks: list[str], systems: list[str], repeats: int, log=print
) -> list[dict]:
    """Per-problem step time of the default kind under ``jax.vmap`` over initial controls."""
    rows = []
    for system in systems:
        for task in tasks:
            problem, gamma = make_problem(system, task, samples)
            step = jax.vmap(theta_step(problem, trajrep.RK4(), gamma))
            for b in batches:
                t = time_jax(step, perturbed_controls(problem, b), repeats=repeats)
                row = dict(kind="vmap", system=system, task=task, method="RK4-vmap")
                row.update(samples=samples, batch=b)
                row.update(t, batch_median_s=t["median_s"])
                row["median_s"] = t["median_s"] / b
                row["iqr_s"] = t["iqr_s"] / b
                rows.append(row)
                log(_fmt(row))
    return rows


def baseline_case(system: str, samples: int):
    """``(problem, gamma, p, args)``: the K1 problem, a perturbed control ``p`` and the
    positional arguments of :func:`scipy_baseline.paper_step` for the same step."""
    problem, gamma = make_problem(system, "K1", samples)
    sim = scipy_baseline.PAPER_SIMULATIONS[CONFIGS[system, "K1"]]
    p = perturbed_controls(problem, 1)[0]
    ts = np.asarray(problem.grid.ts)
    args = (system, ts, np.asarray(p), sim["q0"], sim["desired"], "K1", gamma)
    return problem, gamma, p, args


def baseline_rows(
    samples: int,
    systems: list[str],
    repeats: int,
    rtol: float,
    atol: float,
    default_rows: list[dict],
    log=print,
) -> list[dict]:
    """The SciPy baseline step on each system (K1) and the paper's fixed reference row.

    Each baseline row also carries ``alpha_rel_diff``: the relative L2 difference
    between the baseline's α (17) and trajrep's at the same control, interior
    nodes and end nodes apart (the lumped mass makes the end nodes first order).
    """
    rows = []
    for system in systems:
        problem, gamma, p, args = baseline_case(system, samples)

        def run(*a):
            return scipy_baseline.paper_step(*a, rtol=rtol, atol=atol)

        # Interleaved with trajrep's default step, so that the ratio compares the two
        # at the same state of the (shared) machine.
        inter = time_interleaved(
            theta_step(problem, trajrep.RK4(), gamma), (problem.u0,), run, args, repeats=repeats
        )
        t = inter["python"]
        ref = run(*args)
        ours = np.asarray(trajrep.linearise(problem, trajrep.RK4(), p).alpha).transpose(1, 2, 0)
        diff = ours - ref.alpha
        interior = float(np.linalg.norm(diff[1:-1]) / np.linalg.norm(ref.alpha[1:-1]))
        ends = float(np.max(np.abs(diff[[0, -1]])) / np.max(np.abs(ref.alpha)))
        row = dict(kind="baseline", system=system, task="K1", method="scipy-baseline")
        row.update(samples=samples, batch=1)
        row.update(t, rtol=rtol, atol=atol, alpha_rel_diff=interior, alpha_rel_diff_ends=ends)
        row["trajrep_interleaved_median_s"] = inter["jax"]["median_s"]
        row["ratio_to_trajrep"] = inter["ratio"]["median_s"]
        row["ratio_iqr"] = inter["ratio"]["iqr_s"]
        ours_t = [
            r
            for r in default_rows
            if (r["system"], r["task"], r["method"], r["samples"]) == (system, "K1", "RK4", samples)
        ]
        if ours_t:  # the same ratio against section (a)'s separate timing, for reference
            row["ratio_to_trajrep_section_a"] = t["median_s"] / ours_t[0]["median_s"]
        rows.append(row)
        log(_fmt(row))
        paper = dict(kind="reference", system=system, task="K1", method="paper-matlab")
        paper.update(samples=None, batch=1)
        paper.update(median_s=PAPER_MATLAB_STEP_S, iqr_s=None, reference=True)
        paper["ratio_to_trajrep"] = PAPER_MATLAB_STEP_S / inter["jax"]["median_s"]
        rows.append(paper)
    return rows


def loglog_slope(rows: list[dict], system: str, task: str, method: str, n_min: int = 500):
    """Least-squares slope of log(step time) against log(N) for N >= n_min."""
    pts = [
        (r["samples"], r["median_s"])
        for r in rows
        if r.get("kind") == "step"
        and (r["system"], r["task"], r["method"]) == (system, task, method)
        and r["samples"] >= n_min
    ]
    if len(pts) < 2:
        return None
    n, t = np.log(np.array(pts)).T
    return float(np.polyfit(n, t, 1)[0])


def _fmt(row: dict) -> str:
    extra = f"  compile {row['compile_s']:.2f} s" if "compile_s" in row else ""
    if row.get("loops_hoisted"):
        extra += "  loops in one function {}/{}".format(*row["loops_hoisted"])
    return (
        f"  {row['system']:<9} {row['task']} {row['method']:<15} N={row['samples']!s:<5} "
        f"batch={row['batch']:<4} {row['median_s'] * 1e3:9.3f} ms{extra}"
    )
