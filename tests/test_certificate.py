"""The accuracy certificate flags grid-exploiting controls and passes smooth ones."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

import trajrep
from trajrep._certificate import certify

jax.config.update("jax_enable_x64", True)


def test_zigzag_control_is_flagged():
    """±100 alternating from sample to sample: RK4's stage averages hide it, the truth doesn't."""
    problem = trajrep.paper.simulation(3, 60).problem
    sign = (-1.0) ** jnp.arange(problem.grid.num_steps + 1)
    p = problem.u0 + 100.0 * sign[:, None]
    cert = certify(problem, p)
    assert not bool(cert.ok)
    assert float(cert.relative_gap) > 0.1
    np.testing.assert_allclose(
        cert.error_solver, trajrep.RK4().tracking_errors(problem, p)[0], rtol=1e-12
    )


def test_smooth_flow_solution_is_certified():
    # The explicit flow's end is smooth and well inside the grid's resolution; the linearly
    # implicit flow runs to the resolution limit (its 1 % bound: tests/test_stiff_flow.py).
    # N = 100: the explicit solve of Simulation 3 that tests/test_batch.py, test_flow.py and
    # test_checks.py compile too (one program, from the run's compilation cache).
    sim = trajrep.paper.simulation(3, 100)
    sol = trajrep.solve(sim.problem, sim.solver(theta_solver=diffrax.Tsit5()))
    cert = jax.jit(lambda p: certify(sim.problem, p))(sol.control)
    assert bool(cert.ok)
    assert float(cert.relative_gap) < 1e-3
    np.testing.assert_allclose(cert.error_solver, sol.tracking_error_final, rtol=1e-10)


def test_certificate_tolerance_is_respected():
    """The same smooth control fails a tolerance below its (tiny, nonzero) RK4 error."""
    problem = trajrep.paper.simulation(2, 50).problem
    cert = certify(problem, problem.u0, gap_rtol=0.0, gap_atol=0.0)
    assert float(cert.relative_gap) > 0
    assert not bool(cert.ok)
    assert bool(certify(problem, problem.u0).ok)


def test_reintegration_matches_one_adaptive_solve_and_holds_no_host_callback():
    # Interval by interval (the certificate) and one adaptive solve over [0, T] that steps to
    # the kinks (DiffraxIntegrator): two routes to the same states, both at rtol 1e-10. The
    # certificate's program holds no host callback, the one thing that keeps a program out
    # of JAX's persistent compilation cache.
    problem = trajrep.paper.simulation(2, 50).problem
    t = problem.grid.ts[:, None]
    p = problem.u0 + 0.3 * jnp.sin(7.0 * t) * jnp.array([1.0, -0.5])
    cert = certify(problem, p)
    one = trajrep.DiffraxIntegrator(solver=diffrax.Tsit5(), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(cert.error_certified, one.tracking_errors(problem, p)[0], rtol=1e-8)
    assert "callback" not in certify.lower(problem, p).as_text()
