"""Checks at the API boundary, before anything is traced (clear errors, not NaNs)."""

from __future__ import annotations

import numbers

import jax
import jax.numpy as jnp
import numpy as np

from ._grid import TimeGrid


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _check_finite(name: str, x) -> None:
    if _is_concrete(x) and not bool(np.all(np.isfinite(np.asarray(x)))):
        raise ValueError(f"{name} must be finite; got non-finite values in {np.asarray(x)!r}")


def check_problem_inputs(system, horizon, num_steps, problem=None) -> TimeGrid:
    """Validate the parts of a :class:`Problem`; return its :class:`TimeGrid`."""
    if not isinstance(num_steps, numbers.Integral) or isinstance(num_steps, bool):
        raise TypeError(f"num_steps must be an int; got {num_steps!r}")
    if num_steps < 2:
        raise ValueError(f"num_steps (N) must be >= 2; got {num_steps}")
    if _is_concrete(horizon):
        h = np.asarray(horizon)
        if h.shape != () or not np.isfinite(h) or not h > 0:
            raise ValueError(f"horizon T must be a finite positive scalar; got {horizon!r}")
    grid = TimeGrid(horizon, int(num_steps))
    if problem is None:
        return grid
    n, m = system.state_dim, system.control_dim
    if problem.q0.shape != (n,):
        raise ValueError(
            f"q0 must have shape ({n},) for {type(system).__name__}; got {problem.q0.shape}"
        )
    P = problem.control.num_params(grid)
    if problem.u0.shape != (P, m):
        raise ValueError(
            f"u0 must have shape ({P}, {m}) for {type(problem.control).__name__} on N={num_steps}"
            f" with m={m}; got {problem.u0.shape}"
        )
    _check_finite("q0", problem.q0)
    _check_finite("u0", problem.u0)
    _check_system_shapes(system, problem.q0)
    r = system.output_dim
    yd = jax.eval_shape(problem.task.desired, jax.ShapeDtypeStruct((), jnp.result_type(float)))
    if yd.shape != (r,):
        raise ValueError(
            f"the desired output y_d(t) must have shape ({r},), the system's output; got {yd.shape}"
        )
    w = problem.task.weights
    if not callable(w) and _is_concrete(w):
        w = np.asarray(w)
        if w.shape not in ((), (r,)):
            raise ValueError(f"weights must be a scalar or shape ({r},); got {w.shape}")
        if not np.all(np.isfinite(w)) or not np.all(w > 0):
            raise ValueError(f"weights must be finite and > 0; got {w!r}")
    return grid


def _check_system_shapes(system, q0) -> None:
    n, m = system.state_dim, system.control_dim
    q = jax.ShapeDtypeStruct((n,), q0.dtype)
    name = type(system).__name__
    for method, expected in (("drift", (n,)), ("control_matrix", (n, m))):
        got = jax.eval_shape(getattr(system, method), q).shape
        if got != expected:
            raise ValueError(f"{name}.{method}(q) must return shape {expected}; got {got}")
    got = jax.eval_shape(system.output, q).shape
    if len(got) != 1:
        raise ValueError(f"{name}.output(q) must return a vector (r,); got shape {got}")


def check_initial_control(problem, u0):
    """Validate an initial control given to :func:`trajrep.solve`."""
    u0 = jnp.asarray(u0, dtype=problem.u0.dtype)
    if u0.shape != problem.u0.shape:
        raise ValueError(
            f"u0 must have the shape of problem.u0, {problem.u0.shape}; got {u0.shape}"
        )
    _check_finite("u0", u0)
    return u0
