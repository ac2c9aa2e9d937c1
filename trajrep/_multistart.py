"""Multistart: several initial controls solved as one batch, the best kept.

Convergence of the θ-flow depends on ``u_0`` (the paper's open problem,
Sec. 5), which is what :func:`multistart` is for: ``K`` initial controls
solved as one batch (:func:`trajrep.solve_batch`), keeping the lowest final
``e_T``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jaxtyping import Array, PRNGKeyArray

from ._batch import best_index, solve_batch, take
from ._control import FourierControl
from ._problem import Problem
from ._solution import Solution
from ._solver import AbstractSolver


def fourier_perturbations(
    problem: Problem, key: PRNGKeyArray, num: int, scale: float, harmonics: int = 3
) -> Array:
    """``num`` random low-order Fourier controls in the problem's representation.

    Each is ``delta(t) = c_0 + sum_{k<=harmonics} (a_k cos(2πkt/T) + b_k sin(2πkt/T))``
    per control component, with normal coefficients damped like ``1/k`` (smooth,
    low-frequency shapes), scaled to the RMS amplitude
    ``sqrt(||delta||^2_{L2} / T) = scale``, then projected onto ``problem.control``.

    Returns:
        An array of shape ``(num, *problem.u0.shape)``.
    """
    grid, m = problem.grid, problem.system.control_dim
    basis = FourierControl(harmonics)
    decay = jnp.concatenate([jnp.ones(1), 1.0 / jnp.tile(jnp.arange(1, harmonics + 1), 2)])
    coef = jax.random.normal(key, (num, 2 * harmonics + 1, m), dtype=problem.u0.dtype)
    coef = coef * decay[:, None]
    # ||delta||^2 = sum_j M_jj c_j^2 exactly for the orthogonal Fourier basis.
    rms = jnp.sqrt(jax.vmap(lambda c: basis.inner(c, c, grid))(coef) / grid.horizon)
    coef = coef * (scale / rms)[:, None, None]

    def project(c):
        return problem.control.project(lambda t: basis.evaluate(c, t, grid), grid, m)

    return jax.vmap(project)(coef)


def control_rms(problem: Problem, p: Array) -> Array:
    """The RMS amplitude ``sqrt(<u, u>_{L2} / T)`` of the control with parameters ``p``."""
    return jnp.sqrt(problem.control.inner(p, p, problem.grid) / problem.grid.horizon)


def multistart(
    problem: Problem,
    solver: AbstractSolver | None = None,
    *,
    num_starts: int = 16,
    seed: int = 0,
    scale: float | None = None,
    harmonics: int = 3,
    chunk_size: int | None = None,
) -> tuple[Solution, Solution]:
    """Solve from ``num_starts`` initial controls as one batch and keep the best.

    The starts are ``problem.u0`` itself and ``num_starts - 1`` perturbations
    ``u0 + delta_k``, where ``delta_k`` are random Fourier terms up to
    ``harmonics`` (see :func:`fourier_perturbations`), drawn with
    ``jax.random.key(seed)``. The best start has the lowest final ``sum(e_T)``
    among those that did not diverge (:func:`best_index`); since ``u0`` is
    among the starts, multistart never does worse than a single solve.

    Args:
        problem: the :class:`Problem`.
        solver: the method, default :class:`ThetaFlow`.
        num_starts: ``K >= 1``, the batch size.
        seed: the seed of the perturbations.
        scale: the RMS amplitude of each perturbation; default the RMS
            amplitude of ``u0`` (1 if ``u0 = 0``).
        harmonics: the highest harmonic of the perturbations.
        chunk_size: as in :func:`solve_batch`.

    Returns:
        ``(best, solutions)``: the best solution (unbatched) and the batch of all
        ``K`` (start ``k`` is ``take(solutions, k)``, start 0 is ``u0``).
    """
    if not isinstance(num_starts, int) or num_starts < 1:
        raise ValueError(f"num_starts must be an int >= 1; got {num_starts!r}")
    if not isinstance(harmonics, int) or harmonics < 0:
        raise ValueError(f"harmonics must be an int >= 0; got {harmonics!r}")
    if scale is None:
        scale = float(control_rms(problem, problem.u0))
        scale = scale if scale > 0 else 1.0
    if not math.isfinite(scale) or scale <= 0:
        raise ValueError(f"scale must be finite and > 0; got {scale!r}")
    u0 = problem.u0[None]
    if num_starts > 1:
        delta = fourier_perturbations(
            problem, jax.random.key(seed), num_starts - 1, scale, harmonics
        )
        u0 = jnp.concatenate([u0, problem.u0 + delta], axis=0)
    solutions = solve_batch(problem, solver, u0=u0, chunk_size=chunk_size)
    return take(solutions, best_index(solutions)), solutions
