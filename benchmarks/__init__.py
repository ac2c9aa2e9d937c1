"""Benchmarks of trajrep against a paper-style SciPy baseline and peer optimisers.

Run ``python -m benchmarks [--quick] [--json FILE] [--plot FILE]`` from the
repository root. Not part of the installed library.
"""
