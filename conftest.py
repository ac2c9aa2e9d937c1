"""Root pytest configuration: the notebooks run at a small size under the test suite."""

import os

# nbmake starts kernels that inherit this environment; humans get the notebooks' default.
os.environ.setdefault("TRAJREP_NB_SAMPLES", "100")
