from typing import ClassVar

import jax.numpy as jnp
from jaxtyping import Array, Float

from .._system import ControlAffineSystem


class RRbarManipulator(ControlAffineSystem):
    """Planar double pendulum with a passive second joint, no gravity (paper, (20)-(21)).

    The state is ``q = (x1, x2, x1', x2')`` after partial feedback
    linearisation of (20): ``u`` is the angular acceleration of the actuated
    joint [rad/s²] and the output is the end-effector position (21).

    The inertia and Coriolis terms are written exactly as the paper prints
    them; note that only ``M21``, ``M22``, ``N21`` and ``N22`` enter (21), so
    ``m1`` does not affect the linearised dynamics (it is kept as a parameter
    for completeness and for (20)).

    Attributes:
        l1, l2: link lengths [m] (paper: 0.5, 0.5).
        m1, m2: link masses [kg] (paper: 1, 0.5).
    """

    l1: Float[Array, ""] | float = 0.5
    l2: Float[Array, ""] | float = 0.5
    m1: Float[Array, ""] | float = 1.0
    m2: Float[Array, ""] | float = 0.5

    state_dim: ClassVar[int] = 4
    control_dim: ClassVar[int] = 1

    def inertia(self, q):
        """The inertia matrix ``M(x)`` of (20)."""
        l1, l2, m2 = self.l1, self.l2, self.m2
        a = m2 * l1 * l2 * jnp.cos(q[1]) + m2 * l1**2
        m12 = l1 * l2 * m2 * jnp.cos(q[1]) / 2 + l2**2 * m2 / 3
        m11 = a + m2 * (l1**2 + l2**2) / 3
        m22 = l2**2 * m2 / 3 * jnp.ones_like(m12)
        return jnp.array([[m11, m12], [m12, m22]])

    def coriolis(self, q):
        """The Coriolis/centrifugal matrix ``N(x, x')`` of (20)."""
        l1, l2, m2 = self.l1, self.l2, self.m2
        k = m2 * l1 * l2 * jnp.sin(q[1]) / 2
        return jnp.array([[-k * q[3], -k * (q[2] + q[3])], [k * q[2], jnp.zeros_like(k)]])

    def _passive_row(self, q):
        # Only row 2 of M and N enters (21); scalar expressions (rather than
        # slicing the full matrices) let XLA fuse the whole RK4 step on CPU.
        l1, l2, m2 = self.l1, self.l2, self.m2
        m21 = l1 * l2 * m2 * jnp.cos(q[1]) / 2 + l2**2 * m2 / 3
        m22 = l2**2 * m2 / 3
        n21 = m2 * l1 * l2 * jnp.sin(q[1]) / 2 * q[2]
        return m21, m22, n21

    def drift(self, q):
        _, m22, n21 = self._passive_row(q)  # N22 = 0
        return jnp.stack([q[2], q[3], jnp.zeros_like(q[2]), -(n21 * q[2]) / m22])

    def control_matrix(self, q):
        m21, m22, _ = self._passive_row(q)
        zero = jnp.zeros_like(m21)
        return jnp.stack([zero, zero, zero + 1.0, -m21 / m22])[:, None]

    def vector_field(self, q, u):
        # Same f + G u as the base class, as one expression: XLA then fuses each RK4
        # stage into one kernel, which is what the rollout's speed on CPU depends on.
        m21, m22, n21 = self._passive_row(q)
        return jnp.stack([q[2], q[3], u[0], -(n21 * q[2] + m21 * u[0]) / m22])

    def output(self, q):
        l1, l2 = self.l1, self.l2
        return jnp.stack(
            [
                l1 * jnp.cos(q[0]) + l2 * jnp.cos(q[0] + q[1]),
                l1 * jnp.sin(q[0]) + l2 * jnp.sin(q[0] + q[1]),
            ]
        )
