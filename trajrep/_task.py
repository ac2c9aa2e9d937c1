"""Task maps: the scalar K1 (6) and the vector K2 of the paper."""

from __future__ import annotations

import abc
from collections.abc import Callable
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._checks import as_real_array, check_nonnegative, is_concrete


def _check_nonnegative_entries(name: str, x) -> None:
    """A scalar or a vector of finite numbers >= 0 (skipped when traced)."""
    a = as_real_array(name, x)
    if a is None:
        return
    if a.ndim > 1 or not np.all(np.isfinite(a)) or not np.all(a >= 0):
        what = "a finite number >= 0" if a.ndim == 0 else "a vector of finite numbers >= 0"
        raise ValueError(f"{name} must be {what}; got {x!r}")


class AbstractTaskMap(eqx.Module):
    """A task map ``K(u) = int_0^T F(t, y(t)) dt`` (paper, (7)), with ``F`` in ``R^s``.

    Attributes:
        desired: ``t -> y_d(t)`` written in ``jax.numpy`` (a function or a
            callable ``eqx.Module`` whose array fields can be differentiated).
        weights: the diagonal of ``W(t)``: an array ``(r,)`` (or a scalar), or
            a function ``t -> (r,)``. Entries must be positive.
        control_penalty: ``rho``: adds ``(rho/2) ||u||^2`` (L2 norm of the
            control representation) to K1, which makes tracking well posed; a
            vector ``(m,)`` weighs each control channel by its own ``rho_j``
            (``1/2 int u^T diag(rho) u dt``).
        rate_penalty: ``rho'``: adds ``(rho'/2) ||u'||^2``, with ``u'`` the
            difference quotient of the control at the grid nodes.
        terminal_weights: the diagonal of ``W_f``, a scalar or ``(r,)``: adds the
            terminal cost ``1/2 (y(T) - y_d(T))^T W_f (y(T) - y_d(T))`` (each
            component's own, for K2). Entries ``>= 0``.
    """

    desired: Callable[[Array], Array]
    weights: Array | float | Callable[[Array], Array] = 1.0
    control_penalty: float | Array = 0.0
    rate_penalty: float | Array = 0.0
    terminal_weights: float | Array = 0.0

    def __check_init__(self):
        self.check()

    def check(self) -> None:
        """The penalties and terminal weights are finite and >= 0 (skipped when traced)."""
        check_nonnegative("rate_penalty", self.rate_penalty)
        for name in ("control_penalty", "terminal_weights"):
            _check_nonnegative_entries(name, getattr(self, name))

    def weight(self, t: Float[Array, ""], r: int) -> Float[Array, " r"]:
        w = self.weights(t) if callable(self.weights) else self.weights
        return jnp.broadcast_to(jnp.asarray(w, dtype=jnp.result_type(float)), (r,))

    def residual(self, t, y) -> Float[Array, " r"]:
        return y - self.desired(t)

    allows_zero_weights: ClassVar[bool] = False
    """Whether entries of ``weights`` may be 0 (a component carried by its terminal cost)."""

    is_sum_of_squares: ClassVar[bool] = False
    """Whether ``e_T`` is one scalar ``1/2 ||R||^2 + penalty`` (what least-squares solvers need)."""

    @abc.abstractmethod
    def num_components(self, output_dim: int) -> int:
        """``s``: 1 for K1, ``r`` for K2."""

    @abc.abstractmethod
    def integrand(self, t: Float[Array, ""], y: Float[Array, " r"]) -> Float[Array, " s"]:
        """``F(t, y)`` of (7)."""

    def terminal_weight(self, r: int) -> Float[Array, " r"]:
        """``diag(W_f)`` as ``(r,)``."""
        w = jnp.asarray(self.terminal_weights, dtype=jnp.result_type(float))
        return jnp.broadcast_to(w, (r,))

    def terminal_integrand(self, t, y) -> Float[Array, " s"]:
        """The terminal cost, shaped like ``F(t, y)``: ``1/2 sum_i W_f,i r_i^2`` (K1) or
        its components (K2)."""
        r = self.residual(t, y)
        return self.fold(0.5 * self.terminal_weight(r.shape[0]) * r**2)

    def penalty(self, p: Array, control, grid) -> Float[Array, ""]:
        """The control penalty ``(rho/2)||u||^2 + (rho'/2)||u'||^2`` (0 by default)."""
        rho = jnp.asarray(self.control_penalty, dtype=p.dtype)
        value = 0.5 * control.inner(p, rho * p, grid)
        nodes = control.stage_values(p, grid)[0]
        rate = jnp.sum(jnp.diff(nodes, axis=0) ** 2) / grid.step
        return value + 0.5 * self.rate_penalty * rate

    @abc.abstractmethod
    def fold(self, terms: Float[Array, " r"]) -> Float[Array, " s"]:
        """The per-output terms of ``F`` as the task map's ``s`` components."""

    def errors(self, ts: Array, weights: Array, ys: Array) -> Float[Array, " s"]:
        """``e_T`` by the quadrature ``sum_k weights_k F(t_k, y_k)``, plus the terminal cost."""
        running = jnp.einsum("k,ks->s", weights, jax.vmap(self.integrand)(ts, ys))
        if is_concrete(self.terminal_weights) and not np.any(np.asarray(self.terminal_weights)):
            return running  # no terminal cost: the program the paper's problems always had
        return running + self.terminal_integrand(ts[-1], ys[-1])


class ScalarTaskMap(AbstractTaskMap):
    """K1 (6): ``e_T = 1/2 int (y - y_d)^T W (y - y_d) dt``, one component."""

    is_sum_of_squares: ClassVar[bool] = True

    def num_components(self, output_dim):
        return 1

    def fold(self, terms):
        return jnp.sum(terms, keepdims=True)

    def integrand(self, t, y):
        r = self.residual(t, y)
        return 0.5 * jnp.sum(self.weight(t, r.shape[0]) * r**2, keepdims=True)


class VectorTaskMap(AbstractTaskMap):
    """K2: ``e_T,i = 1/2 int w_i (y_i - y_d,i)^2 dt``, one component per output."""

    def check(self) -> None:
        super().check()
        for name in ("control_penalty", "rate_penalty"):
            value = getattr(self, name)
            if is_concrete(value) and np.any(np.asarray(value) > 0):
                raise ValueError(
                    f"{name} applies to the scalar task map K1 (ScalarTaskMap); a "
                    f"VectorTaskMap would add it to every component. Got {name}={value!r} "
                    "on a VectorTaskMap"
                )

    def num_components(self, output_dim):
        return output_dim

    def fold(self, terms):
        return terms

    def integrand(self, t, y):
        r = self.residual(t, y)
        return 0.5 * self.weight(t, r.shape[0]) * r**2
