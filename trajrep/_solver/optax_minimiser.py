"""optax optimisers (L-BFGS, Adam, ...) on the task map, in the L2 control geometry.

The optimiser works on ``z = sqrt(M) p`` (``M`` the diagonal mass matrix of the
control representation), so that the Euclidean inner product of ``z`` is the
L2 inner product of the controls and the Euclidean gradient in ``z`` is the
L2 representer of the derivative, ``sqrt(M) alpha`` with ``alpha = M^{-1}
de_T/dp`` (the paper's ``alpha_1``, (17)). Without the change of variables a
first-order method would see the grid: the gradient in ``p`` scales with the
step ``h``. Values and gradients come from the integrator's exact discrete
adjoint (:meth:`~trajrep.AbstractIntegrator.errors_and_jacobian`), wired into
JAX as a ``custom_vjp`` so that optax's line searches use it too.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import optax
from jaxtyping import Array, Int

from .._checks import INTEGRATOR, check_instance, check_int, check_nonnegative, check_number
from .._integrate import RK4, AbstractIntegrator
from .._problem import Problem
from .._solution import RUNNING, StopReason
from ._iterate import AbstractIterativeSolver, Report


def _objective(problem: Problem, integrator: AbstractIntegrator):
    """``z -> sum(e_T)(z / sqrt(M))`` with the integrator's adjoint as its gradient."""
    root = jnp.sqrt(problem.control.mass_diagonal(problem.grid))[:, None]

    def value_and_grad(z):
        e, J, _ = integrator.errors_and_jacobian(problem, z / root)
        return jnp.sum(e), jnp.sum(J, axis=0) / root

    @jax.custom_vjp
    def f(z):
        return jnp.sum(integrator.errors(problem, z / root)[0])

    def f_fwd(z):
        value, grad = value_and_grad(z)
        return value, grad

    def f_bwd(grad, cotangent):
        return (cotangent * grad,)

    f.defvjp(f_fwd, f_bwd)
    return f, root


class _OptaxState(eqx.Module):
    z: Array  # the iterate sqrt(M) p (kept, so that p is never converted back and forth)
    opt_state: optax.OptState
    value: Array  # the objective at the current control
    value0: Array
    gnorm0: Array
    reason: Int[Array, ""]


class OptaxMinimiser(AbstractIterativeSolver[_OptaxState]):
    """Minimise ``e_T`` (penalty included) with an optax optimiser in the L2 geometry.

    L-BFGS (``optax.lbfgs()``, with its zoom line search) is used as optax
    intends: the value and gradient at the accepted point are taken from the
    line search's state (``optax.value_and_grad_from_state``), and the line
    search receives the objective as ``value_fn``. Any other optimiser (e.g.
    ``optax.adam(1e-2)``) gets ``value_fn`` only if it asks for extra args.
    The iterate is ``z = sqrt(M) p``; the reported control is ``p``.

    Attributes:
        optimizer: the optax ``GradientTransformation``; default ``optax.lbfgs()``.
        max_steps: the iteration budget (the history keeps up to max_steps + 1 entries,
            at most 4096).
        gtol: converged when the L2 norm of the gradient (the Euclidean norm
            in ``z``, i.e. ``||alpha||``) falls below ``gtol`` times its
            initial value.
        ftol: converged when an iteration lowers the objective by less than
            ``ftol`` times its value (L-BFGS only: a line search never raises
            it, while Adam's objective is not monotone).
        divergence: ``sum(e_T) > divergence * sum(e_T(0))`` counts as diverged.
        integrator: the rollout/adjoint (default :class:`~trajrep.RK4`).
    """

    optimizer: optax.GradientTransformation = eqx.field(static=True, default=None)
    max_steps: int = eqx.field(static=True, default=500)
    gtol: float = 1e-8
    ftol: float = 1e-14
    divergence: float = 1e3
    integrator: AbstractIntegrator = RK4()

    def __check_init__(self):
        if self.optimizer is not None and not isinstance(
            self.optimizer, optax.GradientTransformation
        ):
            raise TypeError(
                "optimizer must be an optax GradientTransformation (e.g. optax.lbfgs()); "
                f"got {type(self.optimizer).__name__}"
            )
        check_int("max_steps", self.max_steps)
        check_nonnegative("gtol", self.gtol)
        check_nonnegative("ftol", self.ftol)
        check_number("divergence", self.divergence, low=1.0, expect="a finite number > 1")
        check_instance("integrator", self.integrator, AbstractIntegrator, INTEGRATOR)

    def _optimizer(self):
        opt = optax.lbfgs() if self.optimizer is None else self.optimizer
        # Plain transformations (Adam, ...) then accept and ignore value/grad/value_fn.
        return optax.with_extra_args_support(opt)

    def init(self, problem, p0):
        f, root = _objective(problem, self.integrator)
        z0 = p0 * root
        value0, grad0 = jax.value_and_grad(f)(z0)
        state = _OptaxState(
            z0, self._optimizer().init(z0), value0, value0, jnp.linalg.norm(grad0),
            jnp.asarray(RUNNING, jnp.int32),
        )  # fmt: skip
        return state, Report(value0, True, 1)

    def step(self, problem, p, state):
        opt = self._optimizer()
        f, root = _objective(problem, self.integrator)
        z = state.z
        uses_state = _has_value_in_state(opt, z)
        if uses_state:
            value, grad = optax.value_and_grad_from_state(f)(z, state=state.opt_state)
        else:
            value, grad = jax.value_and_grad(f)(z)
        updates, opt_state = opt.update(
            grad, state.opt_state, z, value=value, grad=grad, value_fn=f
        )
        z = optax.apply_updates(z, updates)
        # The new value: from the line search's state when it has one (no extra rollout).
        value_new = optax.tree.get(opt_state, "value") if uses_state else f(z)
        gnorm = jnp.linalg.norm(grad)
        monotone = uses_state
        stalled = monotone & (jnp.abs(value - value_new) <= self.ftol * jnp.abs(value))
        reason = jnp.select(
            [
                ~jnp.isfinite(value_new),
                value_new > self.divergence * state.value0,
                gnorm <= self.gtol * state.gnorm0,
                stalled,
            ],
            [StopReason.NONFINITE, StopReason.GROWTH, StopReason.GRADIENT, StopReason.DECREASE],
            default=RUNNING,
        ).astype(jnp.int32)
        state = _OptaxState(z, opt_state, value_new, state.value0, state.gnorm0, reason)
        # One gradient per iteration plus the line-search trials (not counted separately).
        return z / root, state, Report(value_new, True, 1)

    def terminate(self, problem, p, state):
        return state.reason != RUNNING, state.reason

    def postprocess(self, problem, p, state):
        return state.z / _objective(problem, self.integrator)[1]


def _has_value_in_state(opt, z0) -> bool:
    """Whether the optimiser keeps ``value``/``grad`` in its state (a line search does)."""
    state = jax.eval_shape(opt.init, z0)
    return optax.tree.get(state, "value") is not None and optax.tree.get(state, "grad") is not None
