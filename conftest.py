"""Root pytest configuration: the notebooks run at a small size under the test suite, every
process of a test run shares one compilation cache, and the longest files start first."""

import os
import tempfile

# nbmake starts kernels that inherit this environment; humans get the notebooks' default.
os.environ.setdefault("TRAJREP_NB_SAMPLES", "100")
# One XLA configuration for every process of the run: the CLI runs and the notebook kernels
# (applications) keep XLA's default flags like the test processes, so that a program one of
# them compiled is found in the shared cache by the others. tests/test_app.py checks the
# applications' own XLA setup in processes of its own.
os.environ.setdefault("XLA_FLAGS", "")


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
    "tests/test_grad.py": 120,
    "tests/test_cli.py": 110,
    "tests/test_stiff_flow.py": 85,
    "tests/test_interior_point.py": 80,
    "tests/test_integrate.py": 80,
    "notebooks/05_methods.ipynb": 60,
    "tests/test_batch.py": 55,
    "tests/test_methods.py": 55,
    "tests/test_flow.py": 45,
    "tests/test_system_speed.py": 35,
    "tests/test_properties.py": 35,
    "notebooks/04_codesign.ipynb": 35,
    "tests/test_protocol.py": 32,
    "tests/test_validation.py": 32,
    "tests/test_baseline.py": 27,
    "tests/test_app.py": 25,
    "tests/test_checks.py": 20,
    "notebooks/06_constraints.ipynb": 16,
    "tests/test_plan_cli.py": 15,
    "notebooks/01_paper_simulations.ipynb": 14,
    "notebooks/02_custom_system.ipynb": 12,
    "tests/test_ecsa.py": 11,
    "tests/test_riccati.py": 11,
    "notebooks/03_computation_classes.ipynb": 11,
    "tests/test_io.py": 10,
    "tests/test_float32.py": 9,
    "tests/test_plot.py": 8,
    "tests/test_planning_problems.py": 7,
    "tests/test_certificate.py": 5,
    "tests/test_constraints.py": 5,
    "tests/test_jacobian.py": 2,
}
UNLISTED_S = 30


def pytest_collection_modifyitems(session, config, items):
    # A stable sort: the tests of a file keep their order.
    def seconds(item):
        return FILE_SECONDS.get(item.nodeid.split("::")[0], UNLISTED_S)

    items.sort(key=lambda item: -seconds(item))
