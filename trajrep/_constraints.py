"""Constraints of a motion-planning problem: bounds, obstacles, path inequalities, a goal pose.

The paper's problem (Sec. 2) is unconstrained: any control in L2 is admissible.
Motion-planning users also have actuator limits, state limits, obstacles and a
pose to reach. :class:`Constraints` states them on trajrep's grid, in
``jax.numpy``, where the discretisation makes them exact:

* control bounds ``u_lower <= u_k <= u_upper`` at every sample (a sampled
  control is linear between samples, so the whole control is within them);
* state bounds ``q_lower <= q_k <= q_upper``, obstacles and path inequalities
  ``c(q_k, u_k, t_k) <= 0`` at every node ``k = 1..N`` (``q_0`` is given: the
  state-only constraints are checked on it once, when the problem is built;
  the path function, which may involve the control, holds at ``k = 0`` too);
* the goal ``q_N[i] = goal[i]`` for the components ``i`` in ``goal_indices``.

Infinite bounds are no constraint; which entries are finite is fixed when the
constraints are built (their values may then be traced, e.g. batched), so that
the number of inequality rows per node is static. :meth:`Constraints.check`, which
every entry point runs, checks the fields again (``equinox.tree_at`` skips
``__init__``): a bound made finite or infinite after construction, a NaN, a bad
obstacle or goal is an error, never a constraint silently dropped.
"""

from __future__ import annotations

import abc
import functools
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._checks import as_real_array, check_int, is_concrete, recheck


def _real(name: str, x):
    """``x`` as a float64 NumPy array (a JAX array or tracer as it is): an array leaf, so
    another value is the same compiled program, and float64 whatever the JAX dtype
    setting at construction."""
    if isinstance(x, jax.Array):
        return x
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise TypeError(f"{name} must be an array of real numbers; got {x!r}") from err
    return a


class AbstractObstacle(eqx.Module):
    """A region of the plane (of two state components) that the path must stay out of.

    Attributes:
        indices: the state components that are the position (default ``(0, 1)``).
    """

    indices: tuple[int, ...] = eqx.field(static=True, default=(0, 1), kw_only=True)

    @abc.abstractmethod
    def value(self, position: Float[Array, " d"]) -> Float[Array, " k"]:
        """Smooth functions of the position, ``<= 0`` outside the obstacle (feasible): one
        value, or one per region of a vectorised obstacle."""

    @property
    def num_rows(self) -> int:
        """How many constraint rows the obstacle adds per node (1 unless vectorised)."""
        return 1

    def __call__(self, q: Array) -> Array:
        return jnp.reshape(self.value(q[jnp.asarray(self.indices)]), (self.num_rows,))


class Circle(AbstractObstacle):
    """The disc ``|p - center| < radius``; the constraint is ``radius² - |p - center|² <= 0``.

    To keep a vehicle of radius ``a`` clear of an obstacle of radius ``r``, give ``r + a``.
    Many circles (a wall of them) are one ``Circle`` with ``center`` ``(k, 2)`` and
    ``radius`` a scalar or ``(k,)``: one vectorised block of ``k`` rows, traced and
    compiled once instead of ``k`` times.

    Attributes:
        center: ``(2,)`` (or the length of ``indices``), or ``(k, 2)``.
        radius: ``> 0``, a scalar or ``(k,)``.
    """

    # Arrays, not Python floats: another radius is then another value of the same
    # compiled program, not a new program.
    center: Float[Array, " d"] = eqx.field(converter=functools.partial(_real, "Circle center"))
    radius: Float[Array, ""] = eqx.field(converter=functools.partial(_real, "Circle radius"))

    def __check_init__(self):
        c = as_real_array("Circle center", self.center)
        _check_region(self, "Circle", self.center, stacked=c is not None and c.ndim == 2)
        r = as_real_array("Circle radius", self.radius)
        if r is not None:
            if r.shape not in ((), (self.num_rows,)):
                raise ValueError(
                    f"Circle radius must be a scalar or have shape ({self.num_rows},) (one per "
                    f"center); got shape {r.shape}"
                )
            if not np.all(np.isfinite(r)) or not np.all(r > 0):
                raise ValueError(f"Circle radius must be a finite number > 0; got {r.tolist()}")

    @property
    def num_rows(self) -> int:
        shape = jnp.shape(self.center)
        return shape[0] if len(shape) == 2 else 1

    def value(self, position):
        d = position - jnp.asarray(self.center, position.dtype)
        return jnp.asarray(self.radius, position.dtype) ** 2 - jnp.sum(d * d, axis=-1)


class Box(AbstractObstacle):
    """An axis-aligned box obstacle ``|p_i - center_i| < half_size_i``, kept out of smoothly.

    The corners of a box are not smooth, which a Newton method does not like; the
    constraint is the superellipse ``1 - sum_i ((p_i - c_i) / (s h_i))^power <= 0``
    with ``s = d^(1/power)`` (``d`` the dimension), the smallest one that contains the
    box (it passes through the corners). The sides are pushed out by the factor ``s``
    (1.09 for ``power = 8`` in the plane): conservative, never cutting a corner.

    Attributes:
        center: ``(2,)``.
        half_size: ``(2,)``, each ``> 0``.
        power: an even int ``>= 2`` (``2``: the circumscribed ellipse).
    """

    center: Float[Array, " d"] = eqx.field(converter=functools.partial(_real, "Box center"))
    half_size: Float[Array, " d"] = eqx.field(converter=functools.partial(_real, "Box half_size"))
    power: int = eqx.field(static=True, default=8)

    def __check_init__(self):
        _check_region(self, "Box", self.center)
        a = as_real_array("Box half_size", self.half_size)
        if a is not None:
            if a.shape != (len(self.indices),):
                raise ValueError(
                    f"Box half_size must have shape ({len(self.indices)},) (one per index in "
                    f"indices={self.indices}); got shape {a.shape}"
                )
            if not np.all(np.isfinite(a)) or not np.all(a > 0):
                raise ValueError(f"Box half_size must be finite and > 0; got {a.tolist()}")
        check_int("Box power", self.power, low=2)
        if self.power % 2:
            raise ValueError(f"Box power must be an even int >= 2; got {self.power}")

    def value(self, position):
        d = len(self.indices)
        scale = d ** (1.0 / self.power)
        x = (position - jnp.asarray(self.center, position.dtype)) / (
            scale * jnp.asarray(self.half_size, position.dtype)
        )
        return 1.0 - jnp.sum(x**self.power)


def _check_region(obstacle, name, center, stacked: bool = False) -> None:
    """The indices, and the center's shape and finiteness (``stacked``: one center a row)."""
    idx = obstacle.indices
    if (
        not isinstance(idx, tuple)
        or not idx
        or not all(isinstance(i, int) and not isinstance(i, bool) and i >= 0 for i in idx)
    ):
        raise TypeError(f"{name} indices must be a tuple of state indices >= 0; got {idx!r}")
    c = as_real_array(f"{name} center", center)
    if c is not None:
        shape = c.shape[1:] if stacked else c.shape
        if shape != (len(idx),):
            raise ValueError(
                f"{name} center must have shape ({len(idx)},) (one per index in indices={idx}); "
                f"got shape {shape}"
            )
        rows = np.reshape(c, (-1, len(idx)))
        bad = np.flatnonzero(~np.all(np.isfinite(rows), axis=1))
        if bad.size:
            raise ValueError(f"{name} center must be finite; got {rows[bad[0]].tolist()}")


_BOUNDS = (
    # (field, which dimension, sign of "no bound", its layout field)
    ("u_lower", "control_dim", -1.0, "_u_lower_idx"),
    ("u_upper", "control_dim", 1.0, "_u_upper_idx"),
    ("q_lower", "state_dim", -1.0, "_q_lower_idx"),
    ("q_upper", "state_dim", 1.0, "_q_upper_idx"),
)


def _bound_values(name: str, a: np.ndarray, size: int, sign: float) -> np.ndarray:
    """A concrete bound as a ``(size,)`` float array: a scalar or ``(size,)``, no NaN, no
    infinity of the wrong sign (``sign``: that of the infinity that means no bound)."""
    try:
        a = np.broadcast_to(a, (size,)).astype(float)
    except ValueError:
        raise ValueError(
            f"{name} must be a scalar or have shape ({size},); got shape {a.shape}"
        ) from None
    if np.any(np.isnan(a)):
        raise ValueError(f"{name} must not contain NaN; got {a.tolist()}")
    if np.any(a == -sign * np.inf):
        which = "-inf" if sign > 0 else "+inf"
        raise ValueError(
            f"{name} must not contain {which} (no point satisfies it); got {a.tolist()}"
        )
    return a


def _finite_indices(name: str, x, size: int, sign: float) -> tuple[tuple[int, ...], Array]:
    """The indices of the finite entries of a bound, and the bound as a ``(size,)`` array."""
    if x is None:
        return (), jnp.full((size,), sign * np.inf)
    if not is_concrete(x):
        raise TypeError(
            f"{name} must be concrete when Constraints are built (which entries are finite "
            "fixes the constraints); build them outside jax.jit / jax.vmap and change the "
            "values with equinox.tree_at"
        )
    a = _bound_values(name, as_real_array(name, x), size, sign)
    return tuple(int(i) for i in np.flatnonzero(np.isfinite(a))), jnp.asarray(a)


class Constraints(eqx.Module):
    """Bounds, obstacles, path inequalities and a goal pose of a planning problem.

    Give it to :class:`~trajrep.Problem` as ``constraints=``; the solvers that
    handle constraints (``solver.supports_constraints``, e.g.
    :class:`~trajrep.InteriorPoint`) impose them on the grid as the module
    docstring says.

    Args:
        u_lower, u_upper: control bounds, scalars or ``(m,)`` (``±inf``: none).
        q_lower, q_upper: state bounds, scalars or ``(n,)`` (``±inf``: none).
        obstacles: regions to stay out of (:class:`Circle`, :class:`Box`, or an
            :class:`AbstractObstacle` of your own).
        path: ``c(q, u, t) -> (p,)`` in ``jax.numpy``, feasible where ``<= 0``
            (joint limits, speed limits, corridors: anything smooth).
        goal: the terminal pose, ``(n,)``; with ``goal_indices`` only those
            components are constrained (``q_N[i] = goal[i]``), the rest of
            ``goal`` is ignored.
        goal_indices: a tuple of state indices (default: all, when ``goal`` is given).

    Raises:
        TypeError, ValueError: naming the argument; more checks (shapes against the
            system, ``q0`` and the goal against the bounds and obstacles) run when the
            problem is built.
    """

    u_lower: Array
    u_upper: Array
    q_lower: Array
    q_upper: Array
    obstacles: tuple[AbstractObstacle, ...]
    path: Callable[[Array, Array, Array], Array] | None
    goal: Array | None
    goal_indices: tuple[int, ...] = eqx.field(static=True)
    _u_lower_idx: tuple[int, ...] = eqx.field(static=True)
    _u_upper_idx: tuple[int, ...] = eqx.field(static=True)
    _q_lower_idx: tuple[int, ...] = eqx.field(static=True)
    _q_upper_idx: tuple[int, ...] = eqx.field(static=True)
    control_dim: int = eqx.field(static=True)
    state_dim: int = eqx.field(static=True)

    def __init__(
        self,
        system=None,
        *,
        u_lower=None,
        u_upper=None,
        q_lower=None,
        q_upper=None,
        obstacles=(),
        path: Callable[[Array, Array, Array], Array] | None = None,
        goal=None,
        goal_indices: tuple[int, ...] | None = None,
        state_dim: int | None = None,
        control_dim: int | None = None,
    ):
        if system is not None:
            state_dim, control_dim = system.state_dim, system.control_dim
        if state_dim is None or control_dim is None:
            raise TypeError(
                "Constraints needs the system (Constraints(system, ...)) or both state_dim "
                "and control_dim, to check the bounds' shapes"
            )
        n, m = int(state_dim), int(control_dim)
        self.state_dim, self.control_dim = n, m
        self._u_lower_idx, self.u_lower = _finite_indices("u_lower", u_lower, m, -1.0)
        self._u_upper_idx, self.u_upper = _finite_indices("u_upper", u_upper, m, 1.0)
        self._q_lower_idx, self.q_lower = _finite_indices("q_lower", q_lower, n, -1.0)
        self._q_upper_idx, self.q_upper = _finite_indices("q_upper", q_upper, n, 1.0)
        if isinstance(obstacles, AbstractObstacle):
            obstacles = (obstacles,)
        self.obstacles = tuple(obstacles)
        if path is not None and not callable(path):
            raise TypeError(f"path must be a function c(q, u, t) -> (p,); got {path!r}")
        self.path = path
        if goal is None:
            if goal_indices is not None:
                raise ValueError("goal_indices given without a goal")
            self.goal, self.goal_indices = None, ()
        else:
            g = as_real_array("goal", goal)
            if g is not None and g.shape != (n,):
                raise ValueError(f"goal must have shape ({n},) (state_dim n); got {g.shape}")
            self.goal = jnp.asarray(goal, dtype=jnp.result_type(float))
            idx = tuple(range(n)) if goal_indices is None else goal_indices
            if (
                not isinstance(idx, tuple | list)
                or not idx
                or not all(isinstance(i, int) and not isinstance(i, bool) for i in idx)
                or not all(0 <= i < n for i in idx)
                or len(set(idx)) != len(idx)
            ):
                raise ValueError(
                    f"goal_indices must be distinct state indices in [0, {n}); got {goal_indices!r}"
                )
            self.goal_indices = tuple(sorted(idx))
        self.check()

    # --- checks --------------------------------------------------------------------------

    def check(self) -> None:
        """Every field against the layout fixed at construction, the bounds' order, the
        obstacles (their own checks too), the path function and the goal; skips traced
        values.

        ``equinox.tree_at`` builds a changed copy without ``__init__``; the entry points
        call this (through :meth:`trajrep.Problem.check`) so that the copy gets the same
        errors as a fresh one, and a bound made finite or infinite after construction
        (which would change the rows) is an error instead of a constraint left out.
        """
        self._check_layout()
        for name, dim, sign, layout in _BOUNDS:
            size = getattr(self, dim)
            x = getattr(self, name)
            shape = jnp.shape(x)
            if shape not in ((), (size,)):
                letter = "m" if dim == "control_dim" else "n"
                raise ValueError(
                    f"{name} must be a scalar or have shape ({size},) ({dim} {letter}); got "
                    f"shape {shape}"
                )
            a = as_real_array(name, x)
            if a is None:
                continue
            a = _bound_values(name, a, size, sign)
            finite = np.isfinite(a)
            expected = np.zeros(size, bool)
            expected[list(getattr(self, layout))] = True
            changed = np.flatnonzero(finite != expected)
            if changed.size:
                i = int(changed[0])
                made = "finite" if finite[i] else "infinite"
                raise ValueError(
                    f"{name}[{i}] was made {made} after construction ({name}[{i}] = {a[i]}); "
                    "which bounds are finite fixes the constraint rows when Constraints are "
                    f"built: build a new trajrep.Constraints(...) with this {name}"
                )
        for lo, hi, name in (("u_lower", "u_upper", "u"), ("q_lower", "q_upper", "q")):
            a, b = getattr(self, lo), getattr(self, hi)
            if is_concrete((a, b)):
                size = self.control_dim if name == "u" else self.state_dim
                a = np.broadcast_to(np.asarray(a, float), (size,))
                b = np.broadcast_to(np.asarray(b, float), (size,))
                bad = np.flatnonzero(a > b)
                if bad.size:
                    i = int(bad[0])
                    raise ValueError(
                        f"{lo} must be <= {hi}; got {lo}[{i}] = {a[i]} > {hi}[{i}] = {b[i]} "
                        f"(no {name} satisfies both)"
                    )
        if not isinstance(self.obstacles, tuple):
            raise TypeError(
                "obstacles must be a tuple of trajrep obstacles; got "
                f"{type(self.obstacles).__name__}"
            )
        for i, ob in enumerate(self.obstacles):
            if not isinstance(ob, AbstractObstacle):
                raise TypeError(
                    f"obstacles[{i}] must be a trajrep obstacle (trajrep.Circle, trajrep.Box); "
                    f"got {type(ob).__name__}"
                )
            try:
                recheck(ob)
            except (TypeError, ValueError) as err:
                raise type(err)(f"obstacles[{i}]: {err}") from err
            if max(ob.indices) >= self.state_dim:
                raise ValueError(
                    f"obstacles[{i}] uses state indices {ob.indices}, but the state has "
                    f"n={self.state_dim} components"
                )
        if self.path is not None and not callable(self.path):
            raise TypeError(f"path must be a function c(q, u, t) -> (p,); got {self.path!r}")
        self._check_goal()

    def _check_layout(self) -> None:
        """The static fields (dimensions, finite-bound rows, goal indices) are consistent."""
        n, m = self.state_dim, self.control_dim
        for dim, value in (("state_dim", n), ("control_dim", m)):
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"Constraints {dim} must be an int >= 1; got {value!r}")
        for name, dim, _, layout in _BOUNDS:
            size, idx = getattr(self, dim), getattr(self, layout)
            if not isinstance(idx, tuple) or not all(
                isinstance(i, int) and 0 <= i < size for i in idx
            ):
                raise ValueError(
                    f"Constraints {layout} must be a tuple of indices in [0, {size}) (the "
                    f"finite entries of {name}, fixed at construction); got {idx!r}"
                )
        idx = self.goal_indices
        if (
            not isinstance(idx, tuple)
            or not all(isinstance(i, int) and not isinstance(i, bool) for i in idx)
            or not all(0 <= i < n for i in idx)
            or len(set(idx)) != len(idx)
        ):
            raise ValueError(
                f"goal_indices must be distinct state indices in [0, {n}); got {idx!r}"
            )

    def _check_goal(self) -> None:
        n = self.state_dim
        if self.goal is None:
            if self.goal_indices:
                raise ValueError(
                    f"goal is None, but goal_indices = {self.goal_indices} (fixed when the "
                    "Constraints were built); build a new trajrep.Constraints(...) without a goal"
                )
            return
        if not self.goal_indices:
            raise ValueError(
                "goal was set after construction, on Constraints built without a goal "
                "(goal_indices = (), fixed at construction: the goal would be ignored); build a "
                "new trajrep.Constraints(..., goal=...)"
            )
        shape = jnp.shape(self.goal)
        if shape != (n,):
            raise ValueError(f"goal must have shape ({n},) (state_dim n); got shape {shape}")
        g = as_real_array("goal", self.goal)
        if g is not None and not np.all(np.isfinite(g[list(self.goal_indices)])):
            raise ValueError(
                f"goal must be finite at goal_indices {self.goal_indices}; got {g.tolist()}"
            )

    def check_problem(self, system, q0, u0, grid, dtype) -> None:
        """Check against the problem: dimensions, the path function's shape, ``q0`` and the
        goal against the state bounds and the obstacles (skips traced values)."""
        self.check()
        n, m = system.state_dim, system.control_dim
        if (self.state_dim, self.control_dim) != (n, m):
            raise ValueError(
                f"constraints were built for n={self.state_dim}, m={self.control_dim}; the "
                f"system {type(system).__name__} has n={n}, m={m}"
            )
        if self.path is not None:
            q = jax.ShapeDtypeStruct((n,), dtype)
            u = jax.ShapeDtypeStruct((m,), dtype)
            t = jax.ShapeDtypeStruct((), dtype)
            try:
                out = jax.eval_shape(self.path, q, u, t)
            except Exception as err:
                raise TypeError(
                    f"the path constraint c(q, u, t) failed when called on q {(n,)}, u {(m,)} "
                    f"and a scalar t: {err}"
                ) from err
            if not hasattr(out, "shape") or len(out.shape) != 1 or out.shape[0] < 1:
                raise ValueError(
                    "the path constraint c(q, u, t) must return a vector of shape (p,); got "
                    f"{getattr(out, 'shape', out)}"
                )
        if is_concrete((q0, self.q_lower, self.q_upper, self.obstacles)):
            _check_point(self, "q0", np.asarray(q0), range(n))
            if self.goal is not None and is_concrete(self.goal):
                _check_point(self, "the goal", np.asarray(self.goal), self.goal_indices)

    # --- the constraint functions --------------------------------------------------------

    @property
    def num_state_rows(self) -> int:
        """Inequality rows per node that involve the state only (bounds, obstacles)."""
        rows = sum(ob.num_rows for ob in self.obstacles)
        return len(self._q_lower_idx) + len(self._q_upper_idx) + rows

    @property
    def num_control_rows(self) -> int:
        return len(self._u_lower_idx) + len(self._u_upper_idx)

    def node_values(self, q: Array, u: Array, t: Array) -> Array:
        """All inequality rows at one node, ``(num_rows,)``, feasible where ``<= 0``:
        control bounds, then state bounds and obstacles, then the path function."""
        u_lo, u_hi, q_lo, q_hi = (self._bound(name) for name, *_ in _BOUNDS)
        rows = [
            u[_ix(self._u_upper_idx)] - u_hi[_ix(self._u_upper_idx)],
            u_lo[_ix(self._u_lower_idx)] - u[_ix(self._u_lower_idx)],
            q[_ix(self._q_upper_idx)] - q_hi[_ix(self._q_upper_idx)],
            q_lo[_ix(self._q_lower_idx)] - q[_ix(self._q_lower_idx)],
        ]
        rows += [ob(q) for ob in self.obstacles]
        if self.path is not None:
            rows.append(jnp.reshape(self.path(q, u, t), (-1,)))
        return jnp.concatenate([jnp.asarray(r, q.dtype) for r in rows])

    def _bound(self, name: str) -> Array:
        """The bound ``name`` as a ``(size,)`` array (a scalar set by ``tree_at`` broadcast)."""
        size = self.control_dim if name[0] == "u" else self.state_dim
        return jnp.broadcast_to(jnp.asarray(getattr(self, name)), (size,))

    def node_mask(self, num_rows: int) -> np.ndarray:
        """Which rows exist at node 0 (``q_0`` is given, its state-only rows are not
        constraints of the solve), ``(num_rows,)`` bool; all rows exist at nodes ``1..N``."""
        mask = np.ones(num_rows, bool)
        c = self.num_control_rows
        mask[c : c + self.num_state_rows] = False
        return mask

    def values(self, states: Array, controls: Array, ts: Array) -> Array:
        """The inequality rows at every node, ``(N + 1, num_rows)``; the rows that do not
        exist at node 0 (see :meth:`node_mask`) are ``-1`` there."""
        c = jax.vmap(self.node_values)(states, controls, ts)
        mask = self.node_mask(c.shape[1])
        return c.at[0].set(jnp.where(mask, c[0], -1.0))

    def terminal(self, q_final: Array) -> Array:
        """The goal residual ``q_N[i] - goal[i]`` over ``goal_indices``, ``(ne,)``."""
        if self.goal is None:
            return jnp.zeros((0,), q_final.dtype)
        idx = _ix(self.goal_indices)
        return q_final[idx] - jnp.asarray(self.goal)[idx]

    def violations(self, states: Array, controls: Array, ts: Array) -> dict[str, Array]:
        """The largest violation of each kind: ``control``, ``state`` (bounds and obstacles),
        ``path`` and ``terminal`` (absolute, in the constraints' own units; 0 if none).

        Runs :meth:`check` first: constraints changed with ``equinox.tree_at`` into a
        state their rows no longer describe raise instead of reporting nothing."""
        self.check()
        c = self.values(states, controls, ts)
        nc, ns = self.num_control_rows, self.num_state_rows
        pos = jnp.maximum(c, 0.0)

        def worst(x):
            return jnp.max(x, initial=0.0) if x.size else jnp.zeros((), c.dtype)

        return dict(
            control=worst(pos[:, :nc]),
            state=worst(pos[:, nc : nc + ns]),
            path=worst(pos[:, nc + ns :]),
            terminal=worst(jnp.abs(self.terminal(states[-1]))),
        )


def _ix(idx: tuple[int, ...]) -> np.ndarray:
    return np.asarray(idx, dtype=np.int32)


def _check_point(cons: Constraints, what: str, q: np.ndarray, components) -> None:
    """``q`` (the initial state or the goal) inside the state bounds and outside the
    obstacles (only the ``components`` that are fixed)."""
    n = cons.state_dim
    lo = np.broadcast_to(np.asarray(cons.q_lower, float), (n,))
    hi = np.broadcast_to(np.asarray(cons.q_upper, float), (n,))
    for i in components:
        if not lo[i] <= q[i] <= hi[i]:
            raise ValueError(
                f"{what} violates the state bounds: component {i} is {q[i]}, outside "
                f"[q_lower, q_upper] = [{lo[i]}, {hi[i]}]"
            )
    fixed = set(components)
    for j, ob in enumerate(cons.obstacles):
        if not set(ob.indices) <= fixed:
            continue
        values = np.asarray(ob(jnp.asarray(q)))
        i = int(np.argmax(values))
        if values[i] > 0:
            which = f"obstacles[{j}]" + (f" (region {i})" if values.size > 1 else "")
            raise ValueError(
                f"{what} lies inside {which} ({type(ob).__name__}): its constraint value "
                f"is {values[i]:.6g} > 0 at position {q[list(ob.indices)].tolist()}"
            )
