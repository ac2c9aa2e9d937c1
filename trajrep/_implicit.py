"""Gradients of a converged solve by the implicit function theorem.

trajrep offers two ways to differentiate a solve with respect to the
problem's parameters ``φ`` (any floating array leaf of the :class:`Problem`:
system parameters such as the RR̄ link lengths, ``q0``, the parameters of
the desired trajectory, the weights, the control penalty ``ρ``):

* **Through the θ-flow** (``jax.grad`` of :func:`trajrep.solve` with
  ``ThetaFlow(..., theta_max=θ, stop_rules=False)``): the flow map (13) at a
  *fixed* θ is an ordinary differentiable function; diffrax's
  ``RecursiveCheckpointAdjoint`` runs the reverse pass over the outer θ-ODE
  and each step's rollout supplies its own derivative. It applies to any
  flow, converged or not (reproduction, tracking, a flow stopped early), but
  it costs a reverse pass through the whole θ integration, and what it
  differentiates depends on θ and on the path taken.
* **Implicit** (:func:`implicit_solve`, this module): at a converged
  stationary point ``p*`` of the objective ``Φ(p; φ) = sum(e_T)`` (the
  task-map error including its control penalty), the stationarity condition

      G(p*, φ) = ∇_p Φ(p*; φ) = 0

  defines ``p*(φ)``; by the implicit function theorem
  ``dp*/dφ = -H^{-1} ∂G/∂φ`` with ``H = ∂G/∂p = ∇²_p Φ``. The backward pass
  solves ``H λ = p̄`` by conjugate gradients on Hessian-vector products
  (forward-over-reverse through the rollout) and returns
  ``φ̄ = -(∂G/∂φ)^T λ``: about one extra linear solve, independent of the
  method and path that found ``p*``.

Which applies when. The implicit route needs a *converged stationary point*
of a *well-posed* objective: on a tracking problem that means a control
penalty ``ρ > 0`` (``task.control_penalty``), so that ``H`` is positive
definite at the minimum, and a solver that reaches ``∇Φ = 0``
(:class:`~trajrep.LevenbergMarquardt` — the default —,
:class:`~trajrep.GaussNewton`, :class:`~trajrep.OptaxMinimiser`). A
*saturated* θ-flow is not such a point: with ``ρ = 0`` the tracking minimum
is approached with ``||alpha|| -> 0`` along an ill-conditioned valley and the
flow stops where the decay law fails, not where anything is stationary, so
there is no cheap derivative of where it stopped; differentiate that flow at
a fixed θ instead (the first route). The backward pass refuses a solve that
did not converge (an unconverged ``p`` would give a gradient of nothing in
particular): it raises a runtime error that names how the solve ended.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array

from ._integrate import AbstractIntegrator
from ._linalg import conjugate_gradient
from ._problem import Problem, check_initial_control
from ._solution import Solution, Status, StopReason, build_solution
from ._solve import check_entry
from ._solver import AbstractSolver, LevenbergMarquardt


def _objective(problem: Problem, integrator: AbstractIntegrator, p: Array) -> Array:
    """``Φ(p) = sum(e_T)``, control penalty included: what the solvers minimise."""
    return jnp.sum(integrator.errors(problem, p)[0])


def _stationarity(problem: Problem, integrator: AbstractIntegrator, p: Array) -> Array:
    """``G(p, φ) = ∇_p Φ``, by plain reverse mode (twice differentiable)."""
    return jax.grad(lambda p_: _objective(problem, integrator, p_))(p)


@eqx.filter_custom_vjp
def _argmin(problem, solver, p0, rtol, max_iter):
    return solver.run(problem, p0)


@_argmin.def_fwd
def _argmin_fwd(perturbed, problem, solver, p0, rtol, max_iter):
    del perturbed
    sol = solver.run(problem, p0)
    return sol, (sol.control, sol.status, sol.reason)


# One message per stop rule, in StopReason's order (the runtime error's branch index).
_NOT_CONVERGED = tuple(
    f"trajrep.implicit_solve: no gradient: the solve ended {r.status.name.lower()} "
    f"({r.message}), and the implicit gradient needs a converged stationary point; give "
    "the solver a larger max_steps or looser tolerances, or make the objective well posed "
    "(a control penalty rho > 0 on a tracking problem)"
    for r in StopReason
)


@_argmin.def_bwd
def _argmin_bwd(residuals, grad_sol, perturbed, problem, solver, p0, rtol, max_iter):
    del p0
    p_star, status, reason = residuals
    p_bar = grad_sol.control
    if p_bar is None:  # only non-control outputs were differentiated (they carry none)
        return jax.tree_util.tree_map(lambda _: None, perturbed)
    # A solve that did not converge has no stationary point to differentiate: refuse
    # (a runtime error, as the status is only known when the program runs).
    index = jnp.clip(reason, 0, len(_NOT_CONVERGED) - 1)
    p_bar = eqx.branched_error_if(p_bar, status != Status.CONVERGED, index, _NOT_CONVERGED)
    integrator = solver.integrator
    # H v by forward-over-reverse; linearise once so every CG step reuses the primal.
    _, hvp = jax.linearize(lambda p: _stationarity(problem, integrator, p), p_star)
    # Precondition by M^{-1}, the Riesz map of the control's L2 geometry: the Hessian of
    # (ρ/2) pᵀMp is ρM, so M^{-1}H is ρI plus a compact (fast-decaying) part and CG needs
    # few iterations whatever the grid.
    mass = problem.control.mass_diagonal(problem.grid)
    mass = mass.reshape(mass.shape + (1,) * (p_star.ndim - mass.ndim))
    lam, _ = conjugate_gradient(hvp, p_bar, lambda r: r / mass, rtol, max_iter)
    diff, static = eqx.partition(problem, perturbed)
    _, pullback = jax.vjp(lambda d: _stationarity(eqx.combine(d, static), integrator, p_star), diff)
    (g_bar,) = pullback(-lam)
    return g_bar


@eqx.filter_jit
def _implicit_solve(problem, solver, p0, rtol, max_iter):
    sol = _argmin(problem, solver, p0, rtol, max_iter)
    p = sol.control
    # Everything that depends on p* is recomputed from it by ordinary JAX code, so a
    # gradient flows both through p*(φ) (the custom VJP) and through the explicit
    # dependence on φ (e.g. l1, l2 in the output (21), or y_d in the error).
    integrator = solver.integrator
    e, states = integrator.errors(problem, p)
    rest = jax.lax.stop_gradient(sol)
    return build_solution(
        problem,
        p,
        e,
        states,
        progress=rest.progress,
        error_history=rest.error_history,
        error_initial=rest.error_initial,
        progress_final=rest.progress_final,
        status=rest.status,
        reason=rest.reason,
        num_steps=rest.num_steps,
        num_rejected=rest.num_rejected,
        num_evaluations=rest.num_evaluations,
        progress_label=sol.progress_label,
    )


def implicit_solve(
    problem: Problem,
    solver: AbstractSolver | None = None,
    *,
    u0: Array | None = None,
    linear_solver_rtol: float = 1e-10,
    max_cg_iter: int = 200,
) -> Solution:
    """:func:`trajrep.solve`, differentiable by the implicit function theorem.

    The forward pass is the solve. The backward pass treats the result as
    the stationary point ``p*(φ)`` of ``Φ(p; φ) = sum(e_T(p; φ))`` (the task
    map's error with its control penalty ``(ρ/2) pᵀMp``) and returns
    ``φ̄ = -(∂G/∂φ)^T H^{-1} p̄`` with ``G = ∇_p Φ`` and ``H = ∇²_p Φ``; the
    linear solve is conjugate gradients on Hessian-vector products,
    preconditioned by the control's mass matrix ``M``. The fields of the
    :class:`Solution` that depend on ``p*`` (``control``, ``controls``,
    ``states``, ``outputs``, ``desired``, ``error_final``,
    ``tracking_error_final``) are recomputed from ``p*`` by ordinary JAX code,
    so ``jax.grad`` of anything computed from them sees both ``dp*/dφ`` and
    the explicit dependence on ``φ``. The solver's statistics and histories
    carry no gradient.

    Use it when the solve converges (``sol.status == Status.CONVERGED``) to a
    minimum of a well-posed objective: ``ρ > 0`` on a tracking problem, or a
    reproduction problem whose minimum is isolated. The backward pass refuses
    any other status: differentiating a solve that did not converge raises a
    runtime error (``equinox``'s, at the gradient's evaluation) that names how
    the solve ended; the forward pass alone never raises. For a θ-flow — saturated,
    stopped early, or ``ρ = 0`` — differentiate :func:`trajrep.solve` with
    ``ThetaFlow(..., theta_max=θ, stop_rules=False)`` instead: it is exact
    for the flow map at that θ, at the price of a reverse pass through the
    whole θ integration (see the module docstring).

    Args:
        problem: the :class:`Problem`. Differentiate with respect to any of
            its floating array leaves (build it with ``jnp`` arrays, not
            Python floats, for the leaves you differentiate: ``equinox``
            treats Python floats as static).
        solver: a solver that converges to a stationary point of ``Φ``;
            default :class:`~trajrep.LevenbergMarquardt`. Its ``integrator``
            (default :class:`~trajrep.RK4`) defines ``Φ`` in the backward pass.
        u0: initial control parameters, overriding ``problem.u0``. ``p*``
            does not depend on it (its gradient is zero).
        linear_solver_rtol: relative residual, in the ``M^{-1}`` norm, at
            which the CG solve ``H λ = p̄`` stops.
        max_cg_iter: iteration budget of that CG solve (it also stops on
            non-positive curvature, i.e. at a saddle).

    Returns:
        A :class:`Solution`, as from :func:`trajrep.solve`.

    Raises:
        TypeError: a problem with constraints (a constrained optimum is not a
            stationary point of ``Φ``; its gradient is not supported).

    Example:
        >>> def final_tracking_error(l1):
        ...     pr = eqx.tree_at(lambda pr: pr.system.l1, problem, l1)
        ...     return trajrep.implicit_solve(pr).tracking_error_final[0]
        >>> jax.grad(final_tracking_error)(jnp.asarray(0.5))
    """
    solver = LevenbergMarquardt() if solver is None else solver
    check_entry(problem, solver)
    if problem.constraints is not None:
        raise TypeError(
            "trajrep.implicit_solve differentiates an unconstrained stationary point "
            "(grad e_T = 0), and this problem has constraints (problem.constraints): "
            "gradients of a constrained solve are not supported"
        )
    if not linear_solver_rtol > 0:
        raise ValueError(f"linear_solver_rtol must be positive; got {linear_solver_rtol!r}")
    if int(max_cg_iter) < 1:
        raise ValueError(f"max_cg_iter must be at least 1; got {max_cg_iter!r}")
    p0 = problem.u0 if u0 is None else check_initial_control(problem, u0)
    return _implicit_solve(problem, solver, p0, float(linear_solver_rtol), int(max_cg_iter))
