"""Root pytest configuration: the notebooks run at a small size under the test suite, every
process of a test run shares one XLA configuration and one compilation cache, and the longest
files start first."""

import gc
import os
import subprocess
import sys
import tempfile

# nbmake starts kernels that inherit this environment; humans get the notebooks' default.
os.environ.setdefault("TRAJREP_NB_SAMPLES", "100")

# A test run is mostly compilation, so it compiles for compile time: XLA:CPU's legacy
# (non-MLIR) fusion emitters, XLA's backend (LLVM) at optimisation level 0, and no
# loop-invariant code motion among XLA's HLO passes. Level 0 takes 20-35 % off each of
# trajrep's compiles; code motion is the costliest single HLO pass on programs with many while
# loops (a gradient through the θ-flow's checkpointed loop: 10-30 % of its compile) and only
# moves work out of loop bodies. The programs run a few times slower, which a test run hardly
# notices, and round differently in the last digits, which every test's tolerance allows
# except where a test compares two programs to the rounding level and compiles both at XLA's
# default level itself (tests/test_grad.py). The library and the applications leave XLA's
# defaults alone, and tests/test_app.py runs the applications with their own settings; this
# is the test run's choice, as a set XLA_FLAGS (any value, empty included) is the user's.
TEST_XLA_FLAGS = (
    "--xla_cpu_use_fusion_emitters=false --xla_backend_optimization_level=0"
    " --xla_disable_hlo_passes=while-loop-invariant-code-motion"
)


# Tracing allocates millions of short-lived Python objects, and at Python's default threshold
# (a collection every 700 net allocations) the garbage collector takes about a tenth of the
# tracing and lowering of a θ-flow program; the test processes (this one and the xdist workers)
# collect far less often, with the objects of the imports frozen out of the collections
# (tests/conftest.py). Their peak memory is unchanged (about 3.1-3.4 GB, either way).
gc.set_threshold(50_000, 20, 100)


# XLA parses XLA_FLAGS when a CPU client starts. jaxlib's own client starts in a fifth of the
# time of `import jax; jax.devices()` (which it falls back to if jaxlib's names change).
_PROBE = """
try:
    from jaxlib import _jax
    _jax.get_tfrt_cpu_client()
except (ImportError, AttributeError, TypeError):
    import jax
    jax.devices()
"""


def _xla_accepts(flags: str) -> bool:
    # XLA aborts the process on a flag it does not know (a newer jaxlib may drop this one).
    probe = [sys.executable, "-c", _PROBE]
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
    return subprocess.run(probe, env=env, capture_output=True).returncode == 0


# One XLA configuration for every process of the run (the xdist workers, the CLI runs and the
# notebook kernels inherit it), so that a program one of them compiled is found in the shared
# cache by the others. tests/test_app.py checks the applications' own XLA setup in processes
# of its own.
if "XLA_FLAGS" not in os.environ:
    os.environ["XLA_FLAGS"] = TEST_XLA_FLAGS if _xla_accepts(TEST_XLA_FLAGS) else ""


def pytest_configure(config):
    # One fresh cache directory for the run (set before the xdist workers start, which
    # inherit it), not the user's cache.
    if "TRAJREP_CACHE_DIR" not in os.environ and not hasattr(config, "workerinput"):
        os.environ["TRAJREP_CACHE_DIR"] = tempfile.mkdtemp(prefix="trajrep-test-cache-")


# Seconds each file takes on a 2-core machine (a run's --durations, rounded), for the order
# the xdist workers take the files in (--dist loadfile, --no-loadscope-reorder): the longest
# first, so that both workers finish together, not one of them with a long file at the end.
# Files not listed (new ones) count as UNLISTED_S. Only the order depends on these numbers.
FILE_SECONDS = {
    "tests/test_grad.py": 130,
    "tests/test_docs.py": 60,
    "tests/test_integrate.py": 50,
    "tests/test_cli.py": 55,
    "tests/test_statuses.py": 50,
    "tests/test_stiff_flow.py": 45,
    "tests/test_batch.py": 35,
    "notebooks/05_methods.ipynb": 35,
    "tests/test_methods.py": 30,
    "tests/test_app.py": 25,
    "tests/test_interior_point.py": 40,
    "notebooks/04_codesign.ipynb": 25,
    "tests/test_flow.py": 20,
    "notebooks/06_constraints.ipynb": 20,
    "tests/test_baseline.py": 15,
    "notebooks/01_paper_simulations.ipynb": 15,
    "tests/test_system_speed.py": 15,
    "tests/test_protocol.py": 15,
    "tests/test_validation.py": 15,
    "notebooks/03_computation_classes.ipynb": 15,
    "tests/test_properties.py": 10,
    "tests/test_plan_cli.py": 10,
    "notebooks/02_custom_system.ipynb": 10,
    "tests/test_checks.py": 10,
    "tests/test_float32.py": 5,
    "tests/test_riccati.py": 5,
    "tests/test_io.py": 5,
    "tests/test_history.py": 2,
    "tests/test_certificate.py": 5,
    "tests/test_plot.py": 4,
    "tests/test_ecsa.py": 4,
    "tests/test_planning_problems.py": 4,
    "tests/test_constraints.py": 2,
    "tests/test_jacobian.py": 1,
}
UNLISTED_S = 15


def pytest_collection_modifyitems(session, config, items):
    # A stable sort: the tests of a file keep their order.
    def seconds(item):
        return FILE_SECONDS.get(item.nodeid.split("::")[0], UNLISTED_S)

    items.sort(key=lambda item: -seconds(item))
