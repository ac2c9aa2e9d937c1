"""Checks at the API boundary, before anything is traced (clear errors, not NaNs).

Every message names the parameter, what was expected and what was given, e.g.
``"gamma must be a finite number > 0; got -1.0"``. Checks only look at
concrete values: inside ``jax.jit``/``jax.vmap`` a traced field is skipped,
so that batching over problem parameters keeps working.
"""

from __future__ import annotations

import math
import numbers

import jax
import jax.numpy as jnp
import numpy as np

from ._grid import TimeGrid

# Times (as fractions of T) where a callable weight W(t) is evaluated eagerly:
# a cheap spot check of positivity, not a proof.
_WEIGHT_PROBES = (0.0, 0.25, 0.5, 0.75, 1.0)


def _is_concrete(x) -> bool:
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(x))


def _check_finite(name: str, x) -> None:
    if _is_concrete(x):
        a = np.asarray(x)
        if not bool(np.all(np.isfinite(a))):
            bad = np.argwhere(~np.isfinite(a))
            where = tuple(int(i) for i in bad[0]) if a.ndim else ()
            raise ValueError(
                f"{name} must be finite; got {a.size - np.count_nonzero(np.isfinite(a))} "
                f"non-finite value(s), the first at index {where} ({a[where]!r})"
            )


def _as_real_array(name: str, x) -> np.ndarray | None:
    """``x`` as a NumPy array of real numbers, or ``None`` when it is traced."""
    if not _is_concrete(x):
        return None
    try:
        a = np.asarray(x)
    except Exception as err:  # e.g. ragged nested lists
        raise TypeError(f"{name} must be an array of real numbers; got {x!r}") from err
    if a.dtype == bool or not (
        np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)
    ):
        raise TypeError(f"{name} must be an array of real numbers; got dtype {a.dtype} ({x!r})")
    return a


def _check_number(name: str, x, *, low=None, high=None, low_open=True, high_open=True, expect=""):
    """A real scalar in an interval; skipped when traced."""
    if not _is_concrete(x):
        return
    msg = f"{name} must be {expect}; got {x!r}"
    if isinstance(x, bool | str) or x is None:
        raise TypeError(msg)
    try:
        a = np.asarray(x)
    except Exception as err:
        raise TypeError(msg) from err
    if a.shape != () or not (
        np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)
    ):
        raise TypeError(msg)
    v = float(a)
    if not math.isfinite(v):
        raise ValueError(msg)
    if low is not None and (v <= low if low_open else v < low):
        raise ValueError(msg)
    if high is not None and (v >= high if high_open else v > high):
        raise ValueError(msg)


def _check_types(system, task=None, control=None) -> None:
    from ._control import AbstractControl
    from ._system import ControlAffineSystem
    from ._task import AbstractTaskMap

    if not isinstance(system, ControlAffineSystem):
        raise TypeError(
            "system must be a trajrep.ControlAffineSystem (subclass it or use "
            f"trajrep.FunctionSystem); got {type(system).__name__}"
        )
    for dim in ("state_dim", "control_dim"):
        d = getattr(system, dim)
        if not isinstance(d, numbers.Integral) or isinstance(d, bool) or d < 1:
            raise ValueError(f"{type(system).__name__}.{dim} must be an int >= 1; got {d!r}")
    if task is not None and not isinstance(task, AbstractTaskMap):
        raise TypeError(
            "task must be a trajrep task map (ScalarTaskMap or VectorTaskMap); "
            f"got {type(task).__name__}"
        )
    if task is not None:
        _check_penalties(task)
    if control is not None and not isinstance(control, AbstractControl):
        raise TypeError(
            "control must be a trajrep control representation (SampledControl, "
            f"LegendreControl, FourierControl); got {type(control).__name__}"
        )


def check_problem_inputs(
    system, horizon, num_steps, problem=None, *, task=None, control=None
) -> TimeGrid:
    """Validate the parts of a :class:`Problem`; return its :class:`TimeGrid`.

    Called twice by ``Problem.__init__``: first with the raw ``system``,
    ``horizon`` and ``num_steps`` (and, optionally, ``task`` and ``control``),
    then with the assembled ``problem`` to check ``q0``, ``u0``, the system's
    shapes, the desired output and the weights.

    Raises:
        TypeError: a parameter of the wrong kind (not an int, not a system...).
        ValueError: a parameter of the right kind with a bad value or shape.
    """
    _check_types(system, task, control)
    if not isinstance(num_steps, numbers.Integral) or isinstance(num_steps, bool):
        raise TypeError(f"num_steps (N) must be an int >= 2; got {num_steps!r}")
    if num_steps < 2:
        raise ValueError(f"num_steps (N) must be an int >= 2; got {num_steps}")
    _check_number("horizon (T)", horizon, low=0.0, expect="a finite number > 0")
    grid = TimeGrid(horizon, int(num_steps))
    if problem is None:
        return grid
    _check_types(system, problem.task, problem.control)
    n, m = system.state_dim, system.control_dim
    name = type(system).__name__
    if problem.q0.shape != (n,):
        raise ValueError(
            f"q0 must have shape ({n},) (state_dim of {name}); got shape {problem.q0.shape}"
        )
    P = problem.control.num_params(grid)
    if problem.u0.shape != (P, m):
        raise ValueError(
            f"u0 must have shape ({P}, {m}) ({type(problem.control).__name__} on N={num_steps},"
            f" control_dim m={m}); got shape {problem.u0.shape}"
        )
    _check_finite("q0", problem.q0)
    _check_finite("u0", problem.u0)
    _check_system_shapes(system, problem.q0)
    r = system.output_dim
    _check_desired(problem.task.desired, r, problem.q0.dtype)
    _check_weights(problem.task.weights, r, grid, problem.q0.dtype)
    return grid


def _eval_shape(label: str, fn, *args):
    # A function that cannot even be traced would otherwise surface as a
    # traceback from deep inside the solve; name the culprit here instead.
    try:
        return jax.eval_shape(fn, *args)
    except Exception as err:
        shapes = ", ".join(f"shape {a.shape} {a.dtype}" for a in args)
        raise TypeError(f"{label} failed when called on an array of {shapes}: {err}") from err


def _check_system_shapes(system, q0) -> None:
    n, m = system.state_dim, system.control_dim
    q = jax.ShapeDtypeStruct((n,), q0.dtype)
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


def _check_weights(w, r: int, grid: TimeGrid, dtype) -> None:
    expect = "finite and > 0"
    if callable(w):
        out = _eval_shape("weights W(t)", w, jax.ShapeDtypeStruct((), dtype))
        if getattr(out, "shape", None) not in ((), (r,)):
            raise ValueError(
                f"weights W(t) must return a scalar or shape ({r},); "
                f"got {getattr(out, 'shape', out)}"
            )
        if not _is_concrete(grid.horizon):
            return
        ts = np.asarray(_WEIGHT_PROBES) * float(grid.horizon)
        try:
            values = np.asarray(jax.vmap(w)(jnp.asarray(ts, dtype=dtype)))
        except Exception:  # not vmappable eagerly (e.g. Python control flow): skip the spot check
            return
        if not np.all(np.isfinite(values)) or not np.all(values > 0):
            raise ValueError(f"weights W(t) must be {expect}; got W({ts.tolist()}) = {values!r}")
        return
    a = _as_real_array("weights", w)
    if a is None:
        return
    if a.shape not in ((), (r,)):
        raise ValueError(f"weights must be a scalar or shape ({r},); got shape {a.shape}")
    if not np.all(np.isfinite(a)) or not np.all(a > 0):
        raise ValueError(f"weights must be {expect}; got {w!r}")


def check_initial_control(problem, u0):
    """Validate an initial control given to :func:`trajrep.solve`."""
    _as_real_array("u0", u0)
    u0 = jnp.asarray(u0, dtype=problem.u0.dtype)
    if u0.shape != problem.u0.shape:
        raise ValueError(
            f"u0 must have the shape of problem.u0, {problem.u0.shape}; got shape {u0.shape}"
        )
    _check_finite("u0", u0)
    return u0


def check_solver(solver) -> None:
    """Validate the concrete options of a solver before :func:`trajrep.solve` traces it.

    For a :class:`ThetaFlow` (13): ``gamma > 0`` (the decay rate of (11)),
    the θ-integrator tolerances, the stop rules and the step budget. Other
    :class:`AbstractSolver` subclasses only get the type check.

    Raises:
        TypeError: ``solver`` is not a trajrep solver, or a field of the wrong kind.
        ValueError: a field with a value out of range.
    """
    import diffrax

    from ._base import AbstractSolver
    from ._flow import ThetaFlow
    from ._integrate import AbstractIntegrator

    if not isinstance(solver, AbstractSolver):
        raise TypeError(
            f"solver must be a trajrep solver (e.g. trajrep.ThetaFlow); got {type(solver).__name__}"
        )
    if not isinstance(solver, ThetaFlow):
        return
    pos = "a finite number > 0"
    _check_number("gamma", solver.gamma, low=0.0, expect=pos)
    _check_number("rtol", solver.rtol, low=0.0, expect=pos)
    _check_number("atol", solver.atol, low=0.0, expect=pos)
    if solver.dtheta is not None:
        _check_number("dtheta", solver.dtheta, low=0.0, expect=pos + " (or None: adaptive)")
    if solver.dtheta_min is not None:
        _check_number(
            "dtheta_min", solver.dtheta_min, low=0.0, expect=pos + " (or None: no stiffness stop)"
        )
    _check_number("damping", solver.damping, low=0.0, low_open=False, expect="a finite number >= 0")
    _check_number("saturation", solver.saturation, low=0.0, high=1.0, expect="a number in (0, 1)")
    _check_number("law_tolerance", solver.law_tolerance, low=0.0, expect=pos)
    _check_number("target_rtol", solver.target_rtol, low=0.0, high=1.0, expect="a number in (0, 1)")
    _check_number(
        "target_atol", solver.target_atol, low=0.0, low_open=False, expect="a finite number >= 0"
    )
    if solver.theta_max is not None:
        _check_number("theta_max", solver.theta_max, low=0.0, expect=pos + " (or None)")
    _check_number("divergence", solver.divergence, low=1.0, expect="a finite number > 1")
    steps = solver.max_steps
    if not isinstance(steps, numbers.Integral) or isinstance(steps, bool) or steps < 1:
        raise ValueError(f"max_steps must be an int >= 1; got {steps!r}")
    if not isinstance(solver.theta_solver, diffrax.AbstractSolver):
        raise TypeError(
            "theta_solver must be a diffrax solver (e.g. diffrax.Tsit5()); "
            f"got {type(solver.theta_solver).__name__}"
        )
    if not isinstance(solver.integrator, AbstractIntegrator):
        raise TypeError(
            "integrator must be a trajrep integrator (trajrep.RK4 or trajrep.DiffraxIntegrator);"
            f" got {type(solver.integrator).__name__}"
        )


def _check_penalties(task) -> None:
    from ._task import VectorTaskMap

    for name in ("control_penalty", "rate_penalty"):
        value = getattr(task, name)
        if not _is_concrete(value):
            continue
        v = np.asarray(value)
        if v.shape != () or not np.isfinite(v) or v < 0:
            raise ValueError(f"{name} must be a finite number >= 0; got {value!r}")
        if v > 0 and isinstance(task, VectorTaskMap):
            raise ValueError(
                f"{name} applies to the scalar task map K1 (ScalarTaskMap); a VectorTaskMap "
                f"would add it to every component. Got {name}={value!r} on a VectorTaskMap"
            )


def check_entry(problem, solver) -> None:
    """The checks every public entry point (solve, solve_batch, ...) starts with:
    the types of ``problem`` and ``solver``, then the solver's options."""
    from ._base import AbstractSolver
    from ._problem import Problem

    if not isinstance(problem, Problem):
        raise TypeError(f"problem must be a trajrep.Problem; got {type(problem).__name__}")
    if not isinstance(solver, AbstractSolver):
        raise TypeError(f"solver must be a trajrep solver; got {type(solver).__name__}")
    check_solver(solver)
