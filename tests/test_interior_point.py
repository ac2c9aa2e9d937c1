"""The interior-point solver against independent paths: dense KKT solves, least-squares
multipliers at the solution, the NumPy reference objective, and an infeasible specification."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import trajrep
from benchmarks import planning_problems as reference
from trajrep._riccati import solve_lq_kkt
from trajrep._solver.interior_point import elastic_goal

jax.config.update("jax_enable_x64", True)

N = 12  # small: every property here is independent of N


# --- the Riccati recursion with a state gradient and a terminal equality ------------------


def _random_lq(seed, N=6, n=3, m=2, r=2, ne=2):
    rng = np.random.default_rng(seed)
    # Symmetric and indefinite, small enough that the model stays convex in du.
    C = 0.02 * rng.normal(size=(N + 1, n + 2 * m, n + 2 * m))
    return dict(
        F=np.eye(n) + 0.5 * rng.normal(size=(N, n, n)),
        P=rng.normal(size=(N, n, m)),
        Q=rng.normal(size=(N, n, m)),
        d=rng.normal(size=(N, n)),
        D=rng.normal(size=(N + 1, r, n)),
        c=rng.normal(size=(N + 1, r)),
        H=np.stack([2.0 * np.eye(m) + 0.1 * np.ones((m, m))] * (N + 1)),
        O=0.3 * rng.normal(size=(N, m, m)),
        g=rng.normal(size=(N + 1, m)),
        e0=rng.normal(size=n),
        curvature=C + np.swapaxes(C, 1, 2),
        gq=rng.normal(size=(N + 1, n)),
        terminal=(rng.normal(size=(ne, n)), rng.normal(size=ne)),
    )


def _dense_kkt(a):
    """The LQ problem as one equality-constrained QP over (dq_0..dq_N, du_0..du_N), solved by
    NumPy on its full KKT matrix; returns (dq, du, lam, nu) with the multipliers of
    ``F dq_k + P du_k + Q du_{k+1} + d_k - dq_{k+1} = 0`` and ``E dq_N + h = 0``."""
    N, n, m = a["P"].shape
    nx, nu_ = (N + 1) * n, (N + 1) * m
    iq = lambda k: slice(k * n, (k + 1) * n)  # noqa: E731
    iu = lambda k: slice(nx + k * m, nx + (k + 1) * m)  # noqa: E731
    Hs, g = np.zeros((nx + nu_, nx + nu_)), np.zeros(nx + nu_)
    for k in range(N + 1):
        Hs[iq(k), iq(k)] += a["D"][k].T @ a["D"][k]
        g[iq(k)] += a["D"][k].T @ a["c"][k] + a["gq"][k]
        Hs[iu(k), iu(k)] += a["H"][k]
        g[iu(k)] += a["g"][k]
        idx = np.r_[np.arange(k * n, (k + 1) * n), np.arange(nx + k * m, nx + (k + 1) * m)]
        if k < N:
            idx = np.r_[idx, np.arange(nx + (k + 1) * m, nx + (k + 2) * m)]
        C = a["curvature"][k][: len(idx), : len(idx)]
        Hs[np.ix_(idx, idx)] += C
    for k in range(N):
        Hs[iu(k), iu(k + 1)] += a["O"][k]
        Hs[iu(k + 1), iu(k)] += a["O"][k].T
    rows, rhs = [], []
    e = np.zeros((n, nx + nu_))
    e[:, iq(0)] = np.eye(n)
    rows.append(e), rhs.append(a["e0"])
    for k in range(N):
        e = np.zeros((n, nx + nu_))
        e[:, iq(k)], e[:, iu(k)], e[:, iu(k + 1)] = a["F"][k], a["P"][k], a["Q"][k]
        e[:, iq(k + 1)] = -np.eye(n)
        rows.append(e), rhs.append(-a["d"][k])
    E, h = a["terminal"]
    e = np.zeros((E.shape[0], nx + nu_))
    e[:, iq(N)] = E
    rows.append(e), rhs.append(-h)
    A, b = np.concatenate(rows), np.concatenate(rhs)
    K = np.block([[Hs, A.T], [A, np.zeros((A.shape[0], A.shape[0]))]])
    sol = np.linalg.solve(K, np.r_[-g, b])
    x, y = sol[: nx + nu_], sol[nx + nu_ :]
    lam = y[n : n + N * n].reshape(N, n)
    return x[:nx].reshape(N + 1, n), x[nx:].reshape(N + 1, m), lam, y[n + N * n :]


def test_riccati_with_a_goal_and_a_state_gradient_equals_the_dense_kkt_solve():
    a = _random_lq(0)
    args = {k: jnp.asarray(v) for k, v in a.items() if k not in ("terminal", "gq", "curvature")}
    dq, du, lam, nu = jax.jit(solve_lq_kkt)(
        **args,
        curvature=jnp.asarray(a["curvature"]),
        gq=jnp.asarray(a["gq"]),
        terminal=tuple(jnp.asarray(t) for t in a["terminal"]),
    )
    dq_ref, du_ref, lam_ref, nu_ref = _dense_kkt(a)
    E, h = a["terminal"]
    np.testing.assert_allclose(E @ np.asarray(dq[-1]) + h, 0.0, atol=1e-10)
    np.testing.assert_allclose(dq, dq_ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(du, du_ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(lam, lam_ref, rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(nu, nu_ref, rtol=1e-8, atol=1e-9)


def test_elastic_goal_is_the_eliminated_l1_barrier_penalty():
    mu, rho = 1e-3, 50.0
    for h in (-1.3, -1e-4, 0.0, 2e-5, 0.7):
        value, grad, curv = (float(x) for x in elastic_goal(jnp.asarray(h), mu, rho))
        # Brute-force minimum over n of rho (p + n) - mu (log p + log n), p = n + h.
        lo = max(0.0, -h)
        ns = lo + np.geomspace(1e-12, 10.0, 200001)
        brute = np.min(rho * (2 * ns + h) - mu * (np.log(ns + h) + np.log(ns)))
        assert value == pytest.approx(brute, rel=1e-7, abs=1e-9)
        eps = 1e-7
        up, down = (float(elastic_goal(jnp.asarray(h + s), mu, rho)[0]) for s in (eps, -eps))
        assert grad == pytest.approx((up - down) / (2 * eps), rel=1e-5, abs=1e-6)
        gup, gdown = (float(elastic_goal(jnp.asarray(h + s), mu, rho)[1]) for s in (eps, -eps))
        assert curv == pytest.approx((gup - gdown) / (2 * eps), rel=1e-4)
        assert abs(grad) < rho


# --- the primal-dual Newton direction ------------------------------------------------------


def _small_point(problem, seed=1):
    """A primal-dual point of the three-obstacle problem at N = 5: states off the rollout,
    positive slacks and multipliers."""
    solver = trajrep.InteriorPoint()
    rng = np.random.default_rng(seed)
    U = problem.u0 + 0.3 * jnp.asarray(rng.uniform(size=problem.u0.shape))
    S = solver.integrator.rollout(problem, U)
    S = S.at[1:].add(0.05 * jnp.asarray(rng.normal(size=S[1:].shape)))
    c = solver.inequalities(problem, S, U)
    sigma = jnp.asarray(rng.uniform(0.2, 1.0, size=c.shape))
    z = jnp.asarray(rng.uniform(0.05, 0.3, size=c.shape))
    lam = 0.1 * jnp.asarray(rng.normal(size=S[1:].shape))
    nu = 0.1 * jnp.asarray(rng.normal(size=(3,)))
    return solver, S, U, sigma, z, lam, nu


@pytest.mark.parametrize("hard", [True, False], ids=["equality-goal", "elastic-goal"])
def test_interior_point_direction_equals_a_dense_newton_step(hard):
    problem = trajrep.planning.three_obstacles(5)
    solver, S, U, sigma, z, lam, nu = _small_point(problem)
    mu = 0.05
    cons = problem.constraints
    live = np.ones(sigma.shape, bool)
    live[0] = cons.node_mask(sigma.shape[1])
    nS, nU, nc = S[1:].size, U.size, int(live.sum())

    def unpack(x):
        i = 0
        S_ = S.at[1:].set(x[:nS].reshape(S[1:].shape))
        i += nS
        U_ = x[i : i + nU].reshape(U.shape)
        i += nU
        sig_ = jnp.ones_like(sigma).at[live].set(x[i : i + nc])
        i += nc
        z_ = jnp.zeros_like(z).at[live].set(x[i : i + nc])
        i += nc
        lam_ = x[i : i + lam.size].reshape(lam.shape)
        i += lam.size
        return S_, U_, sig_, z_, lam_, x[i:]

    # With majorise, the elastic goal's model curvature is at least the l1 majoriser's
    # rho / |h| (the direction's documented modification of Newton's method): a quadratic
    # with zero gradient at the point adds exactly that to the reference's Jacobian.
    h0 = solver.goal_residual(problem, S)
    curv_h = elastic_goal(h0, mu, solver.goal_penalty)[2]
    major = solver.goal_penalty / jnp.maximum(jnp.abs(h0), solver.goal_switch)
    extra = jnp.maximum(curv_h, major) - curv_h
    assert float(jnp.max(extra)) > 0.0  # the modification is exercised

    def residual(x):
        S_, U_, sig_, z_, lam_, nu_ = unpack(x)
        h = solver.goal_residual(problem, S_)

        def lagrangian(S2, U2):
            value = solver.objective(problem, S2, U2) + jnp.vdot(
                lam_, solver.defects(problem, S2, U2)
            )
            value = value + jnp.vdot(z_, solver.inequalities(problem, S2, U2))
            h2 = solver.goal_residual(problem, S2)
            if hard:
                return value + jnp.vdot(nu_, h2)
            value = value + 0.5 * jnp.sum(extra * (h2 - h0) ** 2)
            return value + jnp.sum(elastic_goal(h2, mu, solver.goal_penalty)[0])

        gS, gU = jax.grad(lagrangian, argnums=(0, 1))(S_, U_)
        parts = [
            gS[1:].ravel(),
            gU.ravel(),
            (sig_ * z_ - mu)[live],
            (solver.inequalities(problem, S_, U_) + sig_)[live],
            solver.defects(problem, S_, U_).ravel(),
        ]
        if hard:
            parts.append(h)
        return jnp.concatenate(parts)

    x0 = jnp.concatenate(
        [S[1:].ravel(), U.ravel(), sigma[live], z[live], lam.ravel()] + ([nu] if hard else [])
    )
    J = np.asarray(jax.jit(jax.jacfwd(residual))(x0))
    dx = np.linalg.solve(J, -np.asarray(jax.jit(residual)(x0)))
    dS_ref, dU_ref, sig_ref, z_ref, lam_ref, nu_ref = unpack(x0 + dx)
    direction = eqx.filter_jit(solver.direction)
    d = direction(
        problem, S, U, sigma, z, lam, nu, mu, 0.0, exact=True, hard=hard, majorise=not hard
    )
    assert bool(d.exact)
    np.testing.assert_allclose(d.dS, dS_ref - S, atol=1e-9)
    np.testing.assert_allclose(d.dU, dU_ref - U, atol=1e-9)
    np.testing.assert_allclose(np.asarray(d.dsigma)[live], (sig_ref - sigma)[live], atol=1e-9)
    np.testing.assert_allclose(np.asarray(d.dz)[live], (z_ref - z)[live], atol=1e-9)
    np.testing.assert_allclose(d.lam, lam_ref, atol=1e-9)
    if hard:
        np.testing.assert_allclose(d.nu, nu_ref, atol=1e-9)


# --- solutions -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def obstacles():
    problem = trajrep.planning.three_obstacles(N)
    return problem, trajrep.solve(problem, trajrep.InteriorPoint())


def test_solution_satisfies_the_kkt_conditions(obstacles):
    """Multipliers found by least squares on the active set at the returned solution (not
    the solver's own): stationarity, dual feasibility and complementarity to 1e-8."""
    problem, sol = obstacles
    assert sol.status == trajrep.Status.CONVERGED, sol.message
    solver = trajrep.InteriorPoint()
    S, U = sol.states, sol.control
    c = np.asarray(solver.inequalities(problem, S, U))
    live = np.ones(c.shape, bool)
    live[0] = problem.constraints.node_mask(c.shape[1])
    assert np.max(np.where(live, c, -np.inf)) <= 1e-8
    assert np.max(np.abs(solver.defects(problem, S, U))) <= 1e-8  # the rollout's: exactly 0
    assert np.max(np.abs(solver.goal_residual(problem, S))) <= 1e-8
    active = live & (c > -1e-6)
    assert active.sum() > 0  # the obstacles and the speed bound are active

    def flat(x):
        S_ = S.at[1:].set(x[: S[1:].size].reshape(S[1:].shape))
        return S_, x[S[1:].size :].reshape(U.shape)

    x0 = jnp.concatenate([S[1:].ravel(), U.ravel()])

    def derivatives(x):
        return (
            jax.grad(lambda x: solver.objective(problem, *flat(x)))(x),
            jax.jacfwd(lambda x: solver.defects(problem, *flat(x)).ravel())(x),
            jax.jacfwd(lambda x: solver.goal_residual(problem, flat(x)[0]))(x),
            jax.jacfwd(lambda x: solver.inequalities(problem, *flat(x)))(x),
        )

    grad_f, Ad, Ag, Call = (np.asarray(a) for a in jax.jit(derivatives)(x0))
    A = np.concatenate([Ad, Ag])
    C = Call[active]
    M = np.concatenate([A, C]).T
    y, *_ = np.linalg.lstsq(M, -grad_f, rcond=None)
    z = y[A.shape[0] :]
    assert np.max(np.abs(grad_f + M @ y)) <= 1e-8  # stationarity
    assert np.min(z) >= -1e-8  # dual feasibility
    assert np.max(np.abs(z * c[active])) <= 1e-8  # complementarity


def test_bounds_hold_exactly_at_every_sample(obstacles):
    problem, sol = obstacles
    U = np.asarray(sol.controls)
    lo, hi = np.asarray(problem.constraints.u_lower), np.asarray(problem.constraints.u_upper)
    assert np.all(U >= lo) and np.all(U <= hi)
    assert np.any(np.isclose(U, hi, atol=1e-6) | np.isclose(U, lo, atol=1e-6))  # active


def test_objective_is_the_reference_formula(obstacles):
    """trajrep's e_T (running cost, per-channel control weights, terminal cost) equals the
    NumPy formula of benchmarks/planning_problems.py for the same control."""
    problem, sol = obstacles
    ref = reference.three_obstacles(N)
    U = np.asarray(sol.controls)
    X = reference.rollout(ref, U)
    np.testing.assert_allclose(sol.states, X, atol=1e-12)
    assert float(sol.error_final[0]) == pytest.approx(reference.objective(ref, X, U), rel=1e-12)
    viol = reference.violations(ref, X, U)
    assert max(viol.values()) <= 1e-8


def test_an_unreachable_goal_ends_infeasible_never_as_a_result(obstacles):
    problem, _ = obstacles
    # |speed| <= 0.1 for 5 s: the goal 4.2 m away is out of reach.
    slow = eqx.tree_at(
        lambda p: (p.constraints.u_lower, p.constraints.u_upper),
        problem,
        (jnp.array([0.0, -3.0]), jnp.array([0.1, 3.0])),
    )
    sol = trajrep.solve(slow, trajrep.InteriorPoint())
    assert sol.status == trajrep.Status.INFEASIBLE, sol.message
    assert not trajrep.Status(int(sol.status)).successful
    assert np.max(np.abs(np.asarray(sol.states[-1]) - np.array([3.0, 3.0, 0.0]))) > 1.0
    with pytest.raises(Exception, match="infeasible"):
        trajrep.solve(slow, trajrep.InteriorPoint(), throw=True)


def test_a_far_obstacle_of_any_size_changes_nothing(obstacles):
    """An obstacle far from the path (inactive: its rows are large and negative, at any
    radius) leaves the solution as it is: the same status and objective (rows are scaled by
    their gradients, so a radius of 100 weighs as one of 1)."""
    problem, sol = obstacles
    cons = problem.constraints
    objectives = []
    for radius in (1.0, 100.0):
        far = trajrep.Circle(jnp.array([1.5, -(radius + 20.0)]), radius)
        p = eqx.tree_at(lambda p: p.constraints, problem, eqx.tree_at(
            lambda c: c.obstacles, cons, (*cons.obstacles, far)))  # fmt: skip
        s = trajrep.solve(p, trajrep.InteriorPoint())
        assert s.status == trajrep.Status.CONVERGED, (radius, s.message)
        objectives.append(float(s.error_final[0]))
    np.testing.assert_allclose(objectives, float(sol.error_final[0]), rtol=1e-7)


def test_verbose_prints_one_row_per_iteration(capfd):
    problem = trajrep.planning.parallel_park(N)
    sol = trajrep.solve(problem, trajrep.InteriorPoint(verbose=True))
    out = capfd.readouterr().out.splitlines()
    assert out[0].split()[:4] == ["iter", "objective", "inf_pr", "inf_du"]
    rows = [line.split() for line in out[1:]]
    assert [int(r[0]) for r in rows] == list(range(int(sol.num_steps + sol.num_rejected) + 1))
    # The last row's objective is the solution's, and its KKT columns meet the tolerance.
    assert float(rows[-1][1]) == pytest.approx(float(sol.error_final[0]), rel=1e-6)
    assert max(float(rows[-1][2]), float(rows[-1][3])) <= 1e-9
    # A solve without it prints nothing.
    trajrep.solve(problem, trajrep.InteriorPoint())
    assert capfd.readouterr().out == ""


def test_memory_does_not_grow_with_max_steps():
    """The solver's state (the filter among it) has the same size for any budget."""
    problem = trajrep.planning.parallel_park(N)
    p0 = problem.u0

    def size(max_steps):
        solver = trajrep.InteriorPoint(max_steps=max_steps)
        shapes = jax.eval_shape(lambda p: solver.init(problem, p)[0], p0)
        return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(shapes))

    assert size(10**9) == size(10)


def test_an_optimum_short_of_tol_is_converged_at_the_acceptable_level():
    """A tol that rounding cannot reach (1e-16): the solve still ends converged, with the
    reason ``acceptable`` (IPOPT's acceptable level) and the optimum of a solve to 1e-9;
    with an acceptable level that cannot be reached either, it does not succeed (it stalls
    or uses its budget)."""
    problem = trajrep.planning.parallel_park(N)
    ref = trajrep.solve(problem, trajrep.InteriorPoint())
    assert ref.reason_name == "kkt"
    sol = trajrep.solve(problem, trajrep.InteriorPoint(tol=1e-16))
    assert sol.status == trajrep.Status.CONVERGED and sol.reason_name == "acceptable"
    assert float(sol.error_final[0]) == pytest.approx(float(ref.error_final[0]), rel=1e-6)
    # (The default budget: the same compiled program, 1000 iterations of a small problem.)
    sol = trajrep.solve(problem, trajrep.InteriorPoint(tol=1e-16, acceptable_tol=1e-20))
    assert not trajrep.Status(int(sol.status)).successful, sol.message
    assert sol.reason_name in ("budget", "damping"), sol.message


# --- warm starts ----------------------------------------------------------------------------


def test_a_warm_start_after_an_obstacle_moved_converges_to_the_cold_solution(obstacles):
    """The obstacle the path touches moved 2 cm: the solve from the previous primal-dual
    point reaches the cold solve's optimum (1e-8 relative) in fewer iterations, and its
    first point is the previous solution (its shooting states, slacks and multipliers)."""
    problem, sol = obstacles
    assert isinstance(sol.solver_state, trajrep.PrimalDual)
    moved = eqx.tree_at(
        lambda p: p.constraints.obstacles[0].center,
        problem,
        jnp.asarray(problem.constraints.obstacles[0].center) + 0.02,
    )
    cold = trajrep.solve(moved, trajrep.InteriorPoint())
    warm = trajrep.solve(moved, trajrep.InteriorPoint(), warm_start=sol)
    assert cold.status == warm.status == trajrep.Status.CONVERGED, (cold.message, warm.message)
    np.testing.assert_allclose(warm.error_final, cold.error_final, rtol=1e-8)
    iterations = lambda s: int(s.num_steps + s.num_rejected)  # noqa: E731
    assert iterations(warm) < iterations(cold), (iterations(warm), iterations(cold))


def test_a_warm_start_that_does_not_fit_is_a_clear_error(obstacles):
    problem, sol = obstacles
    free = trajrep.paper.simulation(3, num_steps=N).problem
    with pytest.raises(TypeError, match="warm_start is not supported by GaussNewton"):
        trajrep.solve(free, trajrep.GaussNewton(), warm_start=sol)
    with pytest.raises(TypeError, match="warm_start must be a trajrep.Solution"):
        trajrep.solve(problem, trajrep.InteriorPoint(), warm_start=sol.solver_state)
    bare = eqx.tree_at(lambda s: s.solver_state, sol, None, is_leaf=lambda x: x is None)
    with pytest.raises(ValueError, match="warm_start has no solver_state"):
        trajrep.solve(problem, trajrep.InteriorPoint(), warm_start=bare)
    longer = trajrep.planning.three_obstacles(N + 2)
    with pytest.raises(ValueError, match=r"solver_state.states has shape \(13, 3\)"):
        trajrep.solve(longer, trajrep.InteriorPoint(), warm_start=sol)


# --- units ----------------------------------------------------------------------------------


def test_a_problem_in_other_units_is_solved_alike():
    """One unicycle problem through two circles written at a 1 m and at a 1024 m scale
    (lengths, speeds and cost weights scaled together, so the objective is the same number):
    the same status, objective (1e-7 relative) and iterations (within a factor 2; the elastic
    goal's penalty is in the goal's own units), as the interior
    point measures the variables in the problem's own units."""
    from benchmarks import planning_suite as suite

    records = []
    for L in (1.0, 1024.0):
        T = 5.0
        ref = suite._problem(
            f"units_{L}", "unicycle", [0, 0, 0], [L, L, 0], T, 20,
            Q=[1 / L**2, 1 / L**2, 0.1], R=[(T / L) ** 2 * 0.1, 0.1], Qf=0.0,
            u_lower=[-3 * L / T, -2.0], u_upper=[3 * L / T, 2.0],
            obstacles=[(0.3 * L, 0.5 * L, 0.12 * L), (0.7 * L, 0.45 * L, 0.1 * L)],
            u_guess=(0.3 * L / T, 0.0),
        )  # fmt: skip
        sol = trajrep.solve(suite.trajrep_problem(ref), trajrep.InteriorPoint())
        assert sol.status == trajrep.Status.CONVERGED, (L, sol.message)
        records.append((float(sol.error_final[0]), int(sol.num_steps + sol.num_rejected)))
    (f1, k1), (f2, k2) = records
    np.testing.assert_allclose(f2, f1, rtol=1e-7)
    assert max(k1, k2) <= 2 * min(k1, k2), records
