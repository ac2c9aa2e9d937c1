"""Tests run in float64: accuracy claims are about the algorithm, not round-off. The test
processes are an application of their own: they share the run's compilation cache (the
directory the root conftest.py sets) with each other and with the processes they start."""

import gc
import os

import jax

import trajrep

jax.config.update("jax_enable_x64", True)
# The modules' objects live as long as the process: keep them out of every garbage collection
# (the thresholds are the root conftest.py's).
gc.collect()
gc.freeze()
if os.environ.get("TRAJREP_CACHE_DIR"):
    trajrep.enable_compilation_cache(os.environ["TRAJREP_CACHE_DIR"])
