"""float32 end to end: a paper simulation with x64 disabled.

The test session enables x64 (conftest.py), and JAX fixes the setting at its
first use, so the float32 run happens in a subprocess with
``JAX_ENABLE_X64=0``.

Measured (paper Simulation 2, unicycle on the circle, K2, N = 200, default
``ThetaFlow(gamma=4)``; CPU, jax 0.10.2):

=========  ==========  ==============  ============  =========
precision  status      sum e_T(0)      sum e_T end   θ-steps
=========  ==========  ==============  ============  =========
float32    saturated   20.11           1.0e-4        163
float64    saturated   20.11           5.6e-5        191
=========  ==========  ==============  ============  =========

So float32 lowers the error by about 2e5 (float64: 3.6e5) before the stop
rules end the flow; on Simulation 1 (tracking) float32 saturates at
e* = 0.021 against 0.0138 in float64, on Simulation 3 at 0.908 against 0.911.
The test asserts the weaker, robust claim: every floating array is float32,
nothing is non-finite, and the error falls by at least 1e2.
"""

import json
import os
import subprocess
import sys
import textwrap

import pytest

SCRIPT = textwrap.dedent(
    """
    import json
    import jax
    import numpy as np
    import trajrep

    assert not jax.config.jax_enable_x64
    sim = trajrep.paper.simulation(2, num_steps=200)
    sol = trajrep.solve(sim.problem, sim.solver())
    leaves = jax.tree.leaves(sol)
    print(json.dumps({
        "status": sol.status_name,
        "e0": float(np.sum(sol.error_initial)),
        "e1": float(np.sum(sol.error_final)),
        "steps": int(sol.num_steps),
        "dtypes": sorted({str(np.asarray(x).dtype) for x in leaves}),
        "finite": bool(all(np.all(np.isfinite(np.asarray(x))) for x in
                           (sol.control, sol.states, sol.outputs, sol.error_final))),
        "problem_dtype": str(sim.problem.u0.dtype),
    }))
    """
)


@pytest.fixture(scope="module")
def result():
    env = dict(os.environ, JAX_ENABLE_X64="0")
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_float32_dtypes(result):
    assert result["problem_dtype"] == "float32"
    assert result["dtypes"] == ["float32", "int32"]


def test_float32_error_falls(result):
    assert result["finite"]
    assert result["status"] in ("converged", "saturated", "stalled", "theta_max"), result
    assert result["e1"] <= 1e-2 * result["e0"], result
    assert result["steps"] > 10
