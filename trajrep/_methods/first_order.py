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
from jaxtyping import Array

from .._base import AbstractSolver
from .._integrate import RK4, AbstractIntegrator
from .._problem import Problem
from .._solution import Solution, Status
from ._loop import RUNNING as _RUNNING
from ._loop import loop_solution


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


class OptaxMinimiser(AbstractSolver):
    """Minimise ``e_T`` (penalty included) with an optax optimiser in the L2 geometry.

    L-BFGS (``optax.lbfgs()``, with its zoom line search) is used as optax
    intends: the value and gradient at the accepted point are taken from the
    line search's state (``optax.value_and_grad_from_state``), and the line
    search receives the objective as ``value_fn``. Any other optimiser (e.g.
    ``optax.adam(1e-2)``) gets ``value_fn`` only if it asks for extra args.

    Attributes:
        optimizer: the optax ``GradientTransformation``; default ``optax.lbfgs()``.
        max_steps: the iteration budget (also the history length - 1).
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

    def _optimizer(self):
        opt = optax.lbfgs() if self.optimizer is None else self.optimizer
        # Plain transformations (Adam, ...) then accept and ignore value/grad/value_fn.
        return optax.with_extra_args_support(opt)

    def run(self, problem: Problem, p0: Array) -> Solution:
        opt = self._optimizer()
        f, root = _objective(problem, self.integrator)
        dtype = p0.dtype
        z0 = p0 * root
        value0, grad0 = jax.value_and_grad(f)(z0)
        gnorm0 = jnp.linalg.norm(grad0)
        uses_state = _has_value_in_state(opt, z0)
        monotone = uses_state
        H = self.max_steps + 1
        hist_t = jnp.full((H,), jnp.inf, dtype).at[0].set(0.0)
        hist_e = jnp.full((H, 1), jnp.inf, dtype).at[0, 0].set(value0)
        status0 = jnp.where(jnp.isfinite(value0), _RUNNING, Status.DIVERGED).astype(jnp.int32)

        def value_and_grad(z, state):
            if uses_state:
                return optax.value_and_grad_from_state(f)(z, state=state)
            return jax.value_and_grad(f)(z)

        def cond(c):
            return c[-1] == _RUNNING

        def body(c):
            z, state, value_prev, k, hist_t, hist_e, _ = c
            value, grad = value_and_grad(z, state)
            updates, state = opt.update(grad, state, z, value=value, grad=grad, value_fn=f)
            z = optax.apply_updates(z, updates)
            k = k + 1
            # The new value: from the line search's state when it has one (no extra rollout).
            value_new = optax.tree.get(state, "value") if uses_state else f(z)
            hist_t = hist_t.at[k].set(k.astype(dtype))
            hist_e = hist_e.at[k, 0].set(value_new)
            gnorm = jnp.linalg.norm(grad)
            stalled = monotone & (jnp.abs(value - value_new) <= self.ftol * jnp.abs(value))
            converged = (gnorm <= self.gtol * gnorm0) | stalled
            bad = ~jnp.isfinite(value_new) | (value_new > self.divergence * value0)
            status = jnp.where(
                bad,
                Status.DIVERGED,
                jnp.where(
                    converged,
                    Status.CONVERGED,
                    jnp.where(k >= self.max_steps, Status.MAX_STEPS, _RUNNING),
                ),
            ).astype(jnp.int32)
            return z, state, value_new, k, hist_t, hist_e, status

        init = (z0, opt.init(z0), value0, jnp.asarray(0, jnp.int32), hist_t, hist_e, status0)
        z, state, _, k, hist_t, hist_e, status = jax.lax.while_loop(cond, body, init)
        p = z / root
        # One gradient per iteration plus the line-search trials (not counted separately).
        return loop_solution(
            problem,
            self.integrator,
            p,
            value0=value0,
            iterations=k,
            accepted=k,
            evaluations=k + 2,
            history_iterations=hist_t,
            history_values=hist_e,
            status=status,
        )


def _has_value_in_state(opt, z0) -> bool:
    """Whether the optimiser keeps ``value``/``grad`` in its state (a line search does)."""
    state = jax.eval_shape(opt.init, z0)
    return optax.tree.get(state, "value") is not None and optax.tree.get(state, "grad") is not None
