"""Pieces shared by the iterative solvers' ``lax.while_loop``s (GN/LM, multiple shooting, optax)."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array

from .._flow import build_solution
from .._integrate import AbstractIntegrator
from .._jacobian import linearise
from .._problem import Problem
from .._solution import Solution, Status

RUNNING = -1
"""Status code of a loop that has not stopped yet."""


def vdot(a: Array, b: Array) -> Array:
    """``sum(a * b)`` over arrays of any (equal) shape."""
    return jnp.sum(a * b)


def damping_update(good, ratio, mu, factor, damping, scale):
    """Nielsen's update of the LM parameter ``mu`` (and its growth factor) after a trial step.

    An accepted step shrinks ``mu`` by a factor in [1/3, 1) set by the gain ratio
    (to 0, plain Gauss-Newton, when ``damping`` is 0 and the model is good); a
    rejected one grows it by ``factor``, which doubles on every rejection in a row.
    """
    shrink = jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * ratio - 1.0) ** 3)
    mu_good = jnp.where((damping == 0.0) & (ratio > 0.75), 0.0, mu * shrink)
    mu_bad = jnp.where(mu > 0, mu * factor, 1e-3 * scale)
    return jnp.where(good, mu_good, mu_bad), jnp.where(good, 2.0, 2.0 * factor)


def iteration_status(converged, finite, saturated, out_of_steps):
    """The loop's status code: converged, else diverged, saturated, out of steps or running."""
    status = jnp.where(out_of_steps, Status.MAX_STEPS, RUNNING)
    status = jnp.where(saturated, Status.SATURATED, status)
    status = jnp.where(~finite, Status.DIVERGED, status)
    return jnp.where(converged, Status.CONVERGED, status).astype(jnp.int32)


def loop_solution(
    problem: Problem,
    integrator: AbstractIntegrator,
    p: Array,
    *,
    value0: Array,
    iterations: Array,
    accepted: Array,
    evaluations: Array,
    history_iterations: Array,
    history_values: Array,
    status: Array,
) -> Solution:
    """The :class:`Solution` of an iterative solve: the final control's rollout and the
    loop's record (iteration numbers of the accepted steps play the role of θ)."""
    return build_solution(
        problem,
        p,
        linearise(problem, integrator, p),
        theta=history_iterations,
        error_history=history_values,
        error_initial=jnp.reshape(value0, (1,)),
        theta_final=iterations.astype(p.dtype),
        status=status,
        num_steps=accepted,
        num_rejected=iterations - accepted,
        num_evaluations=evaluations,
    )
