"""Task maps: the scalar K1 (6) and the vector K2 of the paper."""

from __future__ import annotations

import abc
from collections.abc import Callable
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._checks import check_nonnegative, is_concrete


class AbstractTaskMap(eqx.Module):
    """A task map ``K(u) = int_0^T F(t, y(t)) dt`` (paper, (7)), with ``F`` in ``R^s``.

    Attributes:
        desired: ``t -> y_d(t)`` written in ``jax.numpy`` (a function or a
            callable ``eqx.Module`` whose array fields can be differentiated).
        weights: the diagonal of ``W(t)``: an array ``(r,)`` (or a scalar), or
            a function ``t -> (r,)``. Entries must be positive.
        control_penalty: ``rho``: adds ``(rho/2) ||u||^2`` (L2 norm of the
            control representation) to K1, which makes tracking well posed.
        rate_penalty: ``rho'``: adds ``(rho'/2) ||u'||^2``, with ``u'`` the
            difference quotient of the control at the grid nodes.
    """

    desired: Callable[[Array], Array]
    weights: Array | float | Callable[[Array], Array] = 1.0
    control_penalty: float | Array = 0.0
    rate_penalty: float | Array = 0.0

    def __check_init__(self):
        self.check()

    def check(self) -> None:
        """The penalties are finite numbers >= 0 (skipped when traced)."""
        for name in ("control_penalty", "rate_penalty"):
            check_nonnegative(name, getattr(self, name))

    def weight(self, t: Float[Array, ""], r: int) -> Float[Array, " r"]:
        w = self.weights(t) if callable(self.weights) else self.weights
        return jnp.broadcast_to(jnp.asarray(w, dtype=jnp.result_type(float)), (r,))

    def residual(self, t, y) -> Float[Array, " r"]:
        return y - self.desired(t)

    is_sum_of_squares: ClassVar[bool] = False
    """Whether ``e_T`` is one scalar ``1/2 ||R||^2 + penalty`` (what least-squares solvers need)."""

    @abc.abstractmethod
    def num_components(self, output_dim: int) -> int:
        """``s``: 1 for K1, ``r`` for K2."""

    @abc.abstractmethod
    def integrand(self, t: Float[Array, ""], y: Float[Array, " r"]) -> Float[Array, " s"]:
        """``F(t, y)`` of (7)."""

    def penalty(self, p: Array, control, grid) -> Float[Array, ""]:
        """The control penalty ``(rho/2)||u||^2 + (rho'/2)||u'||^2`` (0 by default)."""
        value = 0.5 * self.control_penalty * control.inner(p, p, grid)
        nodes = control.stage_values(p, grid)[0]
        rate = jnp.sum(jnp.diff(nodes, axis=0) ** 2) / grid.step
        return value + 0.5 * self.rate_penalty * rate

    def errors(self, ts: Array, weights: Array, ys: Array) -> Float[Array, " s"]:
        """``e_T`` by the quadrature ``sum_k weights_k F(t_k, y_k)``."""
        return jnp.einsum("k,ks->s", weights, jax.vmap(self.integrand)(ts, ys))


class ScalarTaskMap(AbstractTaskMap):
    """K1 (6): ``e_T = 1/2 int (y - y_d)^T W (y - y_d) dt``, one component."""

    is_sum_of_squares: ClassVar[bool] = True

    def num_components(self, output_dim):
        return 1

    def integrand(self, t, y):
        r = self.residual(t, y)
        return 0.5 * jnp.sum(self.weight(t, r.shape[0]) * r**2, keepdims=True)


class VectorTaskMap(AbstractTaskMap):
    """K2: ``e_T,i = 1/2 int w_i (y_i - y_d,i)^2 dt``, one component per output."""

    def check(self) -> None:
        super().check()
        for name in ("control_penalty", "rate_penalty"):
            value = getattr(self, name)
            if is_concrete(value) and float(value) > 0:
                raise ValueError(
                    f"{name} applies to the scalar task map K1 (ScalarTaskMap); a "
                    f"VectorTaskMap would add it to every component. Got {name}={value!r} "
                    "on a VectorTaskMap"
                )

    def num_components(self, output_dim):
        return output_dim

    def integrand(self, t, y):
        r = self.residual(t, y)
        return 0.5 * self.weight(t, r.shape[0]) * r**2
