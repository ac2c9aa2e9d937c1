"""The ECSA route to constrained motion planning: the θ-flow on an extended system.

In the endogenous configuration space approach a constraint becomes one more
component of the task map, driven to zero by the same Jacobian pseudo-inverse
flow (13) and so governed by the same decay law (11) (Janiak and Tchoń,
constrained motion planning of nonholonomic systems: states that integrate the
constraint violation, made part of the task). :func:`extend_problem` builds that
extended problem from a problem with :class:`~trajrep.Constraints`:

* the goal ``q_N[i] = goal[i]`` becomes the task components
  ``1/2 w_g (q_i(T) - goal_i)^2`` (the end-point map of ECSA motion planning);
* every state-bound and obstacle row ``c_j(q) <= 0`` becomes the component
  ``1/2 w_v int max(0, c_j(q))^2 dt`` (the violation integral, zero exactly where
  the path is feasible at the grid nodes), through an output of the extended
  system, ``max(0, c_j(q))``, tracked to 0;
* control bounds become a change of variables of the samples,
  ``u_k = m + r tanh(v_k)`` per bounded channel (``m``, ``r`` the box's centre
  and half-width; the control stays linear between samples,
  :class:`BoxedControl`): every sample is strictly inside its bounds whatever
  ``v``, which a violation integral could only approach. The flow runs on ``v``.

The result is an unconstrained problem with a vector task map (K2 with zero
running weights on the goal components and zero terminal weights on the
violations, :class:`ExtendedTaskMap`) that :class:`~trajrep.ThetaFlow` solves as
it is: every component decays as ``e^{-γθ}`` (those that start at zero, a
constraint not yet violated, have no gradient and stay at zero only as long as
the flow keeps them there). The flow does not minimise the original cost: it
finds a feasible control that reaches the goal, the ECSA motion-planning
problem. Path constraints that involve the control are not supported.

The route succeeds only where it reaches that point: a stop of the flow that counts as
success (converged, saturated, unresolved) ends ``infeasible`` (:attr:`StopReason.UNMET`)
unless every goal residual ``|q_i(T) - goal_i|`` and every state-bound and obstacle value
``max(0, c_j(q_k))`` at the nodes ``k = 1..N`` is at most ``tolerance``
(:func:`extend_problem`'s, in the constraints' own units), so that ``throw=True`` raises
on a goal out of reach instead of returning a plateau.
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from ._checks import check_instance, check_positive, is_concrete, once_per_object
from ._constraints import Constraints, _ix
from ._control import AbstractControl, SampledControl
from ._problem import Problem
from ._solution import StopReason, successful_reason
from ._system import ControlAffineSystem
from ._task import VectorTaskMap

DEFAULT_TOLERANCE = 1e-6
"""The default ``tolerance`` of :func:`extend_problem`: the largest goal residual and
constraint violation (in the constraints' own units) that counts as met."""


def _tolerance(x):
    """A concrete number as a float64 NumPy array (a leaf); anything else as it is, for
    the check to name."""
    if isinstance(x, jax.Array) or isinstance(x, bool | str) or not is_concrete(x):
        return x
    try:
        return np.asarray(x, np.float64)
    except (TypeError, ValueError):
        return x


class ExtendedSystem(ControlAffineSystem):
    """The system with the constraint rows as outputs: ``y = (q[goal_indices], max(0, c_j(q)))``.

    The dynamics are the original system's.

    Attributes:
        base: the original system.
        constraints: its constraints.
        tolerance: the largest goal residual and state-row violation at which a
            successful stop of a solve counts as having met them (:meth:`stop_reason`).
    """

    base: ControlAffineSystem
    constraints: Constraints
    # An array, not a Python float: another tolerance is another value of the same
    # compiled program.
    tolerance: Array = eqx.field(default=DEFAULT_TOLERANCE, converter=_tolerance)

    def __check_init__(self):
        check_instance(
            "ExtendedSystem base", self.base, ControlAffineSystem, "a trajrep.ControlAffineSystem"
        )
        check_instance(
            "ExtendedSystem constraints", self.constraints, Constraints, "trajrep.Constraints"
        )
        self.constraints.check()
        check_positive("tolerance", self.tolerance)

    @property
    def state_dim(self) -> int:
        return self.base.state_dim

    @property
    def control_dim(self) -> int:
        return self.base.control_dim

    def drift(self, q):
        return self.base.drift(q)

    def control_matrix(self, q):
        return self.base.control_matrix(q)

    def vector_field(self, q, u):
        return self.base.vector_field(q, u)

    def violations(self, q: Array) -> Array:
        """``max(0, c_j(q))`` for the state-bound and obstacle rows."""
        cons = self.constraints
        u = jnp.zeros(self.control_dim, q.dtype)
        rows = cons.node_values(q, u, jnp.zeros((), q.dtype))
        nc = cons.num_control_rows
        return jnp.maximum(rows[nc : nc + cons.num_state_rows], 0.0)

    def output(self, q):
        goal = q[_ix(self.constraints.goal_indices)]
        return jnp.concatenate([goal, self.violations(q)])

    def worst_violation(self, states: Array) -> Array:
        """The largest goal residual ``|q_i(T) - goal_i|`` and state-row violation
        ``max(0, c_j(q_k))`` over the nodes ``k = 1..N`` (``q_0`` is given), a scalar."""
        goal = jnp.abs(self.constraints.terminal(states[-1]))
        rows = jax.vmap(self.violations)(states[1:])
        return jnp.maximum(jnp.max(goal, initial=0.0), jnp.max(rows, initial=0.0))

    def stop_reason(self, states: Array, reason: Array) -> Array:
        """``reason``, or :attr:`StopReason.UNMET` where it is a successful stop but the
        goal or a constraint is missed by more than ``tolerance`` (NaN: missed).

        :func:`trajrep.solve` asks the system for this when it builds the solution: the
        flow's own stop rules judge the decay of ``e_T``, which plateaus as readily at an
        unreachable goal as it vanishes at a reachable one."""
        met = self.worst_violation(states) <= self.tolerance
        unmet = successful_reason(reason) & ~met
        return jnp.where(unmet, StopReason.UNMET, reason).astype(jnp.asarray(reason).dtype)


class BoxedControl(AbstractControl):
    """A sampled control inside a box: samples ``u_k = m + r tanh(v_k)`` per bounded
    channel, linear between samples (as :class:`~trajrep.SampledControl`).

    The parameters are ``v`` ``(N + 1, m)``; every sample is strictly inside its bounds
    whatever ``v``, so the flow on ``v`` cannot leave them. The L2 metric of the
    θ-flow is that of the samples of ``v`` (the trapezoid mass).

    Attributes:
        centre, radius: ``m`` and ``r`` per channel (unbounded channels: 0 and 1).
        bounded: which channels are bounded (static).
    """

    centre: Array
    radius: Array
    bounded: tuple[bool, ...] = eqx.field(static=True)

    def samples(self, v: Array) -> Array:
        """The control samples ``u`` of the parameters ``v`` (any leading shape)."""
        mask = jnp.asarray(self.bounded)
        return jnp.where(mask, self.centre + self.radius * jnp.tanh(v), v)

    def parameters(self, u: Array) -> Array:
        """``v`` of samples strictly inside the bounds (clipped to 1 - 1e-9 of the box)."""
        mask = jnp.asarray(self.bounded)
        s = jnp.clip((u - self.centre) / self.radius, -1.0 + 1e-9, 1.0 - 1e-9)
        return jnp.where(mask, jnp.arctanh(s), u)

    def num_params(self, grid):
        return grid.num_steps + 1

    def stage_values(self, p, grid):
        u = self.samples(p)
        return u, 0.5 * (u[:-1] + u[1:])

    def evaluate(self, p, t, grid):
        u = self.samples(p)
        return jax.vmap(lambda col: jnp.interp(t, grid.ts, col), in_axes=1)(u)

    def mass_diagonal(self, grid):
        return grid.trapezoid_weights

    def project(self, fn, grid, control_dim):
        u = jnp.reshape(jax.vmap(fn)(grid.ts), (grid.num_steps + 1, control_dim))
        return self.parameters(u)

    def jump_times(self, grid):
        return grid.ts[1:-1]


class _Reference(eqx.Module):
    value: Array

    def __call__(self, t):
        return self.value


class ExtendedTaskMap(VectorTaskMap):
    """K2 on the extended outputs: one component per goal coordinate (terminal only) and
    one per constraint row (running only). Zero weights are allowed here: each
    component has either its running or its terminal weight."""

    allows_zero_weights: ClassVar[bool] = True


def extend_problem(
    problem: Problem,
    *,
    goal_weight: float = 1.0,
    violation_weight: float | None = None,
    tolerance: float = DEFAULT_TOLERANCE,
) -> Problem:
    """The ECSA extended problem of a constrained ``problem``, to solve by :class:`ThetaFlow`.

    Args:
        problem: a problem with :class:`~trajrep.Constraints` (control bounds: both sides
            finite or neither, per channel; no path function).
        goal_weight: ``w_g`` of the goal components, a finite number > 0.
        violation_weight: ``w_v`` of the violation components, a finite number > 0;
            default ``N / T``, so that a component is half the sum of squared violations
            over the nodes (trapezoid pattern).
        tolerance: a finite number > 0 (default ``1e-6``): a solve of the extended problem
            succeeds only if every goal residual ``|q_i(T) - goal_i|`` and every
            state-bound and obstacle value ``max(0, c_j(q_k))``, ``k = 1..N``, is at most
            this (in the constraints' own units: metres for a bound on a position, m² for
            a :class:`Circle`); otherwise a successful stop of the flow ends
            ``infeasible`` (:attr:`StopReason.UNMET`).

    Returns:
        An unconstrained :class:`~trajrep.Problem` on :class:`ExtendedSystem` with
        :class:`ExtendedTaskMap` and a :class:`BoxedControl`; its initial control is the
        original one (clipped strictly inside the bounds). A solution's ``controls``
        are the original problem's control samples.

    Raises:
        TypeError, ValueError: an argument of the wrong kind or value, naming it, or a
            problem the route cannot extend, saying why.
    """
    if not isinstance(problem, Problem):
        raise TypeError(f"problem must be a trajrep.Problem; got {type(problem).__name__}")
    check_positive("goal_weight", goal_weight)
    check_positive("violation_weight", violation_weight, optional="N / T")
    check_positive("tolerance", tolerance)
    once_per_object(Problem.check, problem)
    cons = problem.constraints
    if cons is None:
        raise ValueError("extend_problem needs a problem with constraints (problem.constraints)")
    if cons.path is not None:
        raise ValueError(
            "extend_problem: path constraints c(q, u, t) may involve the control and cannot "
            "be outputs of the extended system; state them as obstacles or state bounds, or "
            "use trajrep.InteriorPoint"
        )
    m = problem.system.control_dim
    lower = set(cons._u_lower_idx)
    upper = set(cons._u_upper_idx)
    if lower != upper:
        one_sided = sorted(lower ^ upper)
        raise ValueError(
            "extend_problem: a bounded control channel needs both bounds (the change of "
            f"variables maps onto a box); channels {one_sided} have one only"
        )
    bounded = tuple(j in lower for j in range(m))
    lo = np.where(bounded, np.asarray(cons.u_lower), -1.0)
    hi = np.where(bounded, np.asarray(cons.u_upper), 1.0)
    flat = [j for j in range(m) if bounded[j] and hi[j] <= lo[j]]
    if flat:
        raise ValueError(
            f"extend_problem: bounded control channels need u_lower < u_upper; channels {flat} "
            "have equal bounds"
        )
    control = BoxedControl(jnp.asarray(0.5 * (lo + hi)), jnp.asarray(0.5 * (hi - lo)), bounded)
    system = ExtendedSystem(problem.system, cons, tolerance)
    ne, nv = len(cons.goal_indices), cons.num_state_rows
    if ne + nv == 0:
        raise ValueError(
            "extend_problem: the constraints have no goal and no state rows; control bounds "
            "alone need no extended task"
        )
    grid = problem.grid
    w_v = grid.num_steps / grid.horizon if violation_weight is None else violation_weight
    goal = jnp.zeros((0,)) if cons.goal is None else jnp.asarray(cons.goal)[_ix(cons.goal_indices)]
    desired = _Reference(jnp.concatenate([goal, jnp.zeros((nv,))]))
    running = jnp.concatenate([jnp.zeros((ne,)), jnp.full((nv,), float(w_v))])
    terminal = jnp.concatenate([jnp.full((ne,), float(goal_weight)), jnp.zeros((nv,))])
    task = ExtendedTaskMap(desired, weights=running, terminal_weights=terminal)
    if not isinstance(problem.control, SampledControl):
        raise TypeError(
            "extend_problem needs a problem with a SampledControl (the bounds hold at the "
            f"samples); got {type(problem.control).__name__}"
        )
    v0 = control.parameters(problem.control_values(problem.u0))
    return Problem(system, task, problem.q0, v0, grid.horizon, grid.num_steps, control=control)
