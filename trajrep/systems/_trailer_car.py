from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp

from .._system import ControlAffineSystem


class TrailerCar(ControlAffineSystem):
    """A kinematic car pulling one trailer hitched at the car's rear axle.

    The model of LaValle, *Planning Algorithms* (2006), Sec. 13.1.2.4 ("A car pulling
    trailers", eq. (13.19) for one trailer: ``θ_1' = (s/d_1) sin(θ_0 - θ_1)``, the hitch at
    the rear axle of the car), with the car's yaw rate as the second control (the car a
    unicycle, as :class:`~trajrep.systems.Unicycle`; LaValle's ``θ_0' = (s/L) tan φ`` is the
    yaw rate of a steered car) and written for the trailer's pose:

    ``q = (x, y, θ, β)``: ``(x, y)`` the midpoint of the trailer's axle, ``θ`` the trailer's
    heading, ``β = θ_car - θ`` the hitch angle (so a jack-knife limit ``|β| <= β_max`` is a
    plain state bound); ``u = (v, ω)``: the car's speed at its rear axle (the hitch point;
    ``v < 0`` reverses) and the car's yaw rate. The hitch is at ``(x, y) + d (cos θ, sin θ)``,
    moving at ``v`` along the car's heading ``θ + β``; its component along the trailer
    ``v cos β`` moves the trailer's axle, the transverse ``v sin β`` turns the trailer::

        q' = (v cos β cos θ, v cos β sin θ, (v/d) sin β, ω - (v/d) sin β)

    The output is the whole state, ``y = q``.

    Attributes:
        trailer_length: ``d``, hitch to trailer axle [m] (default 1).
    """

    trailer_length: jax.Array = eqx.field(converter=jnp.asarray, default=1.0)

    state_dim: ClassVar[int] = 4
    control_dim: ClassVar[int] = 2

    def drift(self, q):
        return jnp.zeros_like(q)

    def control_matrix(self, q):
        c, s = jnp.cos(q[3]), jnp.sin(q[3])
        turn = s / self.trailer_length
        zero, one = jnp.zeros_like(c), jnp.ones_like(c)
        return jnp.stack(
            [
                jnp.stack([c * jnp.cos(q[2]), zero]),
                jnp.stack([c * jnp.sin(q[2]), zero]),
                jnp.stack([turn, zero]),
                jnp.stack([-turn, one]),
            ]
        )

    def vector_field(self, q, u):
        # f + G u as one expression, each entry of q and u read once (as Unicycle).
        heading, hitch, speed, yaw_rate = q[2], q[3], u[0], u[1]
        along = speed * jnp.cos(hitch)
        turn = speed * jnp.sin(hitch) / self.trailer_length
        return jnp.stack(
            [along * jnp.cos(heading), along * jnp.sin(heading), turn, yaw_rate - turn]
        )

    def output(self, q):
        return q

    def car_pose(self, q):
        """The car's rear axle (the hitch) and heading, ``(x_car, y_car, θ_car)``."""
        d = self.trailer_length
        return jnp.stack([q[0] + d * jnp.cos(q[2]), q[1] + d * jnp.sin(q[2]), q[2] + q[3]])
