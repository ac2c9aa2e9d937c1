"""Control-affine systems with output, the paper's (1)."""

from __future__ import annotations

import abc
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float


class ControlAffineSystem(eqx.Module):
    """A control-affine system ``q' = f(q) + G(q) u``, ``y = k(q)`` (paper, eq. (1)).

    Subclasses write :meth:`drift`, :meth:`control_matrix` and :meth:`output`
    once in ``jax.numpy`` and set ``state_dim`` (n) and ``control_dim`` (m) as
    plain class attributes. The linearisation ``A, B, C`` of (4) is obtained by
    autodiff, never by hand. Parameters of the system (masses, lengths) are best
    array-valued fields, so that they can be batched with ``jax.vmap`` and
    differentiated: ``eqx.field(converter=jnp.asarray, default=0.5)`` gives an
    array from a Python default.

    Example:
        >>> class Car(trajrep.ControlAffineSystem):
        ...     state_dim = 4  # x, y, heading, steering angle
        ...     control_dim = 2  # speed, steering rate
        ...     wheelbase: jax.Array = eqx.field(converter=jnp.asarray, default=0.5)
        ...
        ...     def drift(self, q):
        ...         return jnp.zeros(4)
        ...
        ...     def control_matrix(self, q):
        ...         return jnp.array([[jnp.cos(q[2]), 0.0], [jnp.sin(q[2]), 0.0],
        ...                           [jnp.tan(q[3]) / self.wheelbase, 0.0], [0.0, 1.0]])
        ...
        ...     def output(self, q):
        ...         return q[:2]
    """

    @abc.abstractmethod
    def drift(self, q: Float[Array, " n"]) -> Float[Array, " n"]:
        """The drift ``f(q)``."""

    @abc.abstractmethod
    def control_matrix(self, q: Float[Array, " n"]) -> Float[Array, "n m"]:
        """The control matrix ``G(q)``."""

    @abc.abstractmethod
    def output(self, q: Float[Array, " n"]) -> Float[Array, " r"]:
        """The output map ``y = k(q)``."""

    @property
    def output_dim(self) -> int:
        """The task-space dimension ``r``, found by shape evaluation."""
        q = jax.ShapeDtypeStruct((self.state_dim,), jnp.float32)
        return jax.eval_shape(self.output, q).shape[0]

    def vector_field(self, q: Float[Array, " n"], u: Float[Array, " m"]) -> Float[Array, " n"]:
        """The right-hand side ``f(q) + G(q) u`` of (1)."""
        # An elementwise product and a sum, not a dot: XLA fuses it with the rest
        # of the RK4 step, which matters on CPU where each unfused op costs ~0.1 µs.
        return self.drift(q) + jnp.sum(self.control_matrix(q) * u, axis=-1)

    def linearise(
        self, q: Float[Array, " n"], u: Float[Array, " m"]
    ) -> tuple[Float[Array, "n n"], Float[Array, "n m"], Float[Array, "r n"]]:
        """``A = d(f + G u)/dq``, ``B = G(q)``, ``C = dk/dq`` (paper, eq. (4))."""
        A = jax.jacfwd(self.vector_field, argnums=0)(q, u)
        return A, self.control_matrix(q), jax.jacfwd(self.output)(q)


class FunctionSystem(ControlAffineSystem):
    """A :class:`ControlAffineSystem` from three ``jax.numpy`` functions.

    Example:
        >>> car = FunctionSystem(
        ...     drift=lambda q: jnp.zeros(3),
        ...     control_matrix=lambda q: jnp.array(
        ...         [[jnp.cos(q[2]), 0.0], [jnp.sin(q[2]), 0.0], [0.0, 1.0]]),
        ...     output=lambda q: q[:2],
        ...     state_dim=3, control_dim=2)
    """

    drift_fn: Callable
    control_matrix_fn: Callable
    output_fn: Callable
    state_dim: int = eqx.field(static=True)
    control_dim: int = eqx.field(static=True)

    def __init__(self, drift, control_matrix, output, state_dim, control_dim):
        self.drift_fn = drift
        self.control_matrix_fn = control_matrix
        self.output_fn = output
        self.state_dim = int(state_dim)
        self.control_dim = int(control_dim)

    def drift(self, q):
        return self.drift_fn(q)

    def control_matrix(self, q):
        return self.control_matrix_fn(q)

    def output(self, q):
        return self.output_fn(q)
