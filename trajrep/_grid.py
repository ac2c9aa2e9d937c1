"""The time grid on [0, T] that every discretised quantity lives on."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float


class TimeGrid(eqx.Module):
    """Uniform grid ``t_k = k T / N``, ``k = 0..N``, on the motion horizon ``[0, T]``.

    The state is integrated on this grid, the task-map integrals (6) are
    trapezoid sums over it, and a sampled control keeps one value per node.

    Attributes:
        horizon: the motion horizon ``T > 0``.
        num_steps: the number of intervals ``N >= 2`` (so ``N + 1`` nodes).
    """

    horizon: float | Float[Array, ""]
    num_steps: int = eqx.field(static=True)

    @property
    def step(self) -> Float[Array, ""]:
        return jnp.asarray(self.horizon) / self.num_steps

    @property
    def _fixed(self) -> bool:
        # A Python horizon: the grid's arrays are constants, computed in NumPy by the same
        # float64 arithmetic, so that out of jit a new N compiles no small program for each
        # operation. An array or traced horizon takes the jnp path.
        return isinstance(self.horizon, int | float)

    @staticmethod
    def _array(values: np.ndarray) -> Array:
        return jnp.asarray(values, dtype=jnp.result_type(float))

    @property
    def _unit(self) -> np.ndarray:
        return np.linspace(0.0, 1.0, self.num_steps + 1)

    @property
    def ts(self) -> Float[Array, " N+1"]:
        if self._fixed:
            return self._array(self._unit * self.horizon)
        return self._array(self._unit) * self.horizon

    @property
    def midpoints(self) -> Float[Array, " N"]:
        if self._fixed:
            ts = self._unit * self.horizon
            return self._array(0.5 * (ts[:-1] + ts[1:]))
        ts = self.ts
        return 0.5 * (ts[:-1] + ts[1:])

    @property
    def trapezoid_weights(self) -> Float[Array, " N+1"]:
        """Weights of the composite trapezoid rule: ``h/2, h, ..., h, h/2``."""
        # A constant pattern times h: one multiply to trace, not two scatters.
        pattern = np.ones(self.num_steps + 1)
        pattern[[0, -1]] = 0.5
        if self._fixed:
            return self._array(pattern * (self.horizon / self.num_steps))
        return self._array(pattern) * self.step
