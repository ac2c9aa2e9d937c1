"""Constrained motion-planning benchmarks on trajrep's discretisation (NumPy only).

The reference side of the constrained-planning comparison: the problems, defined once in plain
NumPy, and the exact discrete objective and constraint residuals that both the CasADi + IPOPT
reference (:mod:`benchmarks.planning_ipopt`) and trajrep's own solver evaluate.

Discretisation (that of :class:`trajrep.RK4` and ``benchmarks/casadi_peer.py``): the uniform grid
``t_k = k h``, ``h = T/N``, ``k = 0..N``; the control is *sampled*, ``N + 1`` samples ``u_k``,
linear in between; one classical RK4 step per interval with the stage controls
``(u_k, (u_k + u_{k+1})/2, (u_k + u_{k+1})/2, u_{k+1})`` (which is exactly RK4 applied to the
ODE under the linear interpolation of the samples).

Objective (:func:`objective`), one formula on the grid::

    J = h/2 Σ_k w_k [(q_k - r_k)ᵀ Q (q_k - r_k) + u_kᵀ R u_k] + (q_N - r_N)ᵀ Qf (q_N - r_N) / 2

with the trapezoid weights ``w = (1/2, 1, ..., 1, 1/2)`` and the reference ``r_k`` at the nodes
(the goal ``q_f`` at every node for the goal problems, the paper's circle for Simulation 3).

Constraints (:func:`violations`): ``q_0`` fixed; the RK4 defects; control bounds at every
sample (the control is linear between samples, so samples within the bounds mean the whole
control is); state bounds and obstacles ``r² - |p - c|² <= 0`` at every node; the goal as a
terminal equality ``q_N = q_f``.

Sources, and how they differ from what is defined here. The goal problems are the Dubins-car
benchmarks of ALTRO (T. A. Howell, B. E. Jackson, Z. Manchester, "ALTRO: A Fast Solver for
Constrained Trajectory Optimization", IROS 2019), as the Robotic Exploration Lab's Julia
packages define them: the model ``RobotZoo.DubinsCar`` (``RobotZoo.jl``, ``src/car.jl``) and
the problems in ``Altro.jl`` ``problems/parallel_park.jl`` and ``problems/dubins_car.jl``
(``DubinsCar(:three_obstacles)``), the successors of the paper-era
``TrajectoryOptimization.jl`` ``problems/`` files, which differ in places (said per problem).
``TrajOptProblems.jl`` was not available to check; the numbers are ``Altro.jl``'s. The
sources' objective is ``LQRObjective(Q, R, Qf, xf, N)``: stage cost
``1/2 (x - xf)ᵀQ(x - xf) + 1/2 uᵀRu`` on knots ``1..N-1`` times ``dt`` (``Altro.jl`` writes
``LQRObjective(Q*dt, R*dt, Qf, xf, N)``: a left-rectangle rule), with one control per interval
held constant (the paper-era files discretise by ``rk3(model)``), and the terminal cost
``1/2 (x_N - xf)ᵀQf(x_N - xf)``. Here the quadrature is the trapezoid rule over all nodes and
the control is sampled (linear between samples), so the optimal values are *not* ALTRO's; the
weights, bounds, goals, horizons and geometry are. "N" here is the number of intervals (Julia's
``N`` counts knot points: ``N = 101`` knots is ``N = 100`` intervals here). The car escape is
``Altro.jl`` ``problems/dubins_car.jl`` ``DubinsCar(:escape)`` too. The trailer dock
(:func:`trailer_dock`, a car pulling one trailer, :func:`trailer_car_field`) has no public
source: it is defined here.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

__all__ = [
    "CAR_RADIUS",
    "SIM3_U_MAX",
    "Circle",
    "FIELDS",
    "TRAILER_LENGTH",
    "PlanningProblem",
    "car_escape",
    "car_escape_circles",
    "circle_reference",
    "constraint_values",
    "max_violation",
    "objective",
    "parallel_park",
    "rk4_step",
    "rollout",
    "simulation3",
    "straight_line",
    "three_obstacles",
    "trailer_car_field",
    "trailer_dock",
    "unicycle_field",
    "violations",
]

CAR_RADIUS = 0.175
"""Radius of the car, ``RobotZoo.DubinsCar(; radius=0.175)`` ("radius of a Roomba",
``RobotZoo.jl`` ``src/car.jl``); ALTRO inflates each obstacle by it."""

SIM3_U_MAX = 7.0
"""``u_max`` of the bounded Simulation 3 (:func:`simulation3`); see there how it was chosen."""


@dataclasses.dataclass(frozen=True)
class Circle:
    """A circular obstacle ``|p - center| >= radius`` for the position ``p = (q_0, q_1)``.

    ``radius`` is the *inflated* radius (obstacle plus car), the one the constraint uses.
    """

    center: tuple[float, float]
    radius: float

    def value(self, positions: np.ndarray) -> np.ndarray:
        """``r² - |p - c|²`` (``<= 0`` is feasible) for positions of shape ``(..., 2)``."""
        d = np.asarray(positions)[..., :2] - np.asarray(self.center)
        return self.radius**2 - np.sum(d**2, axis=-1)


@dataclasses.dataclass(frozen=True, eq=False)
class PlanningProblem:
    """A constrained tracking / planning problem on trajrep's grid.

    Dynamics ``q' = F(q, u)``, the vector field :data:`FIELDS` ``[dynamics]`` with the
    ``parameters``: the unicycle ``q' = (u_0 cos q_2, u_0 sin q_2, u_1)``, ``q = (x, y, θ)``,
    ``u = (v, ω)`` (the default), or the car with one trailer (:func:`trailer_car_field`).

    Attributes:
        name: a short identifier.
        horizon: ``T``.
        num_steps: ``N`` (intervals; ``N + 1`` nodes and control samples).
        q0: the fixed initial state ``(n,)``.
        reference: ``r_k``, the state the running cost pulls towards, ``(N + 1, n)``.
        Q, R, Qf: the weights ``(n, n)``, ``(m, m)``, ``(n, n)`` of :func:`objective`.
        u_lower, u_upper: control bounds ``(m,)`` at every sample (``±inf``: none).
        q_lower, q_upper: state bounds ``(n,)`` at every node (``±inf``: none).
        obstacles: circles to stay out of, at every node.
        goal: the terminal equality ``q_N = goal``, or ``None``.
        u_guess, q_guess: the initial guess both solvers start from, ``(N + 1, m)`` and
            ``(N + 1, n)`` (``q_guess`` need not be dynamically consistent).
        guess: how the guess was made, in words.
        source: where the problem's numbers come from.
        dynamics: the key of the vector field in :data:`FIELDS`.
        parameters: its parameters after ``(q, u)`` (the trailer length).
    """

    name: str
    horizon: float
    num_steps: int
    q0: np.ndarray
    reference: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    Qf: np.ndarray
    u_lower: np.ndarray
    u_upper: np.ndarray
    q_lower: np.ndarray
    q_upper: np.ndarray
    obstacles: tuple[Circle, ...] = ()
    goal: np.ndarray | None = None
    u_guess: np.ndarray | None = None
    q_guess: np.ndarray | None = None
    guess: str = ""
    source: str = ""
    dynamics: str = "unicycle"
    parameters: tuple[float, ...] = ()

    def field(self, q: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``F(q, u)``, row-wise on stacks ``q (..., n)``, ``u (..., m)``."""
        return FIELDS[self.dynamics](q, u, *self.parameters)

    @property
    def state_dim(self) -> int:
        return self.q0.shape[0]

    @property
    def control_dim(self) -> int:
        return self.R.shape[0]

    @property
    def step(self) -> float:
        """``h = T / N``."""
        return self.horizon / self.num_steps

    @property
    def ts(self) -> np.ndarray:
        """The nodes ``t_k = k T / N`` (as trajrep's ``TimeGrid.ts``)."""
        return np.linspace(0.0, 1.0, self.num_steps + 1) * self.horizon

    @property
    def trapezoid_pattern(self) -> np.ndarray:
        """``w = (1/2, 1, ..., 1, 1/2)``; trajrep's ``TimeGrid.trapezoid_weights`` is ``h w``."""
        w = np.ones(self.num_steps + 1)
        w[[0, -1]] = 0.5
        return w


# --- Dynamics and the discretisation. -------------------------------------------------


def unicycle_field(q: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``q' = (u_0 cos q_2, u_0 sin q_2, u_1)``; ``q (..., 3)``, ``u (..., 2)``, broadcasting."""
    q, u = np.asarray(q), np.asarray(u)
    return np.stack([u[..., 0] * np.cos(q[..., 2]), u[..., 0] * np.sin(q[..., 2]), u[..., 1]], -1)


def trailer_car_field(q: np.ndarray, u: np.ndarray, d: float) -> np.ndarray:
    """The car with one trailer hitched at its rear axle (``trajrep.systems.TrailerCar``).

    ``q = (x, y, θ, β)``: the trailer's axle midpoint, its heading, and the hitch angle
    ``β = θ_car - θ``; ``u = (v, ω)``: the car's speed (at its rear axle, the hitch) and yaw
    rate; ``d`` the hitch-to-trailer-axle length::

        q' = (v cos β cos θ, v cos β sin θ, (v/d) sin β, ω - (v/d) sin β)

    ``q (..., 4)``, ``u (..., 2)``, broadcasting.
    """
    q, u = np.asarray(q), np.asarray(u)
    theta, beta, v, w = q[..., 2], q[..., 3], u[..., 0], u[..., 1]
    turn = v * np.sin(beta) / d
    along = v * np.cos(beta)
    return np.stack([along * np.cos(theta), along * np.sin(theta), turn, w - turn], -1)


FIELDS: dict[str, Callable[..., np.ndarray]] = {
    "unicycle": unicycle_field,
    "trailer_car": trailer_car_field,
}
"""The vector fields ``F(q, u, *parameters)`` by :attr:`PlanningProblem.dynamics`."""


def rk4_step(
    q: np.ndarray, ua: np.ndarray, ub: np.ndarray, h: float, field: Callable = unicycle_field
) -> np.ndarray:
    """One RK4 step of ``field`` (default the unicycle's) with the stage controls
    ``(ua, um, um, ub)``, ``um = (ua + ub)/2`` (``trajrep._integrate._rk4_step_stages``); works
    row-wise on stacks of intervals."""
    um = 0.5 * (ua + ub)
    k1 = field(q, ua)
    k2 = field(q + 0.5 * h * k1, um)
    k3 = field(q + 0.5 * h * k2, um)
    k4 = field(q + h * k3, ub)
    return q + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def rollout(problem: PlanningProblem, U: np.ndarray) -> np.ndarray:
    """The states ``(N + 1, n)`` at the nodes from ``q0`` under the samples ``U (N + 1, m)``."""
    U = np.asarray(U, dtype=float)
    h = problem.step
    Q_states = np.empty((problem.num_steps + 1, problem.state_dim))
    Q_states[0] = problem.q0
    for k in range(problem.num_steps):
        Q_states[k + 1] = rk4_step(Q_states[k], U[k], U[k + 1], h, problem.field)
    return Q_states


# --- Objective and constraints. ---------------------------------------------------------


def objective(problem: PlanningProblem, Q_states: np.ndarray, U: np.ndarray) -> float:
    """``h/2 Σ_k w_k [(q_k - r_k)ᵀQ(q_k - r_k) + u_kᵀRu_k] + (q_N - r_N)ᵀQf(q_N - r_N)/2``.

    ``Q_states (N + 1, n)``, ``U (N + 1, m)``; ``w`` the trapezoid pattern (1/2 at both ends),
    ``r`` the problem's reference. For Simulation 3 (``Q = I``, ``R = ρ I``, ``Qf = 0``) this
    is trajrep's ``e_T`` of the K1 task map plus its control penalty ``(ρ/2) ||u||²``.
    """
    X, U = np.asarray(Q_states, dtype=float), np.asarray(U, dtype=float)
    e = X - problem.reference
    stage = np.einsum("ki,ij,kj->k", e, problem.Q, e) + np.einsum("ki,ij,kj->k", U, problem.R, U)
    running = 0.5 * problem.step * float(problem.trapezoid_pattern @ stage)
    return running + 0.5 * float(e[-1] @ problem.Qf @ e[-1])


def constraint_values(problem: PlanningProblem, Q_states: np.ndarray, U: np.ndarray) -> dict:
    """The violation of every constraint, each as a nonnegative array (0 where satisfied).

    Keys: ``initial`` ``|q_0 - q0|``; ``defects`` ``|RK4(q_k, u_k, u_{k+1}) - q_{k+1}|``
    (``(N, n)``); ``control`` the excess over the control bounds (``(N + 1, m)``); ``state``
    the excess over the state bounds at every node; ``obstacles`` ``max(0, r² - |p - c|²)``
    (``(N + 1, n_obs)``); ``terminal`` ``|q_N - goal|`` (empty without a goal).
    """
    X, U = np.asarray(Q_states, dtype=float), np.asarray(U, dtype=float)
    pos = lambda a: np.maximum(a, 0.0)  # noqa: E731
    with np.errstate(invalid="ignore"):  # inf - inf never happens; inf bounds give -inf
        control = pos(np.maximum(U - problem.u_upper, problem.u_lower - U))
        state = pos(np.maximum(X - problem.q_upper, problem.q_lower - X))
    obstacles = (
        pos(np.stack([c.value(X) for c in problem.obstacles], axis=-1))
        if problem.obstacles
        else np.zeros((X.shape[0], 0))
    )
    terminal = np.abs(X[-1] - problem.goal) if problem.goal is not None else np.zeros(0)
    return dict(
        initial=np.abs(X[0] - problem.q0),
        defects=np.abs(rk4_step(X[:-1], U[:-1], U[1:], problem.step, problem.field) - X[1:]),
        control=control,
        state=state,
        obstacles=obstacles,
        terminal=terminal,
    )


def violations(problem: PlanningProblem, Q_states: np.ndarray, U: np.ndarray) -> dict:
    """The largest violation of each kind of constraint (see :func:`constraint_values`)."""
    return {
        k: float(np.max(v, initial=0.0)) for k, v in constraint_values(problem, Q_states, U).items()
    }


def max_violation(problem: PlanningProblem, Q_states: np.ndarray, U: np.ndarray) -> float:
    """The largest violation of any constraint (absolute, each in its own units)."""
    return max(violations(problem, Q_states, U).values())


# --- The problems. ----------------------------------------------------------------------


def _box(values, n) -> np.ndarray:
    return np.broadcast_to(np.asarray(values, dtype=float), (n,)).copy()


def straight_line(q0, qf, num_steps) -> np.ndarray:
    """The states ``(N + 1, n)`` on the straight line from ``q0`` to ``qf`` (an alternative
    guess, not dynamically consistent)."""
    s = np.linspace(0.0, 1.0, num_steps + 1)[:, None]
    return (1.0 - s) * np.asarray(q0) + s * np.asarray(qf)


def _with_guess(fields: dict, u: float, what: str) -> PlanningProblem:
    """The problem with the constant control ``u`` and its RK4 rollout as the initial guess."""
    p = PlanningProblem(**fields)
    u_guess = np.full((p.num_steps + 1, p.control_dim), float(u))
    return dataclasses.replace(
        p,
        u_guess=u_guess,
        q_guess=rollout(p, u_guess),
        guess=f"control: constant {u:.4g} in every component ({what}); states: its RK4 rollout",
    )


def parallel_park(num_steps: int = 100) -> PlanningProblem:
    """Parallel park of the unicycle: sideways by 1 m in 3 s inside a narrow box.

    From ``(0, 0, 0)`` to the goal ``(0, 1, 0)`` (terminal equality) in ``T = 3`` s;
    ``Q = 1e-2 I``, ``R = 1e-2 I``, ``Qf = 100 I``; ``|u_i| <= 2``; ``x ∈ [-0.25, 0.25]``,
    ``y ∈ [-0.001, 1.001]``, ``θ`` free. ``num_steps`` 50 or 100.

    Source: ``Altro.jl`` ``problems/parallel_park.jl`` (``ParallelPark()``)::

        N = 101; tf = 3.
        x0 = [0., 0., 0.]; xf = [0., 1., 0.]
        Qf = 100.0*I; Q = (1e-2)*I; R = (1e-2)*I
        u_bnd = 2.
        x_min = [-0.25, -0.001, -Inf]; x_max = [0.25, 1.001, Inf]
        con_bnd = ConstraintVals(bnd, 1:N-1); con_goal = ConstraintVals(goal, N:N)
        U = [fill(0.1,m) for k = 1:N-1]

    (the same numbers as ``TrajectoryOptimization.jl`` ``problems/car_3obs.jl``,
    ``DubinsCar(:parallel_park)``). Ambiguities and choices: (i) the paper-era
    ``TrajectoryOptimization.jl`` ``problems/parallel_park.jl`` has ``N = 51``, ``dt = 0.06``
    and ``u_bnd = [1, 1.5]``, and ``Altro.jl`` ``DubinsCar(:parallel_park)`` moves the goal to
    ``(0, 1.5, 0)`` (``d = 1.5``); the numbers taken here (``u_bnd = 2``, goal ``(0, 1, 0)``)
    are ``ParallelPark()``'s, and ``N = 50`` intervals are the paper-era ``N = 51`` knots.
    (ii) The sources bound the state on knots ``1:N-1`` or ``2:N-1`` (the goal knot carries the
    equality); here the bounds hold at every node, which changes nothing (``q0`` and the goal
    lie inside the box). (iii) The control bound holds at every sample, the last one included
    (Julia has no control at knot N).

    Initial guess: ALTRO's constant control ``u = (0.1, 0.1)`` and its RK4 rollout (a
    dynamically consistent guess, which a control-only solver can start from too). IPOPT
    reaches the same optimum from the straight line start->goal for the states (``x = θ = 0``,
    ``y`` from 0 to 1) with the same control. A *zero* control does not work: at ``u = 0``,
    ``θ = 0`` the linearised dynamics cannot move ``y`` at all (``∂ẏ/∂θ = u_0 cos θ = 0``,
    ``∂ẏ/∂u = (sin θ, 0) = 0``), and IPOPT stops in restoration failure (N = 50) or declares
    the problem locally infeasible (N = 100), from the straight line and from all-zero states.
    """
    q0, qf = np.zeros(3), np.array([0.0, 1.0, 0.0])
    problem_wo_guess = dict(
        name="parallel_park",
        horizon=3.0,
        num_steps=num_steps,
        q0=q0,
        reference=np.tile(qf, (num_steps + 1, 1)),
        Q=1e-2 * np.eye(3),
        R=1e-2 * np.eye(2),
        Qf=100.0 * np.eye(3),
        u_lower=_box(-2.0, 2),
        u_upper=_box(2.0, 2),
        q_lower=np.array([-0.25, -0.001, -np.inf]),
        q_upper=np.array([0.25, 1.001, np.inf]),
        goal=qf,
        source="Altro.jl problems/parallel_park.jl (ParallelPark); RobotZoo.jl src/car.jl",
    )
    return _with_guess(problem_wo_guess, 0.1, "ALTRO's U0")


def three_obstacles(num_steps: int = 100) -> PlanningProblem:
    """The unicycle past three circles on the diagonal, from ``(0, 0, 0)`` to ``(3, 3, 0)``.

    ``T = 5`` s, ``Q = I``, ``R = 0.5 I``, ``Qf = 10 I``; circles centred ``(0.75, 0.75)``,
    ``(1.5, 1.5)``, ``(2.25, 2.25)`` of radius ``0.25`` plus the car's radius
    :data:`CAR_RADIUS` ``= 0.175`` (constraint radius ``0.425``); ``0 <= u_0 <= 3`` (forward
    only), ``|u_1| <= 3``; the goal as a terminal equality.

    Source: ``Altro.jl`` ``problems/dubins_car.jl``, ``DubinsCar(:three_obstacles)``::

        N = 101; tf = 5.0
        x0 = [0., 0., 0.]; xf = [3., 3., 0.]
        Q = Diagonal([1., 1., 1.]); R = Diagonal([0.5, 0.5]); Qf = 10.0*I
        r_circle_3obs = 0.25
        circle_x = 3*[0.25, 0.5, 0.75]; circle_y = 3*[0.25, 0.5, 0.75]
        circle_r = fill(r_circle_3obs + model.radius, 3)
        bnd = BoundConstraint(n,m, u_min=[0,-3], u_max=[3,3])
        add_constraint!(conSet, obs, 2:N-1); add_constraint!(conSet, bnd, 1:N-1)
        add_constraint!(conSet, goal, N:N)
        U = [fill(0.01,m) for k = 1:N-1]

    with ``model.radius = 0.175`` (``RobotZoo.DubinsCar``). Ambiguities and choices: the
    paper-era ``TrajectoryOptimization.jl`` ``problems/car_3obs.jl`` is the same scene scaled
    by 1/3 (goal ``(1, 1, 0)``, radius 0.1 without the car's, ``R = 0.1 I``, ``Qf = 100 I``,
    ``u ∈ [-1, 2] × [-3, 3]``); the numbers taken here are ``Altro.jl``'s. The
    obstacles hold at every node (the sources skip the first and last knots: ``q0`` and the
    goal are clear of them anyway).

    Initial guess: ALTRO's constant control ``u = (0.01, 0.01)`` and its RK4 rollout (the car
    creeps forward 5 cm). The problem has several local minima: from this guess IPOPT passes
    the circles on their lower-right side (``x > y``, objective 9.2133); from the straight
    line start->goal with the same control (a line through the three centres, where
    ``r² - |p - c|²`` has a zero gradient) it finds the same minimum; from the straight line
    with ``θ = π/4`` and ``u = (0.85, 0)``, or from ALTRO's guess with
    ``mu_strategy = adaptive``, it passes on the upper-left side (objectives 11.46 and 11.83).
    A comparison must start both solvers from the same guess.
    """
    q0, qf = np.zeros(3), np.array([3.0, 3.0, 0.0])
    r = 0.25 + CAR_RADIUS
    centres = 3.0 * np.array([0.25, 0.5, 0.75])
    problem_wo_guess = dict(
        name="three_obstacles",
        horizon=5.0,
        num_steps=num_steps,
        q0=q0,
        reference=np.tile(qf, (num_steps + 1, 1)),
        Q=np.eye(3),
        R=0.5 * np.eye(2),
        Qf=10.0 * np.eye(3),
        u_lower=np.array([0.0, -3.0]),
        u_upper=np.array([3.0, 3.0]),
        q_lower=_box(-np.inf, 3),
        q_upper=_box(np.inf, 3),
        obstacles=tuple(Circle((float(c), float(c)), r) for c in centres),
        goal=qf,
        source="Altro.jl problems/dubins_car.jl (DubinsCar(:three_obstacles)); RobotZoo.jl",
    )
    return _with_guess(problem_wo_guess, 0.01, "ALTRO's U0")


def circle_reference(ts: np.ndarray, period: float, radius: float = 1.0) -> np.ndarray:
    """``q_d(t) = (r sin(2πt/T), -r cos(2πt/T), 2πt/T)`` (``trajrep.paper.Circle``)."""
    phase = 2.0 * np.pi * np.asarray(ts) / period
    return np.stack([radius * np.sin(phase), -radius * np.cos(phase), phase], axis=-1)


def simulation3(
    num_steps: int = 1000, u_max: float | None = SIM3_U_MAX, rho: float = 1e-2
) -> PlanningProblem:
    """The paper's Simulation 3 (``trajrep.paper.simulation(3)``), regularised, ``|u_i| <= u_max``.

    The unicycle from ``q0 = (0, 0, 0)`` tracks the unit circle ``q_d(t) = (sin(2πt/T),
    -cos(2πt/T), 2πt/T)`` over ``T = 10`` s with the K1 task map ``e_T = 1/2 ∫ |q - q_d|² dt``
    (weights 1) plus the control penalty ``(ρ/2) ||u||²`` in the sampled control's lumped L2
    norm, trapezoid sums on the grid: :func:`objective` with ``Q = I``, ``R = ρ I``, ``Qf = 0``
    and ``r_k = q_d(t_k)`` is exactly trajrep's ``e_T + penalty`` for
    ``ScalarTaskMap(Circle(10), control_penalty=ρ)`` (and ``casadi_peer.ipopt(..., rho=ρ)``).
    No goal, no state constraints.

    Why ``ρ = 1e-2`` and not the paper's ``ρ = 0``: without a control penalty the discrete
    problem has no proper minimiser. The sampled-control RK4 step is nearly blind to the
    alternating mode ``u_k = c (-1)^k`` (its midpoint controls vanish), and IPOPT from the
    paper's ``u_0`` stops at "Solved_To_Acceptable_Level" (N = 1000, objective 5.7e-3) with
    samples alternating in sign up to ``|u| ≈ 620``: the "max |u_i| of the unconstrained
    optimum" is then meaningless. ``ρ = 1e-2`` is the project's regularised Simulation 3
    (``benchmarks/regularised.py``, ``CASES = [..., (3, 1e-2)]``); pass ``rho=0`` for the
    paper's cost.

    ``u_max``: the unconstrained (``u_max=None``) optimum at ``N = 1000`` and ``ρ = 1e-2``,
    solved by IPOPT from the paper's ``u_0`` (13 iterations, objective 0.30652851), has
    ``max |u_i| = 10.33`` (the speed at sample 10, ``|ω| = 10.26`` at sample 4: the car backs
    up and turns hard to catch the circle, which starts 1 m away); :data:`SIM3_U_MAX` ``= 7``
    is 68 % of it, a round number. With it the speed bound is active on samples 8..19 (and
    ``u_0 = -7`` at sample 0), the turn-rate bound on samples 1..7 and 23..25 (IPOPT's point
    sits 4e-8 to 8e-7 inside the bound there), and the optimum rises to 0.31238. The same
    ``u_max`` is used at every ``N``.

    Initial guess: the paper's ``u_0 = (π/5, π/5)`` and its RK4 rollout (as
    ``benchmarks/casadi_peer.py``); it is within the bounds.
    """
    T = 10.0
    problem_wo_guess = dict(
        name="simulation3" if u_max is not None else "simulation3_free",
        horizon=T,
        num_steps=num_steps,
        q0=np.zeros(3),
        reference=circle_reference(np.linspace(0.0, 1.0, num_steps + 1) * T, T),
        Q=np.eye(3),
        R=rho * np.eye(2),
        Qf=np.zeros((3, 3)),
        u_lower=_box(-np.inf if u_max is None else -u_max, 2),
        u_upper=_box(np.inf if u_max is None else u_max, 2),
        q_lower=_box(-np.inf, 3),
        q_upper=_box(np.inf, 3),
        source="trajrep.paper.simulation(3) (paper Sec. 4.2, Simulation 3), plus |u_i| <= u_max",
    )
    return _with_guess(problem_wo_guess, np.pi / 5, "the paper's u_0 = (pi/5, pi/5)")


# --- Car escape (ALTRO). ----------------------------------------------------------------


def car_escape_circles() -> tuple[Circle, ...]:
    """The 170 circles of radius 0.5 of ALTRO's car escape, in the source's order.

    Walls ``x = 0, 5, 10`` (``0 <= y <= 5``, 30 circles each), ``y = 0`` (``0 <= x <= 10``,
    50), and the top walls ``y = 5`` for ``0 <= x <= 3`` and ``5 <= x <= 8`` (15 each): two
    square cells side by side, open at the top for ``3 < x < 5`` and ``8 < x < 10``. Julia's
    ``range(a, stop=b, length=s)`` is ``np.linspace(a, b, s)``. The corner circles
    ``(0, 0)``, ``(0, 5)``, ``(5, 0)``, ``(5, 5)``, ``(10, 0)`` appear twice, as in the source.
    """
    r = 0.5
    s1, s2, s3 = 30, 50, 15
    centres = (
        [(0.0, y) for y in np.linspace(0, 5, s1)]
        + [(5.0, y) for y in np.linspace(0, 5, s1)]
        + [(10.0, y) for y in np.linspace(0, 5, s1)]
        + [(x, 0.0) for x in np.linspace(0, 10, s2)]
        + [(x, 5.0) for x in np.linspace(0, 3, s3)]
        + [(x, 5.0) for x in np.linspace(5, 8, s3)]
    )
    return tuple(Circle((float(x), float(y)), r) for x, y in centres)


CAR_ESCAPE_WAYPOINTS = np.array(
    [
        [2.5, 2.5, 0.0],
        [4.0, 5.0, 0.785],
        [5.0, 6.25, 0.0],
        [7.5, 6.25, -0.261],
        [9.0, 5.0, -1.57],
        [7.5, 2.5, 0.0],
    ]
)
"""ALTRO's state guess ``X_guess`` of the car escape (rows ``(x, y, θ)``), which the source
spreads over the knots by ``interp_rows``."""


def car_escape_guess_control(num_steps: int, horizon: float = 3.0, speed: float = 4.5):
    """A control ``(N + 1, 2)`` that drives the car around the middle wall: arcs and straights
    at the constant speed ``speed``, the last two in reverse.

    The route (from ``(2.5, 2.5)``, heading 0): a left quarter circle of radius 1.5 to
    ``(4, 4)`` heading up; straight up to ``(4, 4.6)``; a right quarter circle of radius 1.3
    through the left cell's top gap to ``(5.3, 5.9)``; straight along ``y = 5.9`` above the
    middle wall to ``(7.7, 5.9)``; a right quarter circle of radius 1.3 down through the right
    cell's gap to ``(9, 4.6)``; straight down to ``(9, 1.5)``; then in reverse a quarter circle
    of radius 1 (heading back to 0) to ``(8, 2.5)`` and straight back to the goal
    ``(7.5, 2.5)``. Every point of it is at least 0.3 clear of the circles. It is 14.6 long, so
    at ``speed = 4.5`` (``|ω| <= 4.5``: within the bounds 5) the horizon ``T = 3`` ends in the
    reversing arc.
    Each piece is a constant ``(v, ω) = (±speed, speed/ρ)`` (``ρ`` its signed radius) held over
    the samples in its time span; the rollout of the sampled control (linear between the
    samples) follows the route to within a few centimetres.
    """
    quarter = np.pi / 2
    # (length, turn rate / speed, direction): direction -1 drives backwards.
    route = [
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


def car_escape(num_steps: int = 100, naive: bool = False) -> PlanningProblem:
    """The unicycle escapes a U-shaped trap of 170 circles to a goal beyond the wall it faces.

    From ``(2.5, 2.5, 0)`` to the goal ``(7.5, 2.5, 0)`` (terminal equality) in ``T = 3`` s;
    ``Q = 1e-3 I``, ``R = 1e-2 I``, ``Qf = 100 I``; ``|u_i| <= 5``; the circles of
    :func:`car_escape_circles` (radius 0.5, no car radius added) at every node.

    Source: ``Altro.jl`` ``problems/dubins_car.jl``, ``DubinsCar(:escape)`` (identical
    numbers in ``Altro.jl`` ``problems/car_escape.jl`` and ``TrajectoryOptimization.jl``
    ``problems/car_escape.jl``)::

        x0 = [2.5, 2.5, 0.]; xf = [7.5, 2.5, 0.]; N = 101; tf = 3.0
        Q = (1e-3)*I; R = (1e-2)*I; Qf = 100.0*I
        r = 0.5; s1 = 30; s2 = 50; s3 = 15   # the circles, see car_escape_circles
        obs = CircleConstraint(n, x, y, r);  add_constraint!(conSet, obs, 2:N-1)
        bnd = BoundConstraint(n, m, u_min=-5., u_max=5.);  add_constraint!(conSet, bnd, 1:N-1)
        goal = GoalConstraint(xf);  add_constraint!(conSet, goal, N:N)
        U0 = [ones(m) for k = 1:N-1]
        X_guess = [2.5 2.5 0.; 4. 5. .785; 5. 6.25 0.; 7.5 6.25 -.261; 9 5. -1.57; 7.5 2.5 0.]
        initial_states!(prob, interp_rows(N, tf, X_guess'))

    Differences: ``N = 101`` knots are 100 intervals here; the circles hold at every node
    (the source skips the first and last knots, both clear of them); the control bound at
    every sample; the trapezoid cost and the sampled control (see the module docstring).

    Initial guess: the control :func:`car_escape_guess_control` (arcs and straights at speed
    4.5 around the middle wall, ending in reverse) and its RK4 rollout, which is clear of
    every circle and ends at ``(8.25, 2.04, -0.63)``. A control-only solver cannot take the
    source's state guess; this control drives the same way. The naive start (``naive=True``):
    the source's ``U0 = (1, 1)`` with its rollout (a circle of radius 1 inside the cell)
    fails for both solvers at ``N = 100``: IPOPT stops at ``Infeasible_Problem_Detected``
    after 150 iterations (objective 447.86, the goal missed by 2.99: the car pressed against
    the cell's wall at ``x = 4.5``), trajrep's InteriorPoint uses up its 200 steps at the same
    place (goal missed by 3.0). IPOPT from the source's guess (``U0`` with the interpolated
    waypoint states) finds the same minimum as from this one (0.33162806769018, 78
    iterations).
    """
    q0, qf = np.array([2.5, 2.5, 0.0]), np.array([7.5, 2.5, 0.0])
    fields = dict(
        name="car_escape",
        horizon=3.0,
        num_steps=num_steps,
        q0=q0,
        reference=np.tile(qf, (num_steps + 1, 1)),
        Q=1e-3 * np.eye(3),
        R=1e-2 * np.eye(2),
        Qf=100.0 * np.eye(3),
        u_lower=_box(-5.0, 2),
        u_upper=_box(5.0, 2),
        q_lower=_box(-np.inf, 3),
        q_upper=_box(np.inf, 3),
        obstacles=car_escape_circles(),
        goal=qf,
        source="Altro.jl problems/dubins_car.jl (DubinsCar(:escape)), problems/car_escape.jl",
    )
    if naive:
        return _with_guess(fields, 1.0, "ALTRO's U0, naive: fails")
    p = PlanningProblem(**fields)
    u_guess = car_escape_guess_control(num_steps)
    return dataclasses.replace(
        p,
        u_guess=u_guess,
        q_guess=rollout(p, u_guess),
        guess="control: arcs and straights around the middle wall (car_escape_guess_control); "
        "states: its RK4 rollout",
    )


# --- Car with one trailer backing into a dock. --------------------------------------------

TRAILER_LENGTH = 1.0
"""``d`` of :func:`trailer_dock`: hitch (the car's rear axle) to the trailer's axle [m]."""


def trailer_dock(num_steps: int = 100, u0: float = 0.1) -> PlanningProblem:
    """A car with one trailer backs the trailer into a dock (:func:`trailer_car_field`).

    ``q = (x, y, θ, β)`` (trailer axle, trailer heading, hitch angle), ``u = (v, ω)`` (the
    car's speed and yaw rate), ``d =`` :data:`TRAILER_LENGTH` ``= 1``. From ``(0, 0, 0, 0)``
    to the goal ``(2, -2, π/2, 0)`` (terminal equality) in ``T = 12`` s; ``Q = 1e-2 I``,
    ``R = 1e-2 I``, ``Qf = 100 I``; ``|v| <= 1``, ``|ω| <= 1``; the jack-knife limit
    ``|β| <= π/2`` as a state bound; circles (on the trailer's axle point) of radius 0.6 at
    ``(1.1, -2.3)`` and ``(2.9, -2.3)`` (the dock's sides) and 0.8 at ``(2, -3.4)`` (its
    back), so that the dock opens upwards and the trailer, ending up facing ``+y``, must
    enter it in reverse.

    Source: none, the problem is defined here. The model is LaValle, *Planning Algorithms*
    (2006), Sec. 13.1.2.4, one trailer hitched at the car's rear axle, with the car's yaw rate
    as a control (``trajrep.systems.TrailerCar``). No public truck-trailer benchmark of this
    shape could be checked (the rockit/CasADi truck-trailer examples found are two-trailer,
    off-axle-hitched, free-time problems in unidentified repositories).

    Initial guess: the constant control ``u0`` (default ``(0.1, 0.1)``, the car creeps
    forward turning left) and its RK4 rollout. IPOPT reaches the same minimum (0.190644847,
    the last digits within 4e-9 relative) from ``u0 = 0``, ``0.1``, ``0.5`` and ``-0.1``: the
    car drives forward to ``x ≈ 2.4``, then reverses into the dock, the speed and turn-rate
    bounds active, ``max |β| = 0.72`` (the jack-knife bound inactive).
    """
    q0, qf = np.zeros(4), np.array([2.0, -2.0, np.pi / 2, 0.0])
    fields = dict(
        name="trailer_dock",
        horizon=12.0,
        num_steps=num_steps,
        q0=q0,
        reference=np.tile(qf, (num_steps + 1, 1)),
        Q=1e-2 * np.eye(4),
        R=1e-2 * np.eye(2),
        Qf=100.0 * np.eye(4),
        u_lower=_box(-1.0, 2),
        u_upper=_box(1.0, 2),
        q_lower=np.array([-np.inf, -np.inf, -np.inf, -np.pi / 2]),
        q_upper=np.array([np.inf, np.inf, np.inf, np.pi / 2]),
        obstacles=(Circle((1.1, -2.3), 0.6), Circle((2.9, -2.3), 0.6), Circle((2.0, -3.4), 0.8)),
        goal=qf,
        source="defined here; model: LaValle, Planning Algorithms, Sec. 13.1.2.4",
        dynamics="trailer_car",
        parameters=(TRAILER_LENGTH,),
    )
    return _with_guess(fields, u0, "the car creeps forward")
