"""Wall-clock timing: compile apart, then median and spread over repeats."""

from __future__ import annotations

import time
from collections.abc import Callable

import jax
import numpy as np


def _stats(samples: list[float]) -> dict:
    q1, med, q3 = np.percentile(samples, [25, 50, 75])
    return {"median_s": float(med), "iqr_s": float(q3 - q1), "repeats": len(samples)}


def loops_hoisted(compiled_text: str) -> list[int]:
    """``[loops compiled into one function, all while loops]`` of a compiled XLA:CPU program.

    XLA:CPU outlines a ``while`` loop whose body touches < ~1 KB per iteration
    into a call tagged ``xla_cpu_small_call`` and compiles it as one function;
    the others run op by op (see ``benchmarks/xla_loops.py``).
    """
    return [compiled_text.count('xla_cpu_small_call="true"'), compiled_text.count(" while(")]


def _hoisted(compiled) -> list[int] | None:
    try:
        return loops_hoisted(compiled.as_text())
    except Exception:  # as_text is not available on every backend
        return None


def time_jax(fn: Callable, *args, repeats: int = 15, min_sample_s: float = 0.02) -> dict:
    """Time ``jax.jit(fn)(*args)``: compile time, then the median over repeats.

    Tracing, lowering and compilation are timed apart (``compile_s``). After two
    warm-up calls each sample runs the compiled function ``inner`` times in a
    row and records the mean, so that sub-millisecond calls are not lost in
    timer noise; every call is waited for with ``jax.block_until_ready``. The
    result also has ``loops_hoisted`` (:func:`loops_hoisted`).
    """
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    hoisted = _hoisted(compiled)
    for _ in range(2):
        jax.block_until_ready(compiled(*args))
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    once = max(time.perf_counter() - t0, 1e-7)
    inner = max(1, int(min_sample_s / once))
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            out = compiled(*args)
        jax.block_until_ready(out)
        samples.append((time.perf_counter() - t0) / inner)
    return {**_stats(samples), "compile_s": compile_s, "inner": inner, "loops_hoisted": hoisted}


def time_interleaved(
    jax_fn: Callable, jax_args: tuple, py_fn: Callable, py_args: tuple, repeats: int = 15
) -> dict:
    """Time a jitted function and a plain Python call in alternation.

    Each repeat times one Python call and one block of compiled calls (as in
    :func:`time_jax`, >= 20 ms), back to back, so both see the same state of a
    shared machine; ``ratio`` is the median over repeats of the paired ratios
    python / jax, robust to drift that would bias a ratio of separate runs.
    ``jax`` also has ``loops_hoisted``.
    """
    compiled = jax.jit(jax_fn).lower(*jax_args).compile()
    hoisted = _hoisted(compiled)
    for _ in range(2):
        jax.block_until_ready(compiled(*jax_args))
    py_fn(*py_args)
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(*jax_args))
    inner = max(1, int(0.02 / max(time.perf_counter() - t0, 1e-7)))
    jax_s, py_s = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        py_fn(*py_args)
        py_s.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        for _ in range(inner):
            out = compiled(*jax_args)
        jax.block_until_ready(out)
        jax_s.append((time.perf_counter() - t0) / inner)
    ratios = np.asarray(py_s) / np.asarray(jax_s)
    jax_stats = {**_stats(jax_s), "loops_hoisted": hoisted}
    return {"jax": jax_stats, "python": _stats(py_s), "ratio": _stats(list(ratios))}
