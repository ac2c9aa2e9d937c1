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
are. :func:`trailer_dock` (a car with one trailer, :class:`~trajrep.systems.TrailerCar`)
has no public source; it is defined here. Solve them with :class:`~trajrep.InteriorPoint`.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from ._constraints import Circle, Constraints
from ._problem import Problem
from ._task import ScalarTaskMap
from .paper import Circle as CirclePath
from .systems import TrailerCar, Unicycle

__all__ = [
    "CAR_RADIUS",
    "PROBLEMS",
    "SIM3_U_MAX",
    "TRAILER_LENGTH",
    "Pose",
    "car_escape",
    "car_escape_circles",
    "car_escape_control",
    "parallel_park",
    "problem",
    "simulation3",
    "three_obstacles",
    "trailer_dock",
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


def _goal_problem(q0, qf, horizon, num_steps, Q, R, Qf, u0, system=None, **bounds) -> Problem:
    system = Unicycle() if system is None else system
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
        u0=(
            jnp.asarray(u0, dtype=float)
            if np.ndim(u0)
            else lambda t: jnp.full((system.control_dim,), u0) + 0.0 * t
        ),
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


def car_escape_circles() -> list[Circle]:
    """The 170 circles of :func:`car_escape` (radius 0.5) as one vectorised :class:`Circle`
    (170 rows per node), in the source's order: 30 each on
    ``x = 0, 5, 10`` (``0 <= y <= 5``), 50 on ``y = 0`` (``0 <= x <= 10``), 15 each on
    ``y = 5`` over ``[0, 3]`` and ``[5, 8]`` (Julia's ``range(a, stop=b, length=s)``)."""
    s1, s2, s3 = 30, 50, 15
    centres = (
        [(0.0, y) for y in np.linspace(0, 5, s1)]
        + [(5.0, y) for y in np.linspace(0, 5, s1)]
        + [(10.0, y) for y in np.linspace(0, 5, s1)]
        + [(x, 0.0) for x in np.linspace(0, 10, s2)]
        + [(x, 5.0) for x in np.linspace(0, 3, s3)]
        + [(x, 5.0) for x in np.linspace(5, 8, s3)]
    )
    return [Circle(jnp.array(centres, dtype=float), 0.5)]


def car_escape_control(num_steps: int, horizon: float = 3.0, speed: float = 4.5) -> np.ndarray:
    """The initial control of :func:`car_escape`, ``(N + 1, 2)`` samples: arcs and straights
    around the middle wall at the constant speed ``speed``, the last two in reverse.

    The route from ``(2.5, 2.5)``, heading 0: left quarter circle of radius 1.5 to ``(4, 4)``;
    up to ``(4, 4.6)``; right quarter circle of radius 1.3 through the left gap to ``(5.3,
    5.9)``; along ``y = 5.9`` to ``(7.7, 5.9)``; right quarter circle of radius 1.3 through
    the right gap to ``(9, 4.6)``; down to ``(9, 1.5)``; in reverse, a quarter circle of
    radius 1 back to heading 0 at ``(8, 2.5)`` and straight back to the goal. 14.6 long: at
    speed 4.5 (every sample within the bounds 5) the horizon ends in the reversing arc (the
    rollout ends at ``(8.25, 2.04, -0.63)``);
    each piece's ``(v, ω)`` is held on the samples in its time span. The rollout keeps clear
    of every circle. ``benchmarks.planning_problems.car_escape_guess_control`` is the same.
    """
    quarter = np.pi / 2
    route = [  # (length, turn rate / speed, direction)
        (1.5 * quarter, 1 / 1.5, 1.0),
        (0.6, 0.0, 1.0),
        (1.3 * quarter, -1 / 1.3, 1.0),
        (2.4, 0.0, 1.0),
        (1.3 * quarter, -1 / 1.3, 1.0),
        (3.1, 0.0, 1.0),
        (1.0 * quarter, 1.0, -1.0),
        (0.5, 0.0, -1.0),
    ]
    ends = np.cumsum([length for length, _, _ in route]) / speed
    ts = np.linspace(0.0, 1.0, num_steps + 1) * horizon
    k = np.minimum(np.searchsorted(ends, ts, side="right"), len(route) - 1)
    v = np.array([d * speed for _, _, d in route])[k]
    w = np.array([c * speed for _, c, _ in route])[k]
    return np.stack([v, w], axis=-1)


def car_escape(num_steps: int = 100) -> Problem:
    """The unicycle escapes a U-shaped trap of 170 circles to a goal beyond its front wall.

    From ``(2.5, 2.5, 0)`` to the goal ``(7.5, 2.5, 0)`` (a terminal equality) in ``T = 3``
    s; ``Q = 1e-3 I``, ``R = 1e-2 I``, ``Q_f = 100 I``; ``|u_i| <= 5``; the 170 circles of
    radius 0.5 of :func:`car_escape_circles` (walls ``x = 0, 5, 10`` and ``y = 0``, and the
    top walls ``y = 5`` over ``[0, 3]`` and ``[5, 8]``: two cells side by side, open at the
    top at ``3 < x < 5`` and ``8 < x < 10``), at every node ``1..N``. The car must drive up
    out of its cell, over the middle wall and down into the goal's cell.

    Source: ALTRO, ``Altro.jl`` ``problems/dubins_car.jl``, ``DubinsCar(:escape)`` (the same
    numbers as ``Altro.jl`` ``problems/car_escape.jl``): ``N = 101`` knots (100 intervals
    here), ``tf = 3``; no car radius (the circles' ``r = 0.5`` as given). The duplicated
    corner circles of the source are kept.

    Initial control: :func:`car_escape_control`, arcs and straights at speed 4.5 around the
    middle wall (the source starts from ``u = (1, 1)`` *and* a state guess through
    waypoints, which a control-only solver cannot take). From the naive constant
    ``u = (1, 1)`` and its rollout (the car circles inside its cell) InteriorPoint stops at
    ``max_steps`` (200 steps, stuck at the cell's wall ``x = 4.5``, 3 from the goal) and
    IPOPT declares the problem locally infeasible (N = 100).
    """
    return _goal_problem(
        q0=[2.5, 2.5, 0.0],
        qf=[7.5, 2.5, 0.0],
        horizon=3.0,
        num_steps=num_steps,
        Q=1e-3,
        R=1e-2,
        Qf=100.0,
        u0=car_escape_control(num_steps),
        u_lower=-5.0,
        u_upper=5.0,
        obstacles=car_escape_circles(),
    )


TRAILER_LENGTH = 1.0
"""``d`` (hitch to trailer axle) of :func:`trailer_dock`."""


def trailer_dock(num_steps: int = 100) -> Problem:
    """A car with one trailer (:class:`~trajrep.systems.TrailerCar`) backs it into a dock.

    The state is the trailer's pose and the hitch angle, ``q = (x, y, θ, β)``, the control the
    car's speed and yaw rate. From ``(0, 0, 0, 0)`` (the trailer at the origin facing ``+x``,
    the car in line ahead of it) to the goal ``(2, -2, π/2, 0)`` (a terminal equality: the
    trailer's axle at the dock, facing ``+y``, the car straight ahead of it) in ``T = 12``
    s; ``Q = 1e-2 I``, ``R = 1e-2 I``, ``Q_f = 100 I``; ``|v| <= 1``, ``|ω| <= 1`` (speed
    and turn-rate limits); the jack-knife limit ``|β| <= π/2`` (a state bound); the dock's
    two side posts, circles of radius 0.6 at ``(1.1, -2.3)`` and ``(2.9, -2.3)``, and its back
    wall, radius 0.8 at ``(2, -3.4)``, kept clear by the trailer's axle point. The dock opens
    upwards, so the trailer, which must end facing up, enters it backwards: the car drives
    forward past the dock and reverses into it.

    Source: none; this problem is our own (no public truck-trailer benchmark could be
    checked: the CasADi/rockit truck-trailer examples are two-trailer, free-time and were
    not available). The model is LaValle's (see :class:`~trajrep.systems.TrailerCar`); the
    jack-knife bound ``|β| <= π/2`` is the usual one; the weights are those of
    :func:`parallel_park`. :data:`TRAILER_LENGTH` ``= 1``.

    Initial control: the constant ``u = (0.1, 0.1)`` (the car creeps forward, turning). The
    optimum drives forward to ``x ≈ 2.4``, then reverses into the dock with both control
    bounds active; the jack-knife bound is not (``max |β| = 0.72``).
    """
    return _goal_problem(
        q0=[0.0, 0.0, 0.0, 0.0],
        qf=[2.0, -2.0, jnp.pi / 2, 0.0],
        horizon=12.0,
        num_steps=num_steps,
        Q=1e-2,
        R=1e-2,
        Qf=100.0,
        u0=0.1,
        system=TrailerCar(TRAILER_LENGTH),
        u_lower=-1.0,
        u_upper=1.0,
        q_lower=[-jnp.inf, -jnp.inf, -jnp.inf, -jnp.pi / 2],
        q_upper=[jnp.inf, jnp.inf, jnp.inf, jnp.pi / 2],
        obstacles=[
            Circle(jnp.array([1.1, -2.3]), 0.6),
            Circle(jnp.array([2.9, -2.3]), 0.6),
            Circle(jnp.array([2.0, -3.4]), 0.8),
        ],
    )


PROBLEMS = {
    "parallel_park": parallel_park,
    "three_obstacles": three_obstacles,
    "simulation3": simulation3,
    "car_escape": car_escape,
    "trailer_dock": trailer_dock,
}
"""The ready-made problems by name (each a function of ``num_steps``)."""


def problem(name: str, num_steps: int | None = None) -> Problem:
    """The ready-made problem ``name`` (see :data:`PROBLEMS`), at its default ``N`` or
    ``num_steps``."""
    if name not in PROBLEMS:
        raise ValueError(f"unknown planning problem {name!r}; choose one of {sorted(PROBLEMS)}")
    make = PROBLEMS[name]
    return make() if num_steps is None else make(num_steps)
