"""The Jacobian of the task map, its L2 representer ``alpha`` and pseudo-inverses.

For the discrete control ``p`` with mass matrix ``M`` and ``J = de_T/dp``
(one row per component of ``e_T``):

* ``alpha = M^{-1} J^T`` — the paper's ``alpha_1`` (K1, one column) or
  ``alpha_2`` (K2, r columns), eqs. (17)-(18);
* ``Gamma = J M^{-1} J^T`` — the r x r Gram matrix ``int alpha^T alpha dt``;
* the Moore-Penrose right inverse (14)-(16) in the L2 norm,
  ``J# eta = alpha Gamma^{-1} eta``; for K1 this is ``alpha / ||alpha||^2 eta``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._integrate import RK4, AbstractIntegrator
from ._problem import Problem


class Linearisation(eqx.Module):
    """Everything the θ-flow needs at one control ``p``.

    Attributes:
        errors: ``e_T``, shape ``(s,)``.
        jacobian: ``J = de_T/dp``, shape ``(s, *p.shape)``.
        alpha: ``M^{-1} J``, the L2 representers, shape ``(s, *p.shape)``.
        gram: ``Gamma = J M^{-1} J^T``, shape ``(s, s)``.
        states: the state trajectory on the grid, ``(N + 1, n)``.
    """

    errors: Float[Array, " s"]
    jacobian: Array
    alpha: Array
    gram: Float[Array, "s s"]
    states: Array


def linearise(problem: Problem, integrator: AbstractIntegrator, p: Array) -> Linearisation:
    """Roll out ``p`` and form ``e_T``, ``J``, ``alpha`` and ``Gamma``."""
    e, J, states = integrator.errors_and_jacobian(problem, p)
    alpha = jax.vmap(lambda g: problem.control.mass_solve(g, problem.grid))(J)
    gram = jnp.einsum("i...,j...->ij", J, alpha)
    return Linearisation(e, J, alpha, gram, states)


def alpha(problem: Problem, p: Array, integrator: AbstractIntegrator | None = None) -> Array:
    """The paper's ``alpha(t)`` for the control ``p``: ``M^{-1} de_T/dp``, ``(s, *p.shape)``.

    For a sampled control, ``alpha[i, k]`` approximates ``alpha_i(t_k)`` of (17)-(18).
    """
    return linearise(problem, RK4() if integrator is None else integrator, p).alpha


def pseudo_inverse(lin: Linearisation, eta: Array, damping: Array | float = 0.0) -> Array:
    """``J# eta = alpha (Gamma + damping I)^{-1} eta``, the L2 right inverse (14)-(16).

    With ``damping = 0`` it is exact: ``J (J# eta) = eta``. A positive
    ``damping`` (``eps^2``) gives the singularity-robust inverse, finite as
    ``||alpha|| -> 0``.
    """
    s = lin.gram.shape[0]
    if s == 1:  # K1: a division, not an LU factorisation (measurable per θ-step)
        coef = eta / (lin.gram[0] + damping)
    else:
        coef = jnp.linalg.solve(lin.gram + damping * jnp.eye(s, dtype=lin.gram.dtype), eta)
    return jnp.tensordot(coef, lin.alpha, axes=1)


def paper_pseudo_inverse(lin: Linearisation, eta: Array) -> Array:
    """The paper's printed (18), ``alpha_2 eta / ||alpha_2||^2``.

    Kept only to show that it is no right inverse when ``r > 1``: it gives
    ``J v = Gamma eta / tr(Gamma)``, which equals ``eta`` only for ``r = 1``.
    """
    return jnp.tensordot(eta, lin.alpha, axes=1) / jnp.trace(lin.gram)


def apply_jacobian(lin: Linearisation, v: Array) -> Array:
    """``J v``, the directional derivative of ``e_T`` along ``v`` (paper, (9)-(10))."""
    return jnp.einsum("i...,...->i", lin.jacobian, v)
