"""The iteration histories of the iterative methods: sized by HISTORY_LENGTH at most, not by
max_steps, keeping the start, the first accepted steps and the last."""

import jax
import numpy as np
import pytest

import trajrep
from trajrep._solver import _iterate

jax.config.update("jax_enable_x64", True)


@pytest.fixture(scope="module")
def sim():
    return trajrep.paper.simulation(1, num_steps=20)


def test_a_huge_max_steps_allocates_a_bounded_history(sim):
    # Shapes only (nothing is allocated): max_steps + 1 = 10**9 + 1 entries would be 16 GB.
    out = jax.eval_shape(
        lambda: trajrep.solve(sim.problem, trajrep.LevenbergMarquardt(max_steps=10**9))
    )
    assert _iterate.HISTORY_LENGTH == 4096
    assert out.progress.shape == (4096,) and out.error_history.shape == (4096, 1)
    assert _iterate.history_length(10) == 11 and _iterate.history_length(10**9) == 4096


def test_past_the_end_the_last_entry_keeps_the_last_step(sim, monkeypatch):
    # A history of 8 entries for 13 accepted steps: the start, steps 1-6, and step 13.
    monkeypatch.setattr(_iterate, "HISTORY_LENGTH", 8)
    sol = trajrep.solve(sim.problem, trajrep.LevenbergMarquardt(max_steps=13))
    assert sol.status_name == "max_steps" and int(sol.num_steps) == 13
    assert int(sol.num_rejected) == 0  # every iteration accepted: progress is the iteration
    x, e = sol.history()
    assert x.tolist() == [0, 1, 2, 3, 4, 5, 6, 13]
    assert e.shape == (8, 1)
    assert e[0, 0] == pytest.approx(float(sol.error_initial[0]), rel=1e-12)
    assert e[-1, 0] == pytest.approx(float(sol.error_final[0]), rel=1e-12)  # the last step
    assert np.all(np.diff(e[:, 0]) < 0)  # each accepted step lowered the objective
