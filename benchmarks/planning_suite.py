"""A broad suite of constrained planning problems, solved by trajrep and by CasADi + IPOPT.

``python -m benchmarks.planning_suite [--only NAME ...] [--json FILE] [--list]``

The named benchmarks of :mod:`benchmarks.planning_problems` are problems the interior point
was built on. This suite is the other kind: problems written as a user would write them, on
purpose varied, none tuned for: five systems (the unicycle, a kinematic car with a steering
state, a unicycle with an acceleration input (drift), the car with a trailer, the paper's RR̄
manipulator in joint space); random obstacle fields (seeded), slaloms and corridors; scales
from centimetres to kilometres; tight and loose bounds, active and inactive constraints;
goals near the edge of reachability; ``N`` from 20 to 1000; several initial guesses.

Each problem is a :class:`~benchmarks.planning_problems.PlanningProblem` (the NumPy
reference: objective, constraint residuals, rollout), transcribed for IPOPT by
:func:`benchmarks.planning_ipopt.solve_ipopt` and for trajrep by :func:`trajrep_problem`
(the same vector field in ``jax.numpy``, the same grid, cost, bounds, obstacles, goal and
initial guess). Both solutions are judged by the same NumPy code.

The vector fields are written once, on lists of components, and evaluated with NumPy,
CasADi and ``jax.numpy`` (:data:`SYSTEMS`).

This is an application: it sets up the process as the ``trajrep`` CLI does (float64).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from collections.abc import Callable

import numpy as np

from . import planning_problems as pp
from .planning_problems import Circle, PlanningProblem, objective, rollout, violations

__all__ = ["SYSTEMS", "System", "main", "problems", "run", "trajrep_problem"]


@dataclasses.dataclass(frozen=True)
class System:
    """A control-affine vector field ``F(q, u)`` on component lists, for any array module.

    ``field(ops, q, u, *params)`` takes ``ops`` (an object with ``cos``, ``sin``, ``tan``)
    and the lists of the state's and the control's components; it returns the list of
    ``q'``'s components.
    """

    name: str
    state_dim: int
    control_dim: int
    field: Callable


def _unicycle(ops, q, u):
    return [u[0] * ops.cos(q[2]), u[0] * ops.sin(q[2]), u[1]]


def _car(ops, q, u, wheelbase):
    # q = (x, y, heading, steering angle), u = (speed, steering rate).
    return [
        u[0] * ops.cos(q[2]),
        u[0] * ops.sin(q[2]),
        u[0] * ops.tan(q[3]) / wheelbase,
        u[1] + 0.0 * q[0],
    ]


def _accel_unicycle(ops, q, u):
    # q = (x, y, heading, speed), u = (acceleration, yaw rate): a drift term.
    return [q[3] * ops.cos(q[2]), q[3] * ops.sin(q[2]), u[1] + 0.0 * q[0], u[0] + 0.0 * q[0]]


def _trailer(ops, q, u, d):
    turn = u[0] * ops.sin(q[3]) / d
    along = u[0] * ops.cos(q[3])
    return [along * ops.cos(q[2]), along * ops.sin(q[2]), turn, u[1] - turn]


def _rrbar(ops, q, u, l1=0.5, l2=0.5, m2=0.5):
    # The paper's (20)-(21) after partial feedback linearisation (trajrep.systems.RRbar...).
    m21 = l1 * l2 * m2 * ops.cos(q[1]) / 2 + l2**2 * m2 / 3
    m22 = l2**2 * m2 / 3
    n21 = m2 * l1 * l2 * ops.sin(q[1]) / 2 * q[2]
    return [q[2], q[3], u[0] + 0.0 * q[0], -(n21 * q[2]) / m22 - m21 / m22 * u[0]]


SYSTEMS: dict[str, System] = {
    s.name: s
    for s in (
        System("unicycle", 3, 2, _unicycle),
        System("car", 4, 2, _car),
        System("accel_unicycle", 4, 2, _accel_unicycle),
        System("trailer", 4, 2, _trailer),
        System("rrbar", 4, 1, _rrbar),
    )
}


def _numpy_field(system: System, params):
    def field(q, u):
        q, u = np.asarray(q, dtype=float), np.asarray(u, dtype=float)
        qs = [q[..., i] for i in range(system.state_dim)]
        us = [u[..., i] for i in range(system.control_dim)]
        out = system.field(np, qs, us, *params)
        return np.stack(np.broadcast_arrays(*out), -1)

    return field


def _casadi_field(ca, system: System, params):
    def field(q, u):
        qs = [q[i] for i in range(system.state_dim)]
        us = [u[i] for i in range(system.control_dim)]
        return ca.vertcat(*system.field(ca, qs, us, *params))

    return field


# The reference code looks vector fields up by name: register the suite's.
for _s in SYSTEMS.values():
    pp.FIELDS.setdefault(
        "suite:" + _s.name,
        (lambda s: lambda q, u, *p: _numpy_field(s, p)(q, u))(_s),
    )


# --- the problems ------------------------------------------------------------------------


def _problem(
    name: str,
    system: str,
    q0,
    goal,
    horizon: float,
    N: int,
    Q,
    R,
    Qf,
    u_lower,
    u_upper,
    q_lower=-np.inf,
    q_upper=np.inf,
    obstacles=(),
    u_guess=0.1,
    params=(),
    note: str = "",
) -> PlanningProblem:
    s = SYSTEMS[system]
    n, m = s.state_dim, s.control_dim
    box = lambda v, k: np.broadcast_to(np.asarray(v, dtype=float), (k,)).copy()  # noqa: E731
    goal = np.asarray(goal, dtype=float)
    p = PlanningProblem(
        name=name,
        horizon=float(horizon),
        num_steps=int(N),
        q0=np.asarray(q0, dtype=float),
        reference=np.tile(goal, (N + 1, 1)),
        Q=np.diag(box(Q, n)),
        R=np.diag(box(R, m)),
        Qf=np.diag(box(Qf, n)),
        u_lower=box(u_lower, m),
        u_upper=box(u_upper, m),
        q_lower=box(q_lower, n),
        q_upper=box(q_upper, n),
        obstacles=tuple(Circle((float(x), float(y)), float(r)) for x, y, r in obstacles),
        goal=goal,
        source=note,
        dynamics="suite:" + system,
        parameters=tuple(float(v) for v in params),
    )
    u = np.broadcast_to(np.asarray(u_guess, dtype=float), (m,))
    u_g = np.tile(u, (N + 1, 1))
    return dataclasses.replace(
        p, u_guess=u_g, q_guess=rollout(p, u_g), guess=f"constant control {u.tolist()}"
    )


def _random_field(rng, count, lo, hi, r_lo, r_hi, keep_clear, min_gap):
    """``count`` circles with centres uniform in the box ``[lo, hi]²``, none within
    ``min_gap`` of the points ``keep_clear`` (start, goal)."""
    out = []
    while len(out) < count:
        c = rng.uniform(lo, hi, size=2)
        r = rng.uniform(r_lo, r_hi)
        if all(np.hypot(*(c - np.asarray(p))) > r + min_gap for p in keep_clear):
            out.append((c[0], c[1], r))
    return out


def problems() -> list[PlanningProblem]:
    """The suite (see the module docstring): 36 problems."""
    out = []
    inf = np.inf

    # 1. A user's kinematic car: from rest to a pose 20 m ahead and 5 m aside in 15 s,
    #    speed / steering-rate / steering-angle bounds, a state box, two circles.
    car_obs = [(8.0, 1.0, 2.0), (14.0, 4.0, 1.5)]
    for N, guess in ((100, (1.0, 0.0)), (50, (1.0, 0.0)), (200, (1.5, 0.02))):
        out.append(
            _problem(
                f"car_goal_N{N}", "car", [0, 0, 0, 0], [20, 5, 0, 0], 15.0, N,
                Q=0.01, R=[0.1, 1.0], Qf=1.0, u_lower=[-1.0, -0.5], u_upper=[4.0, 0.5],
                q_lower=[-5, -5, -inf, -0.5], q_upper=[30, 10, inf, 0.5],
                obstacles=car_obs, u_guess=guess, params=(2.5,),
                note="a kinematic car to a pose, two circles, all bounds",
            )
        )  # fmt: skip
    # The car parking backwards into a slot (reverse speeds active), no obstacles.
    out.append(
        _problem(
            "car_reverse_park", "car", [0, 0, 0, 0], [-6, -2.5, 0, 0], 10.0, 80,
            Q=1e-4, R=[0.1, 0.5], Qf=0.0, u_lower=[-2.0, -0.6], u_upper=[2.0, 0.6],
            q_lower=[-10, -4, -inf, -0.6], q_upper=[2, 1, inf, 0.6],
            u_guess=(-0.2, 0.0), params=(2.5,), note="reverse into a slot: goal only",
        )
    )  # fmt: skip

    # 2. The unicycle through random obstacle fields, at four scales (cm to km): the
    #    geometry scales with L, the speeds with L / T.
    for scale, L, seed in ((0.05, "cm", 1), (1.0, "m", 2), (30.0, "dam", 3), (2000.0, "km", 4)):
        rng = np.random.default_rng(seed)
        T = 10.0
        obs = _random_field(
            rng, 6, 0.15 * scale, 0.85 * scale, 0.04 * scale, 0.1 * scale,
            [(0, 0), (scale, scale)], 0.1 * scale,
        )  # fmt: skip
        vmax = 3.0 * scale / T
        out.append(
            _problem(
                f"unicycle_field_{L}", "unicycle", [0, 0, 0], [scale, scale, 0], T, 100,
                Q=[1 / scale**2, 1 / scale**2, 0.1], R=[(T / scale) ** 2 * 0.1, 0.1], Qf=0.0,
                u_lower=[0.0, -2.0], u_upper=[vmax, 2.0],
                q_lower=[-0.2 * scale, -0.2 * scale, -inf], q_upper=[1.2 * scale, 1.2 * scale, inf],
                obstacles=obs, u_guess=(0.3 * scale / T, 0.0),
                note=f"6 random circles, scale {scale} m",
            )
        )  # fmt: skip

    # 3. Denser random fields at one scale, several seeds and N.
    for seed, N, count in ((11, 60, 10), (12, 100, 12), (13, 150, 8), (14, 40, 5), (15, 250, 15)):
        rng = np.random.default_rng(seed)
        obs = _random_field(rng, count, 1.0, 9.0, 0.3, 0.8, [(0, 0), (10, 8)], 0.6)
        out.append(
            _problem(
                f"unicycle_dense_s{seed}_N{N}", "unicycle", [0, 0, 0], [10, 8, 0], 12.0, N,
                Q=0.05, R=0.2, Qf=0.0, u_lower=[0.0, -1.5], u_upper=[2.5, 1.5],
                q_lower=[-1, -1, -inf], q_upper=[11, 9, inf], obstacles=obs,
                u_guess=(0.5, 0.05), note=f"{count} random circles",
            )
        )  # fmt: skip

    # 4. A slalom: circles alternating sides of the straight line, and a corridor (a narrow
    #    state box in y) with a goal at its far end.
    out.append(
        _problem(
            "unicycle_slalom", "unicycle", [0, 0, 0], [12, 0, 0], 12.0, 120,
            Q=[1e-4, 0.1, 1e-4], R=0.1, Qf=0.0, u_lower=[0.0, -2.0], u_upper=[2.0, 2.0],
            q_lower=[-1, -2.5, -inf], q_upper=[13, 2.5, inf],
            obstacles=[(2.0 + 2.5 * i, 0.6 * (-1) ** i, 1.0) for i in range(4)],
            u_guess=(1.0, 0.0), note="4 circles alternating sides",
        )
    )  # fmt: skip
    out.append(
        _problem(
            "unicycle_corridor", "unicycle", [0, 0, 0], [20, 0.2, 0], 10.0, 100,
            Q=1e-4, R=[0.05, 0.5], Qf=0.0, u_lower=[0.0, -1.0], u_upper=[3.0, 1.0],
            q_lower=[-1, -0.3, -0.3], q_upper=[21, 0.3, 0.3],
            obstacles=[(10.0, 0.55, 0.4)], u_guess=(1.0, 0.0),
            note="a corridor 0.6 m wide, a bump on its wall",
        )
    )  # fmt: skip

    # 5. Goals near the edge of reachability: the distance at 90 % and 97 % of what the
    #    speed bound allows in the horizon.
    for frac in (0.9, 0.97):
        T, vmax = 5.0, 2.0
        d = frac * vmax * T
        out.append(
            _problem(
                f"unicycle_reach_{int(frac * 100)}", "unicycle", [0, 0, 0],
                [d / math.sqrt(2), d / math.sqrt(2), math.pi / 4], T, 80,
                Q=1e-4, R=0.01, Qf=0.0, u_lower=[0.0, -2.0], u_upper=[vmax, 2.0],
                u_guess=(0.5, 0.0), note=f"goal at {frac:.0%} of the reachable distance",
            )
        )  # fmt: skip
    # Tight bounds active most of the time (a sideways move with little speed).
    out.append(
        _problem(
            "unicycle_tight", "unicycle", [0, 0, 0], [1, 1, 0], 4.0, 60,
            Q=0.1, R=0.1, Qf=10.0, u_lower=[-0.6, -1.0], u_upper=[0.6, 1.0],
            q_lower=[-0.1, -0.1, -inf], q_upper=[1.1, 1.1, inf], u_guess=(0.1, 0.1),
            note="speed bound active for most of the path",
        )
    )  # fmt: skip
    # Inactive constraints: a huge obstacle far from the path, loose bounds.
    for r in (0.5, 50.0):
        out.append(
            _problem(
                f"unicycle_far_obstacle_r{int(r * 10)}", "unicycle", [0, 0, 0], [3, 1, 0], 5.0, 50,
                Q=0.1, R=0.1, Qf=0.0, u_lower=[-10.0, -10.0], u_upper=[10.0, 10.0],
                obstacles=[(1.5, -(r + 20.0), r)], u_guess=(0.1, 0.1),
                note="an obstacle far from the path: no constraint active",
            )
        )  # fmt: skip

    # 6. N from 20 to 1000 on one problem (three circles across the way).
    for N in (20, 50, 200, 500, 1000):
        out.append(
            _problem(
                f"unicycle_three_N{N}", "unicycle", [0, 0, 0], [6, 1, 0], 8.0, N,
                Q=0.02, R=0.1, Qf=0.0, u_lower=[-0.5, -1.5], u_upper=[1.5, 1.5],
                obstacles=[(2.0, 0.2, 0.6), (3.5, 1.1, 0.5), (4.8, 0.3, 0.5)],
                u_guess=(0.5, 0.0), note="three circles, N varied",
            )
        )  # fmt: skip

    # 7. Several starts of one problem (the initial guess varied).
    for i, guess in enumerate(((0.1, 0.1), (1.0, 0.0), (0.5, -0.3), (-0.2, 0.2))):
        out.append(
            _problem(
                f"unicycle_start{i}", "unicycle", [0, 0, 0.5], [4, -2, -1.0], 6.0, 60,
                Q=0.05, R=0.1, Qf=0.0, u_lower=[-1.0, -1.5], u_upper=[2.0, 1.5],
                obstacles=[(2.0, -0.8, 0.6)], u_guess=guess,
                note="one problem, four initial controls",
            )
        )  # fmt: skip

    # 8. The unicycle with an acceleration input (a drift term), stopping at the goal.
    for N, obs in ((60, [(2.5, 1.2, 0.7)]), (120, [(1.5, 0.5, 0.5), (3.5, 2.0, 0.6)])):
        out.append(
            _problem(
                f"accel_unicycle_N{N}", "accel_unicycle", [0, 0, 0, 0], [5, 2.5, 0, 0], 8.0, N,
                Q=0.01, R=[0.5, 0.2], Qf=0.0, u_lower=[-1.0, -1.5], u_upper=[1.0, 1.5],
                q_lower=[-1, -1, -inf, -0.2], q_upper=[6, 4, inf, 2.0], obstacles=obs,
                u_guess=(0.2, 0.05), note="acceleration input, stop at the goal",
            )
        )  # fmt: skip

    # 9. The car with a trailer: forwards past a circle, and backwards into a bay.
    out.append(
        _problem(
            "trailer_forward", "trailer", [0, 0, 0, 0], [10, 3, 0, 0], 10.0, 100,
            Q=0.01, R=[0.1, 0.5], Qf=0.0, u_lower=[0.0, -0.8], u_upper=[2.5, 0.8],
            q_lower=[-1, -2, -inf, -1.0], q_upper=[11, 5, inf, 1.0],
            obstacles=[(5.0, 0.5, 1.2)], u_guess=(0.5, 0.0), params=(1.5,),
            note="forwards, one circle, jack-knife limit",
        )
    )  # fmt: skip
    out.append(
        _problem(
            "trailer_reverse", "trailer", [0, 0, 0, 0], [-6, -1.5, 0, 0], 12.0, 100,
            Q=1e-4, R=[0.1, 0.5], Qf=0.0, u_lower=[-1.5, -0.8], u_upper=[1.5, 0.8],
            q_lower=[-9, -4, -inf, -1.0], q_upper=[2, 2, inf, 1.0],
            u_guess=(-0.2, 0.0), params=(1.5,), note="backwards, jack-knife limit",
        )
    )  # fmt: skip

    # 10. The paper's RR̄ manipulator in joint space: rest to rest, bounded acceleration and
    #     joint speeds, a forbidden disc in the joint plane.
    for N, amax in ((50, 20.0), (200, 8.0)):
        out.append(
            _problem(
                f"rrbar_N{N}", "rrbar", [0, 0, 0, 0], [1.5, -0.5, 0, 0], 2.0, N,
                Q=1e-4, R=0.01, Qf=0.0, u_lower=-amax, u_upper=amax,
                q_lower=[-inf, -inf, -3.0, -6.0], q_upper=[inf, inf, 3.0, 6.0],
                obstacles=[(0.8, -0.1, 0.2)], u_guess=0.5,
                note="rest to rest in joint space, bounded speeds",
            )
        )  # fmt: skip
    return out


# --- trajrep's side ----------------------------------------------------------------------


def _suite_system_class():
    import equinox as eqx
    import jax.numpy as jnp

    import trajrep

    class SuiteSystem(trajrep.ControlAffineSystem):
        """A suite system as a user would write one; its parameters are arrays, so that
        problems of one kind and shape share their compiled programs."""

        kind: str = eqx.field(static=True)
        params: jnp.ndarray
        state_dim: int = eqx.field(static=True)
        control_dim: int = eqx.field(static=True)

        def field(self, q, u):
            s = SYSTEMS[self.kind]
            qs = [q[i] for i in range(s.state_dim)]
            us = [u[i] for i in range(s.control_dim)]
            params = [self.params[i] for i in range(self.params.shape[0])]
            return jnp.stack(s.field(jnp, qs, us, *params))

        def drift(self, q):
            return self.field(q, jnp.zeros(self.control_dim, q.dtype))

        def control_matrix(self, q):
            import jax

            return jax.jacfwd(lambda u: self.field(q, u))(jnp.zeros(self.control_dim, q.dtype))

        def output(self, q):
            return q

    return SuiteSystem


_SYSTEM_CLASS = None


def trajrep_problem(ref: PlanningProblem):
    """``ref`` as a :class:`trajrep.Problem`: the same field (through ``jax.numpy``), grid,
    cost (``K1`` with per-output weights on the full state), bounds, obstacles (one
    vectorised circle block), goal and initial guess."""
    global _SYSTEM_CLASS
    import jax.numpy as jnp

    import trajrep

    if _SYSTEM_CLASS is None:
        _SYSTEM_CLASS = _suite_system_class()
    kind = ref.dynamics.removeprefix("suite:")
    s = SYSTEMS[kind]
    sys_ = _SYSTEM_CLASS(
        kind=kind,
        params=jnp.asarray(ref.parameters, dtype=float).reshape(-1),
        state_dim=s.state_dim,
        control_dim=s.control_dim,
    )
    task = trajrep.ScalarTaskMap(
        trajrep.planning.Pose(jnp.asarray(ref.reference[0])),
        weights=jnp.asarray(np.diag(ref.Q)),
        control_penalty=jnp.asarray(np.diag(ref.R)),
        terminal_weights=jnp.asarray(np.diag(ref.Qf)),
    )
    obstacles = []
    if ref.obstacles:
        obstacles = [
            trajrep.Circle(
                jnp.asarray([c.center for c in ref.obstacles]),
                jnp.asarray([c.radius for c in ref.obstacles]),
            )
        ]
    cons = trajrep.Constraints(
        sys_,
        u_lower=ref.u_lower,
        u_upper=ref.u_upper,
        q_lower=ref.q_lower,
        q_upper=ref.q_upper,
        goal=jnp.asarray(ref.goal),
        obstacles=obstacles,
    )
    return trajrep.Problem(
        sys_,
        task,
        q0=jnp.asarray(ref.q0),
        u0=jnp.asarray(ref.u_guess),
        horizon=ref.horizon,
        num_steps=ref.num_steps,
        constraints=cons,
    )


def run(ref: PlanningProblem, solver=None, ipopt: bool = True) -> dict:
    """Solve ``ref`` with trajrep (``solver``, default ``InteriorPoint()``) and IPOPT; the
    record of both, judged by the same NumPy code."""
    import jax

    import trajrep

    from .planning_ipopt import solve_ipopt

    solver = trajrep.InteriorPoint() if solver is None else solver
    problem = trajrep_problem(ref)
    t0 = time.perf_counter()
    sol = jax.block_until_ready(trajrep.solve(problem, solver))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    sol = jax.block_until_ready(trajrep.solve(problem, solver))
    t_tr = time.perf_counter() - t0
    U = np.asarray(sol.controls)
    X = rollout(ref, U)
    viol = violations(ref, X, U)
    rec = dict(
        problem=ref.name,
        N=ref.num_steps,
        trajrep=dict(
            status=sol.status_name,
            reason=sol.reason_name if hasattr(sol, "reason_name") else "",
            objective=objective(ref, X, U),
            max_violation=max(viol.values()),
            iterations=int(sol.num_steps + sol.num_rejected),
            time_s=t_tr,
            first_call_s=first,
        ),
    )
    if ipopt:
        ip = solve_ipopt(ref, repeats=1)
        rec["ipopt"] = dict(
            status=ip["status"],
            success=ip["success"],
            objective=ip["objective"],
            max_violation=ip["max_violation"],
            iterations=ip["iterations"],
            time_s=ip["time_s"],
        )
        a, b = rec["trajrep"]["objective"], ip["objective"]
        rec["objective_rel_diff"] = abs(a - b) / max(abs(b), 1e-300)
    return rec


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="*", help="problem names (default: all)")
    parser.add_argument("--json", metavar="FILE", help="write the records")
    parser.add_argument("--list", action="store_true", help="list the problems and exit")
    parser.add_argument("--no-ipopt", action="store_true", help="trajrep only")
    args = parser.parse_args(argv)
    suite = problems()
    if args.list:
        for p in suite:
            print(f"{p.name:<28} N={p.num_steps:<5} {p.source}")
        return 0
    import trajrep

    trajrep.setup_application()
    head = (
        f"{'problem':<28} {'N':>5} {'trajrep':>22} {'IPOPT':>18} {'objective trajrep':>18} "
        f"{'rel diff':>8} {'viol tr':>8} {'it tr':>5} {'it ip':>5} {'tr s':>7} {'ip s':>7}"
    )
    print(head)
    print("-" * len(head))
    rows = []
    for ref in suite:
        if args.only and ref.name not in args.only:
            continue
        r = run(ref, ipopt=not args.no_ipopt)
        tr, ip = r["trajrep"], r.get("ipopt", {})
        print(
            f"{ref.name:<28} {ref.num_steps:>5} {tr['status'] + ' ' + tr['reason']:>22} "
            f"{ip.get('status', '-')[:18]:>18} {tr['objective']:>18.10g} "
            f"{r.get('objective_rel_diff', float('nan')):>8.1e} {tr['max_violation']:>8.1e} "
            f"{tr['iterations']:>5} {ip.get('iterations', -1):>5} {tr['time_s']:>7.3f} "
            f"{ip.get('time_s', float('nan')):>7.3f}",
            flush=True,
        )
        rows.append(r)
    if args.json:
        tmp = args.json + ".tmp"
        with open(tmp, "w") as f:
            json.dump(rows, f, indent=1, default=float)
        import os

        os.replace(tmp, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
