"""Control representations: a finite vector ``p`` plus its L2 Gram (mass) matrix.

Every representation maps its parameters ``p`` (an array whose last axis is
the control dimension m) to control values at the stage times of an RK4 step
on the grid (nodes and midpoints), and to ``u(t)`` at any ``t``. With the
mass matrix ``M`` of the L2 inner product, ``<u_a, u_b> = p_a . M p_b``, the
L2 representer of the derivative ``g = de_T/dp`` is ``alpha = M^{-1} g``
(ALGORITHM.md, "Discretisation").
"""

from __future__ import annotations

import abc
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._checks import check_int
from ._grid import TimeGrid


class AbstractControl(eqx.Module):
    """Base class of control representations (parametric or non-parametric)."""

    @abc.abstractmethod
    def num_params(self, grid: TimeGrid) -> int:
        """Length of the first axis of ``p`` (samples or basis functions)."""

    @abc.abstractmethod
    def stage_values(self, p: Array, grid: TimeGrid) -> tuple[Array, Array]:
        """Control at the grid nodes ``(N+1, m)`` and at the midpoints ``(N, m)``."""

    def stage_controls(self, p: Array, grid: TimeGrid) -> Array:
        """The stage controls of every RK4 step, ``a_k = (u_k, u_{k+1/2}, u_{k+1})``,
        shape ``(N, 3, m)``: all that the rollout of (1) sees of the control."""
        return self.stage_controls_vjp(p, grid)[0]

    def stage_controls_vjp(self, p: Array, grid: TimeGrid):
        """``(a, pullback)``: :meth:`stage_controls` and its transpose, which maps
        gradients with respect to the stage controls ``(N, 3, m)`` to ``p``'s."""
        (nodes, mids), vjp = jax.vjp(lambda p_: self.stage_values(p_, grid), p)
        a = jnp.stack([nodes[:-1], mids, nodes[1:]], axis=1)

        def pullback(ga: Array) -> Array:
            # Nodes k and k+1 are the first and last stage of step k.
            g_nodes = jnp.zeros_like(nodes).at[:-1].add(ga[:, 0]).at[1:].add(ga[:, 2])
            return vjp((g_nodes, ga[:, 1]))[0]

        return a, pullback

    @abc.abstractmethod
    def evaluate(self, p: Array, t: Float[Array, ""], grid: TimeGrid) -> Array:
        """``u(t)``, shape ``(m,)``, for any ``t`` in ``[0, T]``."""

    def refined_stage_controls(self, p: Array, grid: TimeGrid, substeps: int) -> Array:
        """The stage controls of RK4 on a grid ``substeps`` times finer, shape
        ``(N substeps, 3, m)``: ``u`` at each fine step's start, midpoint and end (the
        exact control, evaluated between samples; what a re-integration sees)."""
        fine = jnp.linspace(0.0, 1.0, grid.num_steps * substeps + 1) * grid.horizon
        mid = 0.5 * (fine[:-1] + fine[1:])
        u_fine = jax.vmap(lambda t: self.evaluate(p, t, grid))(fine)
        u_mid = jax.vmap(lambda t: self.evaluate(p, t, grid))(mid)
        return jnp.stack([u_fine[:-1], u_mid, u_fine[1:]], axis=1)

    @abc.abstractmethod
    def mass_diagonal(self, grid: TimeGrid) -> Float[Array, " P"]:
        """Diagonal of the L2 mass matrix (one entry per row of ``p``)."""

    @abc.abstractmethod
    def project(self, fn: Callable, grid: TimeGrid, control_dim: int) -> Array:
        """Parameters that represent the function ``t -> u(t)``."""

    def jump_times(self, grid: TimeGrid) -> Array | None:
        """Times where ``u`` has kinks (an adaptive integrator must step to them)."""
        return None

    def mass_solve(self, g: Array, grid: TimeGrid) -> Array:
        """``M^{-1} g`` for ``g`` shaped like ``p``."""
        return g / self.mass_diagonal(grid)[:, None]

    def inner(self, a: Array, b: Array, grid: TimeGrid) -> Float[Array, ""]:
        """The L2 inner product ``<u_a, u_b> = a . M b``."""
        return jnp.sum(self.mass_diagonal(grid)[:, None] * a * b)


class SampledControl(AbstractControl):
    """Non-parametric control: ``N + 1`` samples on the grid, linear in between.

    ``p`` has shape ``(N + 1, m)``. The mass matrix is the lumped (trapezoid)
    one, ``diag(h/2, h, ..., h, h/2)``, so ``alpha`` at node k is
    ``g_k / w_k``.

    Every step's stage controls depend only on the two samples of its
    interval; :meth:`interval_stages` and :meth:`interval_jacobians` say how,
    and are what the stage-wise (Riccati) solvers build on.
    """

    def num_params(self, grid):
        return grid.num_steps + 1

    def stage_values(self, p, grid):
        return p, self.interval_stages(p[:-1], p[1:])[..., 1, :]

    def interval_stages(self, u_k: Array, u_next: Array) -> Array:
        """Stage controls ``(..., 3, m)`` of steps whose samples are ``u_k`` and ``u_{k+1}``:
        ``(u_k, (u_k + u_{k+1}) / 2, u_{k+1})`` (linear interpolation)."""
        return jnp.stack([u_k, 0.5 * (u_k + u_next), u_next], axis=-2)

    def interval_jacobians(self, Fa: Array) -> tuple[Array, Array]:
        """Map a step's stage-control Jacobian ``Fa`` ``(N, n, 3, m)`` onto its samples.

        Returns ``(P, Q)``, each ``(N, n, m)``, with
        ``dq_{k+1} = ... + P_k du_k + Q_k du_{k+1}``: the chain rule through
        :meth:`interval_stages` (the midpoint stage is shared half and half).
        """
        return Fa[:, :, 0] + 0.5 * Fa[:, :, 1], Fa[:, :, 2] + 0.5 * Fa[:, :, 1]

    def evaluate(self, p, t, grid):
        return jax.vmap(lambda col: jnp.interp(t, grid.ts, col), in_axes=1)(p)

    def refined_stage_controls(self, p, grid, substeps):
        # Linear within each interval, so the fine stages are fixed blends of its two
        # samples: no search for the interval of each time (a uniform grid's fine times
        # fall on known intervals).
        s = jnp.arange(2 * substeps + 1, dtype=p.dtype) / (2 * substeps)  # 0, 1/2S, .., 1
        frac = jnp.stack([s[0:-1:2], s[1::2], s[2::2]], axis=1)  # (S, 3)
        u_k, du = p[:-1, None, None, :], (p[1:] - p[:-1])[:, None, None, :]
        a = u_k + frac[None, :, :, None] * du  # (N, S, 3, m)
        return a.reshape(-1, 3, p.shape[-1])

    def mass_diagonal(self, grid):
        return grid.trapezoid_weights

    def project(self, fn, grid, control_dim):
        return jnp.reshape(jax.vmap(fn)(grid.ts), (grid.num_steps + 1, control_dim))

    def jump_times(self, grid):
        return grid.ts[1:-1]


class _BasisControl(AbstractControl):
    """Parametric control ``u(t) = sum_j p_j phi_j(t)`` in an L2-orthogonal basis."""

    @abc.abstractmethod
    def basis(self, t: Array, horizon) -> Array:
        """``phi_j(t)``, shape ``(..., P)``."""

    def stage_values(self, p, grid):
        return self.basis(grid.ts, grid.horizon) @ p, self.basis(grid.midpoints, grid.horizon) @ p

    def evaluate(self, p, t, grid):
        return self.basis(t, grid.horizon) @ p

    def project(self, fn, grid, control_dim):
        # L2 projection by Gauss-Legendre quadrature, exact for the basis itself.
        x, w = np.polynomial.legendre.leggauss(4 * self.num_params(grid) + 16)
        t = 0.5 * (jnp.asarray(x) + 1.0) * grid.horizon
        w = 0.5 * jnp.asarray(w) * grid.horizon
        values = jnp.reshape(jax.vmap(fn)(t), (t.shape[0], control_dim))
        phi = self.basis(t, grid.horizon)
        return (phi * w[:, None]).T @ values / self.mass_diagonal(grid)[:, None]


class LegendreControl(_BasisControl):
    """Shifted Legendre polynomials ``P_j(2t/T - 1)``, ``j = 0..degree``.

    Gram matrix ``diag(T / (2j + 1))``.
    """

    degree: int = eqx.field(static=True, default=8)

    def __check_init__(self):
        check_int("degree", self.degree, low=0)

    def num_params(self, grid):
        return self.degree + 1

    def basis(self, t, horizon):
        x = 2.0 * jnp.asarray(t) / horizon - 1.0
        cols = [jnp.ones_like(x), x]
        for j in range(1, self.degree):
            cols.append(((2 * j + 1) * x * cols[j] - j * cols[j - 1]) / (j + 1))
        return jnp.stack(cols[: self.degree + 1], axis=-1)

    def mass_diagonal(self, grid):
        j = jnp.arange(self.degree + 1)
        return grid.horizon / (2.0 * j + 1.0)


class FourierControl(_BasisControl):
    """Truncated Fourier series ``1, cos(2 pi k t/T), sin(2 pi k t/T)``, ``k = 1..K``.

    Gram matrix ``diag(T, T/2, ..., T/2)``.
    """

    harmonics: int = eqx.field(static=True, default=4)

    def __check_init__(self):
        check_int("harmonics", self.harmonics, low=0)

    def num_params(self, grid):
        return 2 * self.harmonics + 1

    def basis(self, t, horizon):
        t = jnp.asarray(t)
        k = jnp.arange(1, self.harmonics + 1)
        phase = 2.0 * jnp.pi * t[..., None] * k / horizon
        return jnp.concatenate([jnp.ones_like(t)[..., None], jnp.cos(phase), jnp.sin(phase)], -1)

    def mass_diagonal(self, grid):
        half = jnp.full((2 * self.harmonics,), 0.5) * grid.horizon
        return jnp.concatenate([jnp.ones((1,)) * grid.horizon, half])
