"""Time to solution on the paper's three simulations: the θ-flow and its peers.

Every method works on the same discretisation (N + 1 control samples, linear
in between, classical RK4 on the grid, trapezoid cost) and reports

* its own final error (the discrete ``sum(e_T)`` it optimised),
* the error of its final control re-evaluated accurately: the same
  piecewise-linear control integrated by RK4 on a grid ``refine`` times finer,
  with the cost summed on that finer grid. A method that exploits the coarse
  integrator (e.g. a chattering control) shows it here;
* its time, compile/set-up apart, and the time to reach the θ-flow's final
  error where it does.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

import trajrep

from . import casadi_peer

SYSTEM_NAMES = {1: "rrbar", 2: "unicycle", 3: "unicycle"}


def accurate_error(problem: trajrep.Problem, p: jax.Array, refine: int = 32) -> float:
    """``sum(e_T)`` of the sampled control ``p`` by RK4 on a grid ``refine`` times finer.

    The finer grid contains the coarse nodes, so the interpolated control is
    the same function of t; only the integration and the quadrature are finer.
    """
    n = problem.grid.num_steps
    fine = trajrep.Problem(
        problem.system,
        problem.task,
        problem.q0,
        u0=problem.u0[:1].repeat(n * refine + 1, axis=0),
        horizon=problem.grid.horizon,
        num_steps=n * refine,
    )
    ts = np.asarray(problem.grid.ts)
    fine_ts = np.asarray(fine.grid.ts)
    p_fine = np.stack([np.interp(fine_ts, ts, col) for col in np.asarray(p).T], axis=1)
    errors = jax.jit(lambda q: trajrep.RK4().errors(fine, q)[0])(jnp.asarray(p_fine))
    return float(jnp.sum(errors))


def theta_flow(sim: trajrep.paper.Simulation) -> dict:
    """The paper's method: ``trajrep.solve(sim.problem, sim.solver())``."""
    t0 = time.perf_counter()
    sol = jax.block_until_ready(trajrep.solve(sim.problem, sim.solver()))
    first_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    sol = jax.block_until_ready(trajrep.solve(sim.problem, sim.solver()))
    run_s = time.perf_counter() - t0
    err = float(np.sum(sol.error_final))
    return dict(
        method="theta-flow",
        time_s=run_s,
        compile_s=first_s - run_s,
        error=err,
        error_accurate=accurate_error(sim.problem, sol.control),
        time_to_target_s=run_s,
        iterations=int(sol.num_steps),
        evaluations=int(sol.num_evaluations),
        status=sol.status_name,
        control=sol.control,
    )


def lbfgs(sim: trajrep.paper.Simulation, target: float, max_iter: int = 1000) -> dict:
    """optax L-BFGS on ``sum(e_T)`` with trajrep's exact discrete gradient.

    L2 geometry: the variables are ``z = sqrt(M) p`` with ``M`` the lumped mass
    matrix, so that the Euclidean inner product of ``z`` is the L2 inner
    product of the controls (the θ-flow's geometry). The gradient is the
    structured discrete adjoint of :class:`trajrep.RK4` (``linearise``),
    wired in by ``jax.custom_vjp``.
    """
    problem = sim.problem
    integ = trajrep.RK4()
    sw = jnp.sqrt(problem.grid.trapezoid_weights)[:, None]

    @jax.custom_vjp
    def cost(p):
        return jnp.sum(integ.errors(problem, p)[0])

    def cost_fwd(p):
        e, J, _ = integ.errors_and_jacobian(problem, p)
        return jnp.sum(e), jnp.sum(J, axis=0)

    def cost_bwd(g, ct):
        return (ct * g,)

    cost.defvjp(cost_fwd, cost_bwd)

    def f(z):
        return cost(z / sw)

    opt = optax.lbfgs()
    value_and_grad = optax.value_and_grad_from_state(f)

    @jax.jit
    def update(z, state):
        value, grad = value_and_grad(z, state=state)
        updates, state = opt.update(grad, state, z, value=value, grad=grad, value_fn=f)
        return optax.apply_updates(z, updates), state, value

    z0 = problem.u0 * sw
    # Two warm-up iterations: the state after the first update has other weak
    # types than opt.init's, which costs a second compilation.
    t0 = time.perf_counter()
    z1, s1, _ = update(z0, opt.init(z0))
    jax.block_until_ready(update(z1, s1))
    compile_s = time.perf_counter() - t0

    z, state = z0, opt.init(z0)
    hit, values = None, []
    t0 = time.perf_counter()
    for _ in range(max_iter):
        z, state, value = update(z, state)
        values.append(float(value))  # value at the iterate before this update
        if hit is None and values[-1] <= target:
            hit = time.perf_counter() - t0
        # Converged or stalled: no progress over the last 20 iterations.
        if len(values) > 20 and values[-21] - values[-1] <= 1e-10 * abs(values[-1]):
            break
    run_s = time.perf_counter() - t0
    final = float(jax.jit(f)(z))
    p = z / sw
    return dict(
        method="optax-lbfgs",
        time_s=run_s,
        compile_s=compile_s,
        error=final,
        error_accurate=accurate_error(problem, p),
        time_to_target_s=hit,
        iterations=len(values),
        status="stalled" if len(values) < max_iter else "max_iter",
        control=p,
    )


def solution_rows(sims: list[int], num_steps: int, log=print) -> list[dict]:
    """Time-to-solution rows for the θ-flow, L-BFGS and (if installed) CasADi+IPOPT."""
    rows = []
    for k in sims:
        sim = trajrep.paper.simulation(k, num_steps=num_steps)
        flow = theta_flow(sim)
        target = flow["error"]
        results = [flow, lbfgs(sim, target)]
        if casadi_peer.available():
            results.append(casadi_peer.ipopt(sim, target, accurate_error))
        for res in results:
            res.pop("control", None)
            row = dict(kind="solution", simulation=k, system=SYSTEM_NAMES[k], samples=num_steps)
            row.update(batch=1, target=target, median_s=res["time_s"], **res)
            rows.append(row)
            log(_fmt(row))
    return rows


def _fmt(row: dict) -> str:
    ttt = row.get("time_to_target_s")
    ttt = "   -   " if ttt is None else f"{ttt:7.3f}"
    return (
        f"  Sim {row['simulation']} {row['method']:<12} error {row['error']:.3e}  "
        f"accurate {row['error_accurate']:.3e}  time {row['time_s']:7.3f} s  "
        f"to target {ttt} s  ({row.get('status', '')}, {row.get('iterations')} it)"
    )
