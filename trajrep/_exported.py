"""An application's second run without tracing: its programs kept as ``jax.export`` artifacts.

Once XLA's compiled code comes from the persistent compilation cache, what a second run of
an application still pays for each solve is Python: tracing the solver and lowering it to
StableHLO, seconds for a θ-flow. ``jax.export`` serialises the lowered program; calling it
back traces only a thin wrapper around it, whose compiled code the persistent cache holds.

A :class:`ProgramStore` keeps one artifact per program in a directory, under a key of all
that the program is built from: the function's name; the source of trajrep and the
versions of the packages it traces through; the JAX settings that change a program
(float64, ``XLA_FLAGS``, the backend and device kind); the arguments' tree structure, their
static (non-array) leaves as text, and the shapes and dtypes of their arrays. That is
equinox's ``filter_jit`` split, so the artifact is the program ``filter_jit`` would trace.
A static leaf without a stable text (an object printed with its address) makes the call
an ordinary traced one, and so does any failure to export, write or load an artifact: the
store only ever saves time.

It is the applications' (the ``trajrep`` command keeps its store beside the compilation
cache and switches both off together); the library never uses it by itself.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import importlib.util
import os
import pathlib
import pickle
import re
import tempfile
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax

SUFFIX = ".jaxexport"
"""File name ending of a stored program (its output structure sits beside it, ``.out``)."""

_PACKAGES = ("jax", "jaxlib", "diffrax", "equinox", "lineax", "optimistix", "optax", "numpy")
_ADDRESS = re.compile(r" at 0x[0-9a-fA-F]+")


def _versions() -> str:
    found = []
    for name in _PACKAGES:
        try:
            found.append(f"{name}=={importlib.metadata.version(name)}")
        except importlib.metadata.PackageNotFoundError:
            found.append(f"{name} missing")
    return ",".join(found)


def _source_digest() -> str:
    """sha256 of trajrep's own source files (a changed or patched install changes it)."""
    root = pathlib.Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        digest.update(str(path.relative_to(root)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def _aval(x) -> str:
    return f"{tuple(x.shape)}:{x.dtype}:{getattr(x, 'weak_type', False)}"


class ProgramStore:
    """A directory of exported programs, and the calls that use them.

    ``store.call(fn, *args, **kwargs)`` returns what ``fn(*args, **kwargs)`` returns,
    computed by the stored program when there is one (exporting and storing it first
    when there is not). ``fn`` must be a module-level function (its closure would not be
    part of the key) whose output is a pytree; array arguments are the program's inputs,
    everything else is part of the key.

    Args:
        directory: where the programs are kept; created on the first store.
    """

    def __init__(self, directory: str | os.PathLike):
        self.directory = pathlib.Path(directory).expanduser()
        self._programs: dict[str, Callable] = {}
        self._environment: str | None = None

    @staticmethod
    def available() -> bool:
        """Whether this JAX can serialise a program (``jax.export`` needs ``flatbuffers``)."""
        return importlib.util.find_spec("flatbuffers") is not None

    def _context(self) -> str:
        if self._environment is None:
            device = jax.devices()[0]
            self._environment = "|".join(
                [
                    _source_digest(),
                    _versions(),
                    f"x64={jax.config.jax_enable_x64}",
                    f"XLA_FLAGS={os.environ.get('XLA_FLAGS')!r}",
                    f"{jax.default_backend()}:{device.device_kind}",
                ]
            )
        return self._environment

    def key(self, fn: Callable, args: tuple, kwargs: dict) -> str | None:
        """The key of ``fn`` at these arguments; ``None`` where it would not be stable."""
        dynamic, static = eqx.partition((args, kwargs), eqx.is_array)
        leaves, treedef = jax.tree_util.tree_flatten(dynamic)
        static_leaves, static_def = jax.tree_util.tree_flatten(static)
        static_text = repr(static_leaves)
        if _ADDRESS.search(static_text) or _ADDRESS.search(str(static_def)):
            return None
        text = "\n".join(
            [
                f"{fn.__module__}.{fn.__qualname__}",
                self._context(),
                str(treedef),
                str(static_def),
                static_text,
                ",".join(_aval(x) for x in leaves),
            ]
        )
        return hashlib.sha256(text.encode()).hexdigest()

    def call(self, fn: Callable, *args: Any, **kwargs: Any) -> Any:
        name = getattr(fn, "__qualname__", "<locals>")
        if getattr(fn, "__closure__", None) or "<locals>" in name or "<lambda>" in name:
            raise TypeError(
                "fn must be a module-level function defined by def (its name is part of the "
                f"stored program's key, a closure's variables are not); got {fn!r}"
            )
        key = self.key(fn, args, kwargs)
        if key is None:
            return fn(*args, **kwargs)
        dynamic, static = eqx.partition((args, kwargs), eqx.is_array)
        leaves, treedef = jax.tree_util.tree_flatten(dynamic)
        program = self._programs.get(key) or self._load(key)
        if program is None:
            program = self._export(key, fn, treedef, static, leaves)
        if program is None:
            return fn(*args, **kwargs)
        self._programs[key] = program
        return program(leaves)

    def _paths(self, key: str) -> tuple[pathlib.Path, pathlib.Path]:
        return self.directory / (key + SUFFIX), self.directory / (key + ".out")

    @staticmethod
    def _program(exported, skeleton, out_static) -> Callable:
        compiled = jax.jit(exported.call)
        out_tree = jax.tree_util.tree_structure(skeleton)

        def program(leaves):
            out = jax.tree_util.tree_unflatten(out_tree, compiled(*leaves))
            return eqx.combine(out, out_static)

        return program

    def _load(self, key: str) -> Callable | None:
        blob_path, out_path = self._paths(key)
        try:
            exported = jax.export.deserialize(bytearray(blob_path.read_bytes()))
            skeleton, out_static = pickle.loads(out_path.read_bytes())
        except Exception:  # missing, partial or from an incompatible version: export anew
            return None
        return self._program(exported, skeleton, out_static)

    def _export(self, key, fn, treedef, static, leaves) -> Callable | None:
        structure = []

        def flat(*arrays):
            args, kwargs = eqx.combine(jax.tree_util.tree_unflatten(treedef, arrays), static)
            out_dynamic, out_static = eqx.partition(fn(*args, **kwargs), eqx.is_array)
            out_leaves, out_tree = jax.tree_util.tree_flatten(out_dynamic)
            # The output's structure is pickled as a skeleton (its leaves 0), not as a
            # treedef: a treedef's node data need not survive pickling (equinox's
            # sentinels do not), a skeleton's is rebuilt by the node types themselves.
            structure.append(
                (jax.tree_util.tree_unflatten(out_tree, [0] * len(out_leaves)), out_static)
            )
            return out_leaves

        try:
            exported = jax.export.export(jax.jit(flat))(*leaves)
            blob = exported.serialize()
            out = pickle.dumps(structure[0])
        except Exception:  # e.g. a host callback in the program: not exportable
            return None
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            for path, data in zip(self._paths(key), (blob, out), strict=True):
                fd, tmp = tempfile.mkstemp(dir=self.directory, prefix=".tmp-")
                with os.fdopen(fd, "wb") as f:
                    f.write(data)
                os.replace(tmp, path)
        except OSError:
            pass  # a read-only cache: this process still uses the program
        return self._program(exported, *structure[0])
