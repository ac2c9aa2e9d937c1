"""Small linear-algebra pieces shared by the solvers and the implicit gradients."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array


def vdot(a: Array, b: Array) -> Array:
    """``sum(a * b)`` over arrays of any (equal) shape."""
    return jnp.sum(a * b)


def conjugate_gradient(matvec, b, precond, rtol: float, max_iter: int):
    """Preconditioned CG for ``A x = b`` (``A`` symmetric positive semi-definite), ``x0 = 0``.

    Stops when ``r^T P r <= rtol^2 b^T P b`` (the residual in the norm of the
    preconditioner ``P``), after ``max_iter`` iterations, or on non-positive
    curvature. Returns ``(x, iterations)``.
    """
    z = precond(b)
    rz = vdot(b, z)
    tol2 = rtol**2 * rz

    def cond(c):
        _, _, _, rz, k, ok = c
        return (k < max_iter) & (rz > tol2) & ok

    def body(c):
        x, r, d, rz, k, _ = c
        Ad = matvec(d)
        curv = vdot(d, Ad)
        ok = curv > 0
        a = jnp.where(ok, rz / jnp.where(ok, curv, 1.0), 0.0)
        x = x + a * d
        r = r - a * Ad
        z = precond(r)
        rz_new = vdot(r, z)
        d = z + (rz_new / rz) * d
        return x, r, d, rz_new, k + 1, ok

    init = (jnp.zeros_like(b), b, z, rz, jnp.asarray(0, jnp.int32), jnp.asarray(True))
    x, *_, k, _ = jax.lax.while_loop(cond, body, init)
    return x, k
