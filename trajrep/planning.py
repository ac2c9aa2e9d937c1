"""Standard constrained motion-planning problems, ready-made beside :mod:`trajrep.paper`.

Each function returns a :class:`~trajrep.Problem` with
:class:`~trajrep.Constraints`, defined as its public source defines it, on
trajrep's discretisation: ``N`` grid intervals, the control sampled at the
``N + 1`` nodes and linear in between, one RK4 step per interval, the running
cost by the trapezoid rule. The objective is

    J = 1/2 int (q - q_ref)^T Q (q - q_ref) dt + 1/2 int u^T R u dt
        + 1/2 (q(T) - q_ref(T))^T Q_f (q(T) - q_ref(T)),

trajrep's K1 task map (6) with per-output ``weights`` (``diag Q``),
per-channel ``control_penalty`` (``diag R``) and ``terminal_weights``
(``diag Q_f``). The sources (ALTRO's Julia packages) hold the control constant
per interval and sum the running cost by a left-rectangle rule, so the optimal
values here are not theirs; the weights, bounds, goals, horizons and geometry
are. Solve them with :class:`~trajrep.InteriorPoint`.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array

from ._constraints import Circle, Constraints
from ._problem import Problem
from ._task import ScalarTaskMap
from .paper import Circle as CirclePath
from .systems import Unicycle

__all__ = [
    "CAR_RADIUS",
    "PROBLEMS",
    "SIM3_U_MAX",
    "Pose",
    "parallel_park",
    "problem",
    "simulation3",
    "three_obstacles",
]

CAR_RADIUS = 0.175
"""The car's radius in ALTRO's Dubins-car problems (``RobotZoo.DubinsCar``, "radius of a
Roomba"); each obstacle is inflated by it."""

SIM3_U_MAX = 7.0
"""``u_max`` of the bounded Simulation 3 (:func:`simulation3`)."""


class Pose(eqx.Module):
    """A constant desired output ``y_d(t) = value`` (the goal pose the running cost pulls to)."""

    value: Array

    def __call__(self, t):
        return jnp.asarray(self.value, dtype=jnp.result_type(t, float))


def _goal_problem(q0, qf, horizon, num_steps, Q, R, Qf, u0, **bounds) -> Problem:
    system = Unicycle()
    qf = jnp.asarray(qf, dtype=float)
    task = ScalarTaskMap(
        Pose(qf),
        weights=jnp.asarray(Q, dtype=float),
        control_penalty=jnp.asarray(R, dtype=float),
        terminal_weights=jnp.asarray(Qf, dtype=float),
    )
    constraints = Constraints(system, goal=qf, **bounds)
    return Problem(
        system,
        task,
        q0=jnp.asarray(q0, dtype=float),
        u0=lambda t: jnp.full((2,), u0) + 0.0 * t,
        horizon=horizon,
        num_steps=num_steps,
        constraints=constraints,
    )


def parallel_park(num_steps: int = 100) -> Problem:
    """Parallel park of the unicycle (Dubins car): 1 m sideways in 3 s inside a narrow box.

    From ``(0, 0, 0)`` to the goal ``(0, 1, 0)`` (a terminal equality) in ``T = 3`` s;
    ``Q = 1e-2 I``, ``R = 1e-2 I``, ``Q_f = 100 I`` (towards the goal); ``|u_i| <= 2``;
    ``x in [-0.25, 0.25]``, ``y in [-0.001, 1.001]``, the heading free.

    Source: ALTRO (Howell, Jackson, Manchester, IROS 2019), ``Altro.jl``
    ``problems/parallel_park.jl`` (``ParallelPark()``: ``N = 101`` knots, i.e. 100
    intervals here; the paper-era version has 51 knots, ``num_steps=50``). The state
    bounds hold at every node (the source skips the goal knot, which is inside them).

    Initial control: ALTRO's constant ``u = (0.1, 0.1)``. (A zero control does not
    work: at ``u = 0``, heading 0, the linearised car cannot move sideways.)
    """
    return _goal_problem(
        q0=[0.0, 0.0, 0.0],
        qf=[0.0, 1.0, 0.0],
        horizon=3.0,
        num_steps=num_steps,
        Q=1e-2,
        R=1e-2,
        Qf=100.0,
        u0=0.1,
        u_lower=-2.0,
        u_upper=2.0,
        q_lower=[-0.25, -0.001, -jnp.inf],
        q_upper=[0.25, 1.001, jnp.inf],
    )


def three_obstacles(num_steps: int = 100) -> Problem:
    """The unicycle past three circles on the diagonal, from ``(0, 0, 0)`` to ``(3, 3, 0)``.

    ``T = 5`` s, ``Q = I``, ``R = 0.5 I``, ``Q_f = 10 I``; circles centred at ``(0.75,
    0.75)``, ``(1.5, 1.5)`` and ``(2.25, 2.25)``, radius ``0.25`` plus the car's
    :data:`CAR_RADIUS`; ``0 <= u_1 <= 3`` (forward only), ``|u_2| <= 3``; the goal as a
    terminal equality.

    Source: ALTRO, ``Altro.jl`` ``problems/dubins_car.jl``,
    ``DubinsCar(:three_obstacles)`` (``N = 101`` knots: 100 intervals). The obstacles hold
    at every node ``1..N``.

    Initial control: ALTRO's constant ``u = (0.01, 0.01)`` (the car creeps 5 cm). The
    problem has several local minima (which side of the circles); from this start the
    solution passes them on the lower right.
    """
    r = 0.25 + CAR_RADIUS
    return _goal_problem(
        q0=[0.0, 0.0, 0.0],
        qf=[3.0, 3.0, 0.0],
        horizon=5.0,
        num_steps=num_steps,
        Q=1.0,
        R=0.5,
        Qf=10.0,
        u0=0.01,
        u_lower=[0.0, -3.0],
        u_upper=[3.0, 3.0],
        obstacles=[Circle(jnp.array([c, c]), r) for c in (0.75, 1.5, 2.25)],
    )


def simulation3(
    num_steps: int = 1000, u_max: float | None = SIM3_U_MAX, rho: float = 1e-2
) -> Problem:
    """The paper's Simulation 3 with actuator limits ``|u_i| <= u_max``.

    The unicycle from rest at the origin tracks the unit circle over ``T = 10`` s (K1,
    weights 1) with the control penalty ``(rho/2) ||u||^2``; ``rho = 1e-2`` because the
    paper's ``rho = 0`` has no proper discrete minimiser (the sampled RK4 step is nearly
    blind to controls alternating sample by sample). The unconstrained optimum at
    ``N = 1000`` has ``max |u_i| = 10.3`` (the car backs up and turns hard to catch the
    circle, which starts 1 m away); :data:`SIM3_U_MAX` ``= 7`` is about 2/3 of it, so
    that both bounds are active for the first two seconds. ``u_max=None``: no bounds.

    Initial control: the paper's ``u_0 = (pi/5, pi/5)``.
    """
    system = Unicycle()
    T = 10.0
    bounds = {} if u_max is None else dict(u_lower=-u_max, u_upper=u_max)
    return Problem(
        system,
        ScalarTaskMap(CirclePath(T), control_penalty=rho),
        q0=jnp.zeros(3),
        u0=lambda t: jnp.full((2,), jnp.pi / 5) + 0.0 * t,
        horizon=T,
        num_steps=num_steps,
        constraints=Constraints(system, **bounds),
    )


PROBLEMS = {
    "parallel_park": parallel_park,
    "three_obstacles": three_obstacles,
    "simulation3": simulation3,
}
"""The ready-made problems by name (each a function of ``num_steps``)."""


def problem(name: str, num_steps: int | None = None) -> Problem:
    """The ready-made problem ``name`` (see :data:`PROBLEMS`), at its default ``N`` or
    ``num_steps``."""
    if name not in PROBLEMS:
        raise ValueError(f"unknown planning problem {name!r}; choose one of {sorted(PROBLEMS)}")
    make = PROBLEMS[name]
    return make() if num_steps is None else make(num_steps)
