"""A trajectory reproduction / tracking problem (paper, Sec. 2)."""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._control import AbstractControl, SampledControl
from ._grid import TimeGrid
from ._system import ControlAffineSystem
from ._task import AbstractTaskMap


class Problem(eqx.Module):
    """Find ``u`` on ``[0, T]`` so that ``y = k(q)`` follows ``y_d`` (paper, Sec. 2).

    Attributes:
        system: the control-affine system (1).
        task: the task map (K1 or K2) with the desired output and weights.
        q0: the initial state ``q(0)``, shape ``(n,)``.
        u0: parameters of the initial control ``u_0`` of the θ-flow, in the
            representation ``control`` (a callable ``t -> u(t)`` is projected).
        grid: the time grid (horizon ``T`` and ``N`` intervals).
        control: the control representation (default: sampled on the grid).
    """

    system: ControlAffineSystem
    task: AbstractTaskMap
    q0: Float[Array, " n"]
    u0: Float[Array, "P m"]
    grid: TimeGrid
    control: AbstractControl

    def __init__(
        self,
        system: ControlAffineSystem,
        task: AbstractTaskMap,
        q0: Array,
        u0: Array | Callable[[Array], Array],
        horizon: float,
        num_steps: int = 500,
        control: AbstractControl | None = None,
    ):
        from ._validate import check_problem_inputs

        control = SampledControl() if control is None else control
        grid = check_problem_inputs(system, horizon, num_steps, task=task, control=control)
        self.system = system
        self.task = task
        self.grid = grid
        self.control = control
        self.q0 = _as_real_array("q0", q0)
        if callable(u0):
            m = system.control_dim
            out = jax.eval_shape(u0, jax.ShapeDtypeStruct((), jnp.result_type(float)))
            if out.size != m:
                raise ValueError(f"u0(t) must return shape ({m},) (control_dim m); got {out.shape}")
            u0 = control.project(u0, grid, m)
        self.u0 = _as_real_array("u0", u0)
        check_problem_inputs(system, horizon, num_steps, problem=self)

    @property
    def num_components(self) -> int:
        """``s``: the number of components of ``e_T`` (1 for K1, r for K2)."""
        return self.task.num_components(self.system.output_dim)

    def control_values(self, p: Array) -> Array:
        """The control sampled at the grid nodes, ``(N + 1, m)``."""
        return self.control.stage_values(p, self.grid)[0]


def _as_real_array(name: str, x) -> Array:
    try:
        return jnp.asarray(x, dtype=jnp.result_type(float))
    except (TypeError, ValueError) as err:
        raise TypeError(f"{name} must be an array of real numbers; got {x!r}") from err
