"""A trajectory reproduction / tracking problem (paper, Sec. 2), and its checks.

:meth:`Problem.check` is cheap (shape evaluation, no solve) and every entry
point calls it again, so that a problem changed with ``equinox.tree_at`` (how
users batch and co-design, bypassing ``__init__``) gets the same message as a
freshly built one instead of a broadcasting error from inside JAX.
"""

from __future__ import annotations

import numbers
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._checks import as_real_array, check_finite, check_number, is_concrete, recheck
from ._constraints import Constraints
from ._control import AbstractControl, SampledControl
from ._grid import TimeGrid
from ._system import ControlAffineSystem
from ._task import AbstractTaskMap

# Times (as fractions of T) where a callable weight W(t) is evaluated eagerly:
# a cheap spot check of positivity, not a proof.
_WEIGHT_PROBES = (0.0, 0.25, 0.5, 0.75, 1.0)


DEFAULT_NUM_STEPS = 1000
"""The default number of grid intervals ``N``: of :class:`Problem`, of
:func:`trajrep.paper.simulation` and of the command line's ``--samples``."""


class Problem(eqx.Module):
    """Find ``u`` on ``[0, T]`` so that ``y = k(q)`` follows ``y_d`` (paper, Sec. 2).

    Attributes:
        system: the control-affine system (1).
        task: the task map (K1 or K2) with the desired output and weights.
        q0: the initial state ``q(0)``, shape ``(n,)``.
        u0: parameters of the initial control ``u_0`` of the θ-flow, in the
            representation ``control`` (a callable ``t -> u(t)`` is projected).
        grid: the time grid (horizon ``T`` and ``N`` intervals).
        control: the control representation (default: sampled on the grid).
        constraints: bounds, obstacles, path inequalities and a goal pose
            (:class:`~trajrep.Constraints`), or ``None`` (the paper's
            unconstrained problem). Only solvers with ``supports_constraints``
            accept a constrained problem.

    Raises:
        TypeError: a part of the wrong kind (not a system, not an int ``N``...).
        ValueError: a part of the right kind with a bad value or shape.
    """

    system: ControlAffineSystem
    task: AbstractTaskMap
    q0: Float[Array, " n"]
    u0: Float[Array, "P m"]
    grid: TimeGrid
    control: AbstractControl
    constraints: Constraints | None

    def __init__(
        self,
        system: ControlAffineSystem,
        task: AbstractTaskMap,
        q0: Array,
        u0: Array | Callable[[Array], Array],
        horizon: float,
        num_steps: int = DEFAULT_NUM_STEPS,
        control: AbstractControl | None = None,
        constraints: Constraints | None = None,
    ):
        control = SampledControl() if control is None else control
        _check_parts(system, task, control)
        if not isinstance(num_steps, numbers.Integral) or isinstance(num_steps, bool):
            raise TypeError(f"num_steps (N) must be an int >= 2; got {num_steps!r}")
        if num_steps < 2:
            raise ValueError(f"num_steps (N) must be an int >= 2; got {num_steps}")
        check_number("horizon (T)", horizon, low=0.0, expect="a finite number > 0")
        grid = TimeGrid(horizon, int(num_steps))
        self.system = system
        self.task = task
        self.grid = grid
        self.control = control
        self.constraints = constraints
        self.q0 = _as_real_array("q0", q0)
        if callable(u0):
            m = system.control_dim
            out = jax.eval_shape(u0, jax.ShapeDtypeStruct((), jnp.result_type(float)))
            if out.size != m:
                raise ValueError(f"u0(t) must return shape ({m},) (control_dim m); got {out.shape}")
            u0 = control.project(u0, grid, m)
        self.u0 = _as_real_array("u0", u0)
        self.check()

    def check(self) -> None:
        """Check the parts' kinds, the shapes of ``q0``, ``u0`` and of the system's
        functions, the desired output, the weights and finiteness; skips traced values.

        Raises:
            TypeError, ValueError: naming the part, what was expected and what was given.
        """
        system, grid = self.system, self.grid
        _check_parts(system, self.task, self.control)
        # The system's own checks (e.g. the ECSA extended system's constraints), which
        # equinox.tree_at skips.
        recheck(system)
        n, m = system.state_dim, system.control_dim
        name = type(system).__name__
        if jnp.shape(self.q0) != (n,):
            raise ValueError(
                f"q0 must have shape ({n},) (state_dim of {name}); got shape {jnp.shape(self.q0)}"
            )
        P = self.control.num_params(grid)
        if jnp.shape(self.u0) != (P, m):
            raise ValueError(
                f"u0 must have shape ({P}, {m}) ({type(self.control).__name__} on "
                f"N={grid.num_steps}, control_dim m={m}); got shape {jnp.shape(self.u0)}"
            )
        check_number("horizon (T)", grid.horizon, low=0.0, expect="a finite number > 0")
        check_finite("q0", self.q0)
        check_finite("u0", self.u0)
        dtype = jnp.result_type(self.q0)
        # The functions' shapes depend only on the problem's structure, its functions and
        # its arrays' shapes: evaluated once per such key (tracing costs milliseconds), while
        # the values above are checked on every call.
        key = _shape_key(self)
        r = _CHECKED_SHAPES.get(key) if key is not None else None
        if r is None:
            _check_system_shapes(system, dtype)
            r = system.output_dim
            _check_desired(self.task.desired, r, dtype)
            _check_weights_shape(self.task.weights, r, dtype)
            if key is not None:
                if len(_CHECKED_SHAPES) >= _MAX_CACHED:
                    _CHECKED_SHAPES.pop(next(iter(_CHECKED_SHAPES)))
                _CHECKED_SHAPES[key] = r  # the output dimension
        _check_weights(self.task.weights, r, grid, dtype, self.task.allows_zero_weights)
        _check_channel_weights("control_penalty", self.task.control_penalty, m, "control_dim m")
        _check_channel_weights("terminal_weights", self.task.terminal_weights, r, "output_dim r")
        if self.constraints is not None:
            if not isinstance(self.constraints, Constraints):
                raise TypeError(
                    "constraints must be trajrep.Constraints (or None); got "
                    f"{type(self.constraints).__name__}"
                )
            self.constraints.check_problem(system, self.q0, self.u0, grid, dtype)

    @property
    def num_components(self) -> int:
        """``s``: the number of components of ``e_T`` (1 for K1, r for K2)."""
        return self.task.num_components(self.system.output_dim)

    def control_values(self, p: Array) -> Array:
        """The control sampled at the grid nodes, ``(N + 1, m)``."""
        return self.control.stage_values(p, self.grid)[0]


_CHECKED_SHAPES: dict = {}  # shape key -> output dimension r, for keys that passed
_MAX_CACHED = 256


def _shape_key(problem: Problem):
    """A hashable key of what the shape checks depend on, or ``None`` (then no caching)."""
    leaves, treedef = jax.tree_util.tree_flatten(problem)
    parts = []
    for leaf in leaves:
        if hasattr(leaf, "shape") and hasattr(leaf, "dtype"):
            parts.append((tuple(leaf.shape), str(leaf.dtype)))
        else:
            parts.append(leaf)  # functions and Python numbers: by identity / value
    key = (treedef, tuple(parts))
    try:
        hash(key)
    except TypeError:
        return None
    return key


def check_initial_control(problem: Problem, u0) -> Array:
    """Validate an initial control given to an entry point (shape of ``problem.u0``)."""
    as_real_array("u0", u0)
    u0 = jnp.asarray(u0, dtype=problem.u0.dtype)
    if u0.shape != problem.u0.shape:
        raise ValueError(
            f"u0 must have the shape of problem.u0, {problem.u0.shape}; got shape {u0.shape}"
        )
    check_finite("u0", u0)
    return u0


def _as_real_array(name: str, x) -> Array:
    try:
        return jnp.asarray(x, dtype=jnp.result_type(float))
    except (TypeError, ValueError) as err:
        raise TypeError(f"{name} must be an array of real numbers; got {x!r}") from err


def _check_parts(system, task, control) -> None:
    if not isinstance(system, ControlAffineSystem):
        raise TypeError(
            "system must be a trajrep.ControlAffineSystem (subclass it or use "
            f"trajrep.FunctionSystem); got {type(system).__name__}"
        )
    for dim, letter in (("state_dim", "n"), ("control_dim", "m")):
        if not hasattr(system, dim):
            raise TypeError(
                f"{type(system).__name__} must set {dim} ({letter}), e.g. `{dim} = 3` in the "
                "class body"
            )
        d = getattr(system, dim)
        if not isinstance(d, numbers.Integral) or isinstance(d, bool) or d < 1:
            raise ValueError(f"{type(system).__name__}.{dim} must be an int >= 1; got {d!r}")
    if not isinstance(task, AbstractTaskMap):
        raise TypeError(
            "task must be a trajrep task map (ScalarTaskMap or VectorTaskMap); "
            f"got {type(task).__name__}"
        )
    task.check()
    if not isinstance(control, AbstractControl):
        raise TypeError(
            "control must be a trajrep control representation (SampledControl, "
            f"LegendreControl, FourierControl); got {type(control).__name__}"
        )


def _eval_shape(label: str, fn, *args):
    # A function that cannot even be traced would otherwise surface as a
    # traceback from deep inside the solve; name the culprit here instead.
    try:
        return jax.eval_shape(fn, *args)
    except Exception as err:
        shapes = ", ".join(f"shape {a.shape} {a.dtype}" for a in args)
        raise TypeError(f"{label} failed when called on an array of {shapes}: {err}") from err


def _check_system_shapes(system, dtype) -> None:
    n, m = system.state_dim, system.control_dim
    q = jax.ShapeDtypeStruct((n,), dtype)
    name = type(system).__name__
    for method, expected in (("drift", (n,)), ("control_matrix", (n, m))):
        got = _eval_shape(f"{name}.{method}(q)", getattr(system, method), q)
        if not hasattr(got, "shape"):
            raise TypeError(
                f"{name}.{method}(q) must return an array of shape {expected}; got {got}"
            )
        if got.shape != expected:
            raise ValueError(
                f"{name}.{method}(q) must return shape {expected} (n={n}, m={m}); "
                f"got shape {got.shape}"
            )
    got = _eval_shape(f"{name}.output(q)", system.output, q)
    if not hasattr(got, "shape") or len(got.shape) != 1 or got.shape[0] < 1:
        raise ValueError(
            f"{name}.output(q) must return a vector of shape (r,); got {getattr(got, 'shape', got)}"
        )


def _check_desired(desired, r: int, dtype) -> None:
    if not callable(desired):
        raise TypeError(f"the desired output y_d must be a function t -> (r,); got {desired!r}")
    yd = _eval_shape("the desired output y_d(t)", desired, jax.ShapeDtypeStruct((), dtype))
    if getattr(yd, "shape", None) != (r,):
        raise ValueError(
            f"the desired output y_d(t) must have shape ({r},), the system's output "
            f"dimension r; got {getattr(yd, 'shape', yd)}"
        )


def _check_weights_shape(w, r: int, dtype) -> None:
    if callable(w):
        out = _eval_shape("weights W(t)", w, jax.ShapeDtypeStruct((), dtype))
        if getattr(out, "shape", None) not in ((), (r,)):
            raise ValueError(
                f"weights W(t) must return a scalar or shape ({r},); "
                f"got {getattr(out, 'shape', out)}"
            )


def _check_channel_weights(name: str, w, size: int, what: str) -> None:
    shape = jnp.shape(w)
    if shape not in ((), (size,)):
        raise ValueError(f"{name} must be a scalar or have shape ({size},) ({what}); got {shape}")


def _check_weights(w, r: int, grid: TimeGrid, dtype, allow_zero: bool = False) -> None:
    """Positive, finite weights (a callable ``W(t)`` spot-checked at a few times)."""
    expect = "finite and >= 0" if allow_zero else "finite and > 0"

    def ok(values):
        return np.all(np.isfinite(values)) and np.all(values >= 0 if allow_zero else values > 0)

    if callable(w):
        if not (is_concrete(grid.horizon) and is_concrete(w)):
            return
        ts = np.asarray(_WEIGHT_PROBES) * float(grid.horizon)
        try:
            values = np.asarray(jax.vmap(w)(jnp.asarray(ts, dtype=dtype)))
        except Exception:  # not vmappable eagerly (e.g. Python control flow): skip the spot check
            return
        if not ok(values):
            raise ValueError(f"weights W(t) must be {expect}; got W({ts.tolist()}) = {values!r}")
        return
    a = as_real_array("weights", w)
    if a is None:
        return
    if a.shape not in ((), (r,)):
        raise ValueError(f"weights must be a scalar or shape ({r},); got shape {a.shape}")
    if not ok(a):
        raise ValueError(f"weights must be {expect}; got {w!r}")
