"""The linear-quadratic subproblem of a Gauss-Newton step, solved in O(N) by a Riccati recursion.

Linearising the discrete tracking problem around a control (and, for multiple
shooting, around shooting states) gives the time-varying linear system (3) of
the paper, sampled by the RK4 step:

    dq_{k+1} = F_k dq_k + P_k du_k + Q_k du_{k+1} + d_k,    dq_0 = e_0,

(``du_k`` and ``du_{k+1}`` both enter step k because the control is linear
between samples; ``d_k`` is a defect, zero for single shooting) and the
quadratic model of the objective

    sum_k  1/2 |c_k + D_k dq_k|^2 + g_k . du_k + 1/2 du_k^T H_k du_k
         + sum_k  du_k^T O_k du_{k+1}.

With the augmented state ``x_k = (dq_k, du_k)`` and the input
``v_k = du_{k+1}`` this is a discrete LQ problem with cross terms; the backward
Riccati recursion and a forward sweep solve it exactly in O(N (n + m)^3).
In homogeneous coordinates ``(x, 1)`` the affine terms (defects, gradients)
are matrix entries, so that each backward step is two small matrix products,
an unrolled SPD solve of size m and one more product: a ``lax.scan`` whose
body XLA fuses into a few kernels (small ``dot``s would become one library
call each per step).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array


def _mm(a: Array, b: Array) -> Array:
    """``a @ b`` for small matrices, as a fused broadcast-sum."""
    return jnp.sum(a[:, :, None] * b[None, :, :], axis=1)


def _mv(a: Array, v: Array) -> Array:
    return jnp.sum(a * v[None, :], axis=1)


def spd_solve(H: Array, B: Array) -> Array:
    """``H^{-1} B`` for a small SPD ``H`` (m x m), ``B`` of shape ``(m, ...)``.

    Unrolled Cholesky (m is static and small), so that inside a ``lax.scan``
    it fuses instead of calling LAPACK once per step.
    """
    m = H.shape[0]
    L = [[None] * m for _ in range(m)]
    for j in range(m):
        s = H[j, j] - sum(L[j][i] ** 2 for i in range(j))
        L[j][j] = jnp.sqrt(s)
        for r in range(j + 1, m):
            L[r][j] = (H[r, j] - sum(L[r][i] * L[j][i] for i in range(j))) / L[j][j]
    y = []
    for j in range(m):
        y.append((B[j] - sum(L[j][i] * y[i] for i in range(j))) / L[j][j])
    x = [None] * m
    for j in reversed(range(m)):
        x[j] = (y[j] - sum(L[i][j] * x[i] for i in range(j + 1, m))) / L[j][j]
    return jnp.stack(x)


def solve_lq(
    F: Array,
    P: Array,
    Q: Array,
    d: Array,
    D: Array,
    c: Array,
    H: Array,
    O: Array,
    g: Array,
    e0: Array,
    curvature: Array | None = None,
) -> tuple[Array, Array, Array]:
    """Minimise the LQ model above; return ``(dq, du, lam)``.

    ``dq`` ``(N+1, n)`` and ``du`` ``(N+1, m)`` are the minimiser; ``lam``
    ``(N, n)`` are the multipliers of the dynamics constraints (the gradient
    of the optimal cost-to-go with respect to ``dq_{k+1}``), which a merit
    function for multiple shooting needs.

    Args:
        F: ``(N, n, n)`` state transition of each step.
        P, Q: ``(N, n, m)``: how ``du_k`` and ``du_{k+1}`` enter step k.
        d: ``(N, n)`` defects (zeros for single shooting).
        D: ``(N+1, r, n)`` and c: ``(N+1, r)``: the residual model ``c_k + D_k dq_k``.
        H: ``(N+1, m, m)`` and g: ``(N+1, m)``: curvature and gradient of the
            control terms at each sample (penalty Hessian, LM damping).
        O: ``(N, m, m)``: the coupling ``du_k^T O_k du_{k+1}`` of neighbouring samples.
        e0: ``(n,)`` the fixed ``dq_0``.
        curvature: optional ``(N+1, n+2m, n+2m)`` extra Hessian terms over
            ``(dq_k, du_k, du_{k+1})`` (the second-order terms of an exact
            Newton/SQP step; the ``du_{k+1}`` part of the last one is unused).

    The model must be strictly convex in ``du`` (a positive penalty or damping
    makes it so); otherwise the result is not finite.
    """
    dq, du, lam, _ = solve_lq_kkt(F, P, Q, d, D, c, H, O, g, e0, curvature)
    return dq, du, lam


def solve_lq_kkt(
    F: Array,
    P: Array,
    Q: Array,
    d: Array,
    D: Array,
    c: Array,
    H: Array,
    O: Array,
    g: Array,
    e0: Array,
    curvature: Array | None = None,
    gq: Array | None = None,
    terminal: tuple[Array, Array] | None = None,
) -> tuple[Array, Array, Array, Array]:
    """:func:`solve_lq` with a state gradient and a terminal equality; ``(dq, du, lam, nu)``.

    The model gains the linear term ``sum_k gq_k . dq_k`` (``gq`` ``(N+1, n)``: the
    barrier and multiplier terms of an interior-point step) and, with
    ``terminal = (E, h)`` (``E`` ``(ne, n)``, ``h`` ``(ne,)``), the constraint
    ``E dq_N + h = 0`` (a goal pose). The terminal multiplier ``nu`` ``(ne,)``
    becomes ``ne`` more homogeneous coordinates that every step carries
    unchanged: the cost-to-go stays a quadratic form in ``(x_k, 1, nu)``, so the
    backward sweep is the same recursion with a few more columns, and at
    ``k = 0`` one small saddle-point system of size ``m + ne`` gives ``du_0``
    and ``nu`` together (minimum over ``du_0``, maximum of the dual over ``nu``).
    Still O(N); ``lam`` are the full multipliers of the linearised dynamics, and
    ``nu`` is empty without ``terminal``.
    """
    N, n, m = P.shape
    dtype = F.dtype
    ne = 0 if terminal is None else terminal[0].shape[0]
    z = n + m
    one = z  # index of the homogeneous coordinate
    y = z + 1 + ne  # (x, 1, nu): affine terms and the terminal multiplier as coordinates
    w = y + m
    # Stage costs over (x, 1) with x = (dq, du): [[blockdiag(D^T D, H), (D^T c, g)], [., 0]].
    DtD = jnp.einsum("kri,krj->kij", D, D)
    Dtc = jnp.einsum("kri,kr->ki", D, c)
    if gq is not None:
        Dtc = Dtc + gq
    G = jnp.zeros((N + 1, w, w), dtype)
    G = G.at[:, :n, :n].set(DtD).at[:, n:z, n:z].set(H)
    G = G.at[:, :n, one].set(Dtc).at[:, one, :n].set(Dtc)
    G = G.at[:, n:z, one].set(g).at[:, one, n:z].set(g)
    # ... and the coupling du_k^T O_k v_k with the input v_k = du_{k+1}.
    G = G.at[:N, n:z, y:].set(O).at[:N, y:, n:z].set(jnp.swapaxes(O, 1, 2))
    if curvature is not None:
        idx = jnp.concatenate([jnp.arange(z), jnp.arange(y, w)])
        G = G.at[:, idx[:, None], idx[None, :]].add(curvature)
    if terminal is not None:
        # nu . (E dq_N + h) in the last stage's cost.
        E, h = terminal
        nus = slice(one + 1, y)
        G = G.at[N, nus, :n].set(E).at[N, :n, nus].set(E.T)
        G = G.at[N, nus, one].set(h).at[N, one, nus].set(h)
    # (x_k, 1, nu, v_k) -> (x_{k+1}, 1, nu): dq' = F dq + P du + d + Q v, du' = v.
    Z = jnp.zeros((N, y, w), dtype)
    Z = Z.at[:, :n, :n].set(F).at[:, :n, n:z].set(P).at[:, :n, one].set(d).at[:, :n, y:].set(Q)
    Z = Z.at[:, n:z, y:].set(jnp.eye(m, dtype=dtype))
    Z = Z.at[:, one:y, one:y].set(jnp.eye(1 + ne, dtype=dtype))

    def backward(Pn, x):
        Gk, Zk = x
        # Hessian of the Q-function over (x, 1, nu, v): two fused products per step.
        Hq = Gk + _mm(Zk.T, _mm(Pn, Zk))
        K = -spd_solve(Hq[y:, y:], Hq[y:, :y])  # v = K (x, 1, nu)
        Pk = Hq[:y, :y] + _mm(Hq[:y, y:], K)
        return 0.5 * (Pk + Pk.T), (K, Pn)

    P0, (K, Pnext) = jax.lax.scan(backward, G[-1, :y, :y], (G[:-1], Z), reverse=True)
    if terminal is None:
        du0 = -spd_solve(P0[n:z, n:z], P0[n:z, one] + _mv(P0[n:z, :n], e0))
        nu = jnp.zeros((0,), dtype)
    else:
        # Stationarity of the stage-0 cost-to-go in (du_0, nu): a saddle point.
        free = jnp.concatenate([jnp.arange(n, z), jnp.arange(one + 1, y)])
        A = P0[free[:, None], free[None, :]]
        b = P0[free, one] + _mv(P0[free, :n], e0)
        sol = -jnp.linalg.solve(A, b)
        du0, nu = sol[:m], sol[m:]
    x0 = jnp.concatenate([e0, du0, jnp.ones((1,), dtype), nu])

    def forward(x, yk):
        Zk, Kk = yk
        x_next = _mv(Zk, jnp.concatenate([x, _mv(Kk, x)]))
        return x_next, x_next

    _, xs = jax.lax.scan(forward, x0, (Z, K))
    lam = jnp.einsum("kiz,kz->ki", Pnext[:, :n], xs)
    xs = jnp.concatenate([x0[None], xs], axis=0)
    return xs[:, :n], xs[:, n:z], lam, nu


def linear_response(F: Array, P: Array, Q: Array, du: Array) -> Array:
    """``dq`` of ``dq_{k+1} = F_k dq_k + P_k du_k + Q_k du_{k+1}``, ``dq_0 = 0``.

    The directional derivative of the rollout along ``du`` (a forward sweep,
    the discrete counterpart of the paper's (3)); shape ``(N+1, n)``.
    """
    drive = _bmv(P, du[:-1]) + _bmv(Q, du[1:])

    def forward(x, y):
        Fk, bk = y
        x_next = _mv(Fk, x) + bk
        return x_next, x_next

    x0 = jnp.zeros(F.shape[-1], F.dtype)
    _, xs = jax.lax.scan(forward, x0, (F, drive))
    return jnp.concatenate([x0[None], xs], axis=0)


def _bmv(A: Array, v: Array) -> Array:
    return jnp.einsum("kij,kj->ki", A, v)


class LQFactor(eqx.Module):
    """The quadratic part of the Riccati recursion, reusable for any gradient term ``g``.

    For ``min sum_k 1/2 |D_k dq_k|^2 + 1/2 du_k^T H_k du_k + du_k^T O_k du_{k+1} + g_k . du_k``
    over the linearised step with ``dq_0 = 0``, in the augmented state
    ``x_k = (dq_k, du_k)`` and input ``v_k = du_{k+1}``: ``x_{k+1} = A_k x_k + B_k v_k``,
    optimal input ``v_k = K_k x_k + kff_k``. The matrix sweep (:func:`lq_factor`) does
    not depend on ``g``; each ``g`` then costs one vector sweep each way
    (:func:`lq_solve`). That is what a linearly implicit θ-step needs: several
    right-hand sides against one matrix.

    Attributes:
        Acl: ``(N, z, z)``: the closed-loop transitions ``A_k + B_k K_k``.
        L: ``(N, m, z)``: ``kff_k = -L_k s_{k+1}`` (``s`` the affine cost-to-go term).
        B: ``(N, z, m)``.
        S0uu_inv: ``(m, m)``: the inverse of the cost-to-go's ``du_0`` block.
    """

    Acl: Array
    L: Array
    B: Array
    S0uu_inv: Array


def lq_factor(F: Array, P: Array, Q: Array, D: Array, H: Array, O: Array) -> LQFactor:
    """The backward matrix sweep of the LQ model above (shapes as in :func:`solve_lq`).

    The model must be strictly convex in ``du`` (a positive ``H``, e.g. an LM damping).
    """
    N, n, m = P.shape
    dtype = F.dtype
    z = n + m
    DtD = jnp.einsum("kri,krj->kij", D, D)
    G = jnp.zeros((N + 1, z, z), dtype).at[:, :n, :n].set(DtD).at[:, n:, n:].set(H)
    Ob = jnp.zeros((N, z, m), dtype).at[:, n:, :].set(O)  # x^T Ob v
    A = jnp.zeros((N, z, z), dtype).at[:, :n, :n].set(F).at[:, :n, n:].set(P)
    B = jnp.zeros((N, z, m), dtype).at[:, :n, :].set(Q).at[:, n:, :].set(jnp.eye(m, dtype=dtype))

    def back(S, x):
        Gk, Obk, Ak, Bk = x
        SA, SB = _mm(S, Ak), _mm(S, Bk)
        Hxx = Gk + _mm(Ak.T, SA)
        Hxv = Obk + _mm(Ak.T, SB)
        Hvv = _mm(Bk.T, SB)
        sol = spd_solve(Hvv, jnp.concatenate([Hxv.T, Bk.T], axis=1))  # (m, 2z)
        K, L = -sol[:, :z], sol[:, z:]
        Sk = Hxx + _mm(Hxv, K)
        return 0.5 * (Sk + Sk.T), (Ak + _mm(Bk, K), L)

    S0, (Acl, L) = jax.lax.scan(back, G[-1], (G[:-1], Ob, A, B), reverse=True)
    return LQFactor(Acl, L, B, spd_solve(S0[n:, n:], jnp.eye(m, dtype=dtype)))


def lq_solve(factor: LQFactor, g: Array) -> Array:
    """``du`` ``(N + 1, m)`` minimising the factored model plus ``sum_k g_k . du_k``."""
    N, z, m = factor.B.shape
    n = z - m
    gbar = jnp.concatenate([jnp.zeros((N + 1, n), g.dtype), g], axis=1)

    def back(s, x):
        gk, Aclk, Lk = x
        return gk + _mv(Aclk.T, s), -_mv(Lk, s)

    s0, kff = jax.lax.scan(back, gbar[-1], (gbar[:-1], factor.Acl, factor.L), reverse=True)
    du0 = -_mv(factor.S0uu_inv, s0[n:])
    x0 = jnp.concatenate([jnp.zeros((n,), g.dtype), du0])

    def forward(x, y):
        Aclk, Bk, kk = y
        xn = _mv(Aclk, x) + _mv(Bk, kk)
        return xn, xn[n:]

    _, dus = jax.lax.scan(forward, x0, (factor.Acl, factor.B, kff))
    return jnp.concatenate([du0[None], dus], axis=0)
