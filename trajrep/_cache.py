"""Compile once per machine: JAX's persistent compilation cache, switched on by request.

A first call to a solve spends most of its time tracing and compiling; the compiled
program depends only on the problem's shapes, the solver's options and the
machine, so it can be kept on disk and loaded by the next process.
:func:`enable_compilation_cache` switches JAX's persistent compilation cache on
for the current process. It changes process-wide JAX settings, so the library
never calls it by itself; trajrep's applications (the ``trajrep`` command, the
benchmark command, the notebooks) call it at start-up unless told not to.

Why trajrep's programs can be cached at all: JAX does not store a program that
holds a host callback (``jax.debug.print``, ``jax.pure_callback``, equinox's runtime
errors), and neither does it say so unless asked. The solvers keep such callbacks
out of their programs (``solve(..., throw=True)`` and ``solve_batch(..., throw=True)``
check the result after the solve's program, in a small program of its own); a
:class:`~trajrep.ThetaFlow` whose ``gamma`` or ``theta_max`` is an array adds one (diffrax
then checks the traced θ interval at run time): such a program is compiled afresh in each
process.
"""

from __future__ import annotations

import os
import pathlib

import jax

from ._io import probe_directory

ENV_DIR = "TRAJREP_CACHE_DIR"
"""Environment variable: the cache directory (default :func:`default_cache_dir`)."""

ENV_OFF = "TRAJREP_NO_CACHE"
"""Environment variable: set to a non-empty value other than ``0`` to keep the applications
from switching the cache on."""


def default_cache_dir() -> pathlib.Path:
    """``$TRAJREP_CACHE_DIR``, else ``$XDG_CACHE_HOME/trajrep/jax``, else
    ``~/.cache/trajrep/jax``: one directory per user."""
    if os.environ.get(ENV_DIR):
        return pathlib.Path(os.environ[ENV_DIR]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or pathlib.Path.home() / ".cache"
    return pathlib.Path(base).expanduser() / "trajrep" / "jax"


def cache_disabled_by_environment() -> bool:
    """Whether ``$TRAJREP_NO_CACHE`` asks the applications to leave the cache off."""
    return os.environ.get(ENV_OFF, "") not in ("", "0")


class CacheDirectoryError(ValueError):
    """The cache directory is not a writable directory (the message names it, and
    ``$TRAJREP_CACHE_DIR`` when that is where it came from)."""


def _check_directory(directory: pathlib.Path, source: str) -> None:
    """Raise :class:`CacheDirectoryError` unless ``directory`` is (or can be created as) a
    directory that this process can write to: the cache must not fail later, mid-solve."""
    if directory.exists() and not directory.is_dir():
        raise CacheDirectoryError(
            f"{source} must be a directory for the compilation cache; got a file: {directory}"
        )
    try:
        probe_directory(directory)
    except OSError as err:
        reason = err.strerror or type(err).__name__
        raise CacheDirectoryError(
            f"{source} must be a writable directory for the compilation cache; "
            f"cannot write to {directory}: {reason}"
        ) from err


def enable_compilation_cache(path: str | os.PathLike | None = None) -> pathlib.Path:
    """Switch JAX's persistent compilation cache on for this process, in ``path``.

    Every program compiled afterwards (trajrep's or not) is written to ``path`` and
    loaded from there by later processes with the same JAX version, machine and
    options, so a second run skips XLA compilation (tracing still happens). This
    is a process-wide JAX setting: the library never calls it by itself.

    Args:
        path: the cache directory, created if missing; default
            :func:`default_cache_dir` (per user).

    Returns:
        The directory in use.

    Raises:
        CacheDirectoryError: (a ``ValueError``) ``path`` exists and is not a directory, or
            cannot be created or written to; nothing is switched on.
    """
    if path is not None:
        directory, source = pathlib.Path(path).expanduser(), "path"
    else:
        directory = default_cache_dir()
        source = ENV_DIR if os.environ.get(ENV_DIR) else f"the default cache ({ENV_DIR} unset)"
    _check_directory(directory, source)
    jax.config.update("jax_compilation_cache_dir", str(directory))
    # Every program: the small ones add up over a run of many problem shapes.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    # JAX decides once per process whether the cache is in use, at the first compile;
    # start over so that the setting holds even after earlier compilations.
    from jax.experimental.compilation_cache import compilation_cache

    compilation_cache.reset_cache()
    return directory
