"""What trajrep's applications set up for their process, and the library never does.

The ``trajrep`` command, the benchmark command (``python -m benchmarks``) and the
notebooks are applications: they own their process, so they may change
process-wide settings that a library must leave alone. At start-up they call
:func:`setup_application`, which

* enables float64 (``jax_enable_x64``): the paper's errors fall by ten decades;
* raises XLA:CPU's small-loop threshold, unless the user has set ``XLA_FLAGS``
  (any value, empty included, is the user's choice and is kept): a ``while`` loop
  whose body touches more than ~1 KB per iteration then still compiles into one
  function, which makes ``jax.vjp`` through the RK4 scan the fastest exact adjoint
  (``RK4(adjoint="auto")`` picks it when the threshold is raised). It only works
  before JAX starts its backend, so it is the first thing the applications do;
* switches on the persistent compilation cache (:func:`trajrep.enable_compilation_cache`),
  unless ``TRAJREP_NO_CACHE`` is set or the application's ``--no-cache`` flag is given,
  and with it a store of exported programs in its ``exported/`` subdirectory
  (:class:`trajrep._exported.ProgramStore`), which spares a second run the tracing.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib

import jax

from ._cache import cache_disabled_by_environment, enable_compilation_cache
from ._exported import ProgramStore

SMALL_LOOP_THRESHOLD = 1_000_000
"""Bytes per iteration below which XLA:CPU compiles a loop body into one function (the
applications' value; XLA's default is 1024)."""

SMALL_LOOP_FLAG = (
    f"--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold={SMALL_LOOP_THRESHOLD}"
)


@dataclasses.dataclass(frozen=True)
class ApplicationSetup:
    """What :func:`setup_application` did (``--verbose`` prints it)."""

    xla_flags: str | None
    xla_flags_set_here: bool
    cache_dir: pathlib.Path | None
    programs: ProgramStore | None = None

    def describe(self) -> str:
        if self.xla_flags_set_here:
            flags = f"XLA_FLAGS set here ({SMALL_LOOP_FLAG})"
        elif self.xla_flags is None:
            flags = "XLA_FLAGS left unset (the JAX backend had already started)"
        else:
            flags = f"XLA_FLAGS from the environment ({self.xla_flags!r})"
        cache = f"compilation cache {self.cache_dir}" if self.cache_dir else "compilation cache off"
        if self.programs is not None:
            cache += f", exported programs {self.programs.directory}"
        return f"{flags}; {cache}"


def _backend_started() -> bool:
    from jax._src import xla_bridge

    return bool(getattr(xla_bridge, "_backends", {}))


def setup_application(*, cache: bool = True) -> ApplicationSetup:
    """Set up an application's process: float64, XLA:CPU's loop threshold, the cache.

    For scripts and notebooks that own their process, as trajrep's own applications
    do; it changes process-wide settings, so a library must not call it. Call it
    before JAX computes anything: ``XLA_FLAGS`` is read when JAX starts its backend
    (if that has happened, the flags are left alone and the result says so).

    Args:
        cache: ``False`` (an application's ``--no-cache``) leaves the persistent
            compilation cache off; so does a set ``TRAJREP_NO_CACHE``.

    Raises:
        trajrep._cache.CacheDirectoryError: (a ``ValueError``) the cache directory
            (``TRAJREP_CACHE_DIR`` or the default) is a file, or cannot be created or
            written to; the ``trajrep`` command reports it as a usage error (exit status 2).
    """
    jax.config.update("jax_enable_x64", True)
    set_here = False
    if "XLA_FLAGS" not in os.environ and not _backend_started():
        os.environ["XLA_FLAGS"] = SMALL_LOOP_FLAG
        set_here = True
    directory = programs = None
    if cache and not cache_disabled_by_environment():
        directory = enable_compilation_cache()
        if ProgramStore.available():
            programs = ProgramStore(directory / "exported")
    return ApplicationSetup(os.environ.get("XLA_FLAGS"), set_here, directory, programs)
