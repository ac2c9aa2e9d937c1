"""An application's second run without tracing: its programs kept as ``jax.export`` artifacts.

Once XLA's compiled code comes from the persistent compilation cache, what a second run of
an application still pays for each solve is Python: tracing the solver and lowering it to
StableHLO, seconds for a θ-flow. ``jax.export`` serialises the lowered program; calling it
back traces only a thin wrapper around it, whose compiled code the persistent cache holds.

A :class:`ProgramStore` keeps one file per program in a directory, under a key of all that
the program is built from: the function's name; the source of trajrep, the versions of the
packages it traces through and of Python; the JAX settings that change a program (float64,
``XLA_FLAGS``, the backend and device kind); the arguments' tree structure, their static
(non-array) leaves as text, and the shapes and dtypes of their arrays (equinox's
``filter_jit`` split, so the artifact is the program ``filter_jit`` would trace); and the
code of everything else the program can depend on: for the function and for every class in
the arguments that comes from outside trajrep, its packages and the standard library (a
user's system, say), the bytecode and constants of its functions and methods, the values
of the globals and closure variables they name (and so on through the functions those
name), and the digest of their module's source file. Tracing the program to hash its jaxpr
would cover the same ground but cost most of what the store saves.

Nothing in a stored file is executed or unpickled: a file is one JSON manifest line (the
format, the key, the sizes and the sha256 of what follows), the output's structure as JSON
(types named by module and name and taken only from modules already imported), and the
serialised program. A file that fails any check, does not deserialise or fails to run is
deleted with a warning and the program exported anew. Files are written whole under a
temporary name and renamed into place, so a reader never sees a partial one.

A call whose key cannot be made stable (an argument printed with its address, a global
without a stable description) is an ordinary traced one, and so is any failure to export
or write an artifact: the store only ever saves time. What code reaches by routes the key
does not follow (``globals()``, a function's attributes, a file read while tracing) is
beyond it.

It is the applications' (the ``trajrep`` command keeps its store beside the compilation
cache and switches both off together); the library never uses it by itself.
"""

from __future__ import annotations

import collections
import dataclasses
import enum
import functools
import hashlib
import importlib.metadata
import importlib.util
import json
import logging
import os
import pathlib
import re
import sys
import sysconfig
import types
import warnings
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import numpy as np

from ._io import atomic_write

SUFFIX = ".jaxexport"
"""File name ending of a stored program."""

FORMAT = "trajrep-program/2"
"""The stored files' format (the first field of their manifest, and part of the key)."""

_PACKAGES = ("jax", "jaxlib", "diffrax", "equinox", "lineax", "optimistix", "optax", "numpy")
_ADDRESS = re.compile(r" at 0x[0-9a-fA-F]+")
_log = logging.getLogger(__name__)


def _versions() -> str:
    found = [f"python=={sys.version.split()[0]}"]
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


def _sha(*parts: str | bytes) -> str:
    digest = hashlib.sha256()
    for part in parts:
        data = part.encode() if isinstance(part, str) else part
        digest.update(len(data).to_bytes(8, "little"))
        digest.update(data)
    return digest.hexdigest()


# ------------------------------------------------------------------ describing code

_COVERED_PACKAGES = frozenset({"trajrep", "builtins", *_PACKAGES})
_STDLIB = pathlib.Path(sysconfig.get_paths()["stdlib"]).resolve()


@functools.cache
def _covered(module: str | None) -> bool:
    """Whether the key covers ``module`` already: trajrep (its source digest), the packages
    of :data:`_PACKAGES` (their versions), the standard library (Python's version)."""
    if not module:
        return False
    top = module.partition(".")[0]
    if top in _COVERED_PACKAGES:
        return True
    if top not in sys.stdlib_module_names:
        return False
    file = getattr(sys.modules.get(top), "__file__", None)
    return file is None or _STDLIB in pathlib.Path(file).resolve().parents


_FILE_DIGESTS: dict[tuple[str, int, int], str] = {}


def _file_digest(path: str) -> str:
    stat = os.stat(path)
    mark = (path, stat.st_mtime_ns, stat.st_size)
    if mark not in _FILE_DIGESTS:
        _FILE_DIGESTS[mark] = hashlib.sha256(pathlib.Path(path).read_bytes()).hexdigest()
    return _FILE_DIGESTS[mark]


class _Unstable(Exception):
    """Something in the call has no description that is the same from process to process."""


# Class attributes that are bookkeeping (abc's, dataclasses', equinox's), not behaviour: the
# fields themselves are in the arguments' tree structure.
_CLASS_BOOKKEEPING = frozenset(
    {
        "__module__", "__qualname__", "__doc__", "__dict__", "__weakref__", "__annotations__",
        "__abstractmethods__", "__abstractvars__", "__abstractclassvars__", "_abc_impl",
        "__dataclass_params__", "__dataclass_fields__", "__match_args__", "__slots__",
        "__orig_bases__", "__parameters__", "__firstlineno__", "__static_attributes__",
    }
)  # fmt: skip


class _Describer:
    """Text for values, the same in every process with the same code: what the key holds of
    the code a program may run. Functions, classes and modules are described by digests (of
    bytecode, constants, the globals and closure variables named; of source files), anything
    else by value; what has no stable text raises :class:`_Unstable`."""

    def __init__(self):
        self.memo: dict[int, tuple[Any, str]] = {}

    def __call__(self, value: Any) -> str:
        kind = type(value)
        if value is None or kind in (bool, int, float, complex, str, bytes):
            return f"{kind.__name__}:{value!r}"
        known = self.memo.get(id(value))
        if known is not None:
            return known[1]
        self.memo[id(value)] = (value, f"<recursive {kind.__qualname__}>")
        text = self._describe(value)
        self.memo[id(value)] = (value, text)
        return text

    def _describe(self, value: Any) -> str:  # noqa: C901 (one branch per kind of value)
        kind = type(value)
        if isinstance(value, types.ModuleType):
            return self._module(value)
        if isinstance(value, type):
            return self._class(value)
        if isinstance(value, types.FunctionType):
            return self._function(value)
        if isinstance(value, types.CodeType):
            return self._code(value)
        if isinstance(value, types.MethodType):
            return f"method {self(value.__func__)} of {self(value.__self__)}"
        if isinstance(value, (types.BuiltinFunctionType, types.BuiltinMethodType)):
            owner = value.__self__
            bound = "" if owner is None or isinstance(owner, types.ModuleType) else self(owner)
            return f"builtin {value.__module__}.{value.__qualname__} {bound}"
        if isinstance(value, (staticmethod, classmethod)):
            return f"{kind.__name__} {self(value.__func__)}"
        if isinstance(value, property):
            return f"property {self(value.fget)} {self(value.fset)} {self(value.fdel)}"
        if isinstance(value, functools.cached_property):
            return f"cached_property {self(value.func)}"
        if isinstance(value, functools.partial):
            return f"partial {self(value.func)} {self(value.args)} {self(value.keywords)}"
        if isinstance(value, enum.Enum):
            return f"{self._class(kind)}.{value.name}"
        prefix = "" if kind in (tuple, list, dict, set, frozenset) else self._class(kind) + " "
        if isinstance(value, (tuple, list)):
            return f"{prefix}[{','.join(map(self, value))}]"
        if isinstance(value, (set, frozenset)):
            return f"{prefix}{{{','.join(sorted(map(self, value)))}}}"
        if isinstance(value, dict):
            return f"{prefix}{{{','.join(f'{self(k)}:{self(v)}' for k, v in value.items())}}}"
        if isinstance(value, (np.ndarray, np.generic, jax.Array)):
            try:
                array = np.asarray(value)
            except Exception as err:  # a tracer that leaked into a global
                raise _Unstable(f"an array without a value ({kind.__qualname__})") from err
            return f"array {array.shape} {array.dtype} {_sha(array.tobytes())}"
        if dataclasses.is_dataclass(value):  # equinox's modules among them (their fields)
            fields = ",".join(
                f"{f.name}={self(getattr(value, f.name, None))}" for f in dataclasses.fields(value)
            )
            return f"{prefix}({fields})"
        wrapped = getattr(value, "__wrapped__", None)
        if callable(value) and wrapped is not None:  # jax.jit's and functools.wraps' wrappers
            return f"{prefix}wrapping {self(wrapped)}"
        text = repr(value)
        if _ADDRESS.search(text):
            raise _Unstable(f"a {kind.__qualname__} printed with its address")
        return f"{prefix}{text}"

    def _module(self, module: types.ModuleType) -> str:
        if _covered(module.__name__):
            return f"module {module.__name__}"
        file = getattr(module, "__file__", None)
        if not file:
            raise _Unstable(f"module {module.__name__} has no source file")
        return f"module {module.__name__} {_file_digest(file)}"

    def _source(self, module_name: str | None) -> str:
        """The digest of a module's source file, where it has one (a notebook's has not)."""
        file = getattr(sys.modules.get(module_name or ""), "__file__", None)
        return _file_digest(file) if file and os.path.isfile(file) else "no file"

    def _class(self, cls: type) -> str:
        name = f"{cls.__module__}.{cls.__qualname__}"
        if cls is object or _covered(cls.__module__):
            return f"class {name}"
        parts = [name, self._source(cls.__module__)]
        parts += [self(base) for base in cls.__mro__[1:]]
        parts += [
            f"{attr}={self(value)}"
            for attr, value in cls.__dict__.items()
            if attr not in _CLASS_BOOKKEEPING
        ]
        return f"class {name} {_sha(*parts)}"

    def _function(self, fn: types.FunctionType) -> str:
        module = fn.__module__ or fn.__globals__.get("__name__")
        name = f"{module}.{fn.__qualname__}"
        cells = []
        for cell in fn.__closure__ or ():
            try:
                cells.append(self(cell.cell_contents))
            except ValueError:  # an empty cell
                cells.append("<empty cell>")
        if _covered(module):  # its code is covered; what a factory closed over is not
            return f"function {name} {_sha(*cells)}" if cells else f"function {name}"
        named = sorted(n for n in _names(fn.__code__) if n in fn.__globals__)
        parts = [
            name,
            self._source(module),
            self._code(fn.__code__),
            self(fn.__defaults__),
            self(fn.__kwdefaults__),
            *cells,
            *(f"{n}={self(fn.__globals__[n])}" for n in named),
        ]
        if getattr(fn, "__wrapped__", None) is not None:
            parts.append(self(fn.__wrapped__))
        return f"function {name} {_sha(*parts)}"

    def _code(self, code: types.CodeType) -> str:
        return _sha(
            code.co_code,
            repr((code.co_names, code.co_varnames, code.co_freevars, code.co_cellvars)),
            *(self(const) for const in code.co_consts),
        )


def _names(code: types.CodeType) -> set[str]:
    """The names a code object and the code objects in its constants look up."""
    found = set(code.co_names)
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            found |= _names(const)
    return found


def _types(tree: Any) -> list[type]:
    """The types of every node and leaf of ``tree``, static fields' values included."""
    found: dict[type, None] = {}
    stack, seen = [tree], set()
    while stack:
        x = stack.pop()
        if id(x) in seen:
            continue
        seen.add(id(x))
        found[type(x)] = None
        if isinstance(x, (tuple, list)):
            stack.extend(x)
        elif isinstance(x, dict):
            stack.extend(x.values())
        elif dataclasses.is_dataclass(x) and not isinstance(x, type):
            stack.extend(getattr(x, f.name, None) for f in dataclasses.fields(x))
        elif not (x is None or eqx.is_array(x)):
            children = jax.tree_util.tree_leaves(x, is_leaf=lambda y, x=x: y is not x)
            if not (len(children) == 1 and children[0] is x):
                stack.extend(children)
    return list(found)


# ------------------------------------------------------- the output's structure, as JSON


class _Leaf:
    """Where the program's ``index``-th output array goes in the output's structure."""

    __slots__ = ("index",)

    def __init__(self, index: int):
        self.index = index


def _resolve(module: str, qualname: str) -> Any:
    """A class named in a stored file, from a module this process has imported already
    (a stored file never makes this process import, hence run, anything)."""
    obj = sys.modules.get(module)
    if obj is None:
        raise ValueError(f"module {module!r} is not imported")
    for part in qualname.split("."):
        obj = getattr(obj, part)
    if not isinstance(obj, type):
        raise ValueError(f"{module}.{qualname} is not a class")
    return obj


def _encode(x: Any) -> list:
    """``x`` (an output, its arrays replaced by :class:`_Leaf`) as JSON-ready lists."""
    kind = type(x)
    if kind is _Leaf:
        return ["leaf", x.index]
    if x is None:
        return ["none"]
    if kind in (bool, int, float, str):
        return ["value", x]
    if kind in (tuple, list):
        return [kind.__name__, [_encode(v) for v in x]]
    if kind is dict and all(type(k) is str for k in x):
        return ["dict", [[k, _encode(v)] for k, v in x.items()]]
    name = [kind.__module__, kind.__qualname__]
    try:
        resolvable = _resolve(*name) is kind
    except (ValueError, AttributeError):
        resolvable = False
    if resolvable and isinstance(x, enum.Enum):
        return ["enum", *name, x.name]
    if resolvable and isinstance(x, tuple) and hasattr(kind, "_fields"):
        return ["namedtuple", *name, [_encode(v) for v in x]]
    if resolvable and isinstance(x, eqx.Module):
        fields = [[f.name, _encode(getattr(x, f.name))] for f in dataclasses.fields(x)]
        return ["module", *name, fields]
    raise _Unstable(f"an output of type {kind.__module__}.{kind.__qualname__}")


def _decode(node: Any) -> Any:  # noqa: C901 (one branch per kind of node)
    """The inverse of :func:`_encode`; ``ValueError`` for anything :func:`_encode` does not
    write."""
    if not isinstance(node, list) or not node or not isinstance(node[0], str):
        raise ValueError(f"not a structure node: {node!r:.80}")
    tag, rest = node[0], node[1:]
    if tag == "leaf" and len(rest) == 1 and type(rest[0]) is int:
        return _Leaf(rest[0])
    if tag == "none" and not rest:
        return None
    if tag == "value" and len(rest) == 1 and type(rest[0]) in (bool, int, float, str):
        return rest[0]
    if tag in ("tuple", "list") and len(rest) == 1 and isinstance(rest[0], list):
        items = [_decode(v) for v in rest[0]]
        return tuple(items) if tag == "tuple" else items
    if tag == "dict" and len(rest) == 1 and isinstance(rest[0], list):
        pairs = rest[0]
        if not all(isinstance(p, list) and len(p) == 2 and type(p[0]) is str for p in pairs):
            raise ValueError("a dict node's items are not [name, node] pairs")
        return {k: _decode(v) for k, v in pairs}
    if tag in ("enum", "namedtuple", "module") and len(rest) == 3:
        module, qualname, body = rest
        if not (isinstance(module, str) and isinstance(qualname, str)):
            raise ValueError(f"a {tag} node without a module and a name")
        try:
            cls = _resolve(module, qualname)
        except AttributeError as err:
            raise ValueError(f"no class {module}.{qualname}") from err
        if tag == "enum" and issubclass(cls, enum.Enum) and isinstance(body, str):
            return cls[body]
        if tag == "namedtuple" and issubclass(cls, tuple) and hasattr(cls, "_fields"):
            if isinstance(body, list) and len(body) == len(cls._fields):
                return cls(*(_decode(v) for v in body))
        if tag == "module" and issubclass(cls, eqx.Module) and isinstance(body, list):
            names = [f.name for f in dataclasses.fields(cls)]
            if [p[0] if isinstance(p, list) and len(p) == 2 else None for p in body] == names:
                # As equinox rebuilds a module from its leaves: no __init__ runs.
                module_obj = object.__new__(cls)
                for field, value in body:
                    object.__setattr__(module_obj, field, _decode(value))
                return module_obj
        raise ValueError(f"a {tag} node that does not fit {module}.{qualname}")
    raise ValueError(f"unknown structure node {tag!r}")


def _is_leaf(x: Any) -> bool:
    return isinstance(x, _Leaf)


def _fill(structure: Any, arrays: list) -> Any:
    return jax.tree_util.tree_map(
        lambda x: arrays[x.index] if isinstance(x, _Leaf) else x, structure
    )


# ------------------------------------------------------------------------ the store


class _Damaged(Exception):
    """A stored file that fails a check."""


class ProgramStore:
    """A directory of exported programs, and the calls that use them.

    ``store.call(fn, *args, **kwargs)`` returns what ``fn(*args, **kwargs)`` returns,
    computed by the stored program when there is one (exporting and storing it first
    when there is not). ``fn`` must be a module-level function whose output is a pytree;
    array arguments are the program's inputs, everything else is part of the key.

    ``counts`` says what each call did: ``"memory"`` (the program this store already
    held), ``"loaded"`` (from a file), ``"exported"`` (traced, exported and, where its
    output can be described, written), ``"traced"`` (an ordinary call: no stable key, or
    not exportable), ``"dropped"`` (a damaged file deleted). The ``trajrep._exported``
    logger says the same at debug level, with the key.

    Args:
        directory: where the programs are kept; created on the first store.
    """

    def __init__(self, directory: str | os.PathLike):
        self.directory = pathlib.Path(directory).expanduser()
        self.counts: collections.Counter[str] = collections.Counter()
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
                    FORMAT,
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
        describe = _Describer()
        try:
            code = [describe(fn), *(describe(t) for t in _types((args, kwargs)))]
        except Exception as why:  # noqa: BLE001 (_Unstable, or a value that fails to describe)
            _log.debug("no stable key for %s: %r", getattr(fn, "__qualname__", fn), why)
            return None
        text = "\n".join(
            [
                f"{fn.__module__}.{fn.__qualname__}",
                self._context(),
                str(treedef),
                str(static_def),
                static_text,
                ",".join(_aval(x) for x in leaves),
                *code,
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
            return self._plain(fn, args, kwargs, "no stable key")
        dynamic, static = eqx.partition((args, kwargs), eqx.is_array)
        leaves, treedef = jax.tree_util.tree_flatten(dynamic)
        program = self._programs.get(key)
        if program is not None:
            return self._done("memory", key, program, program(leaves))
        program = self._load(key)
        if program is not None:
            try:
                out = program(leaves)
            except Exception as err:  # noqa: BLE001 (fn is not run here: the file is at fault)
                self._drop(self.path(key), f"it failed to run: {err}", stacklevel=3)
            else:
                return self._done("loaded", key, program, out)
        program = self._export(key, fn, treedef, static, leaves)
        if program is None:
            return self._plain(fn, args, kwargs, "not exportable")
        return self._done("exported", key, program, program(leaves))

    def _done(self, what: str, key: str, program: Callable, out: Any) -> Any:
        self.counts[what] += 1
        self._programs[key] = program
        _log.debug("%s program %s", what, key)
        return out

    def _plain(self, fn: Callable, args: tuple, kwargs: dict, why: str) -> Any:
        self.counts["traced"] += 1
        _log.debug("an ordinary call of %s: %s", fn.__qualname__, why)
        return fn(*args, **kwargs)

    def path(self, key: str) -> pathlib.Path:
        """The file of the program stored under ``key``."""
        return self.directory / (key + SUFFIX)

    @staticmethod
    def _program(exported, structure) -> Callable:
        compiled = jax.jit(exported.call)

        def program(leaves):
            return _fill(structure, list(compiled(*leaves)))

        return program

    def _drop(self, path: pathlib.Path, why: str, stacklevel: int = 4) -> None:
        """Delete a stored file that failed a check, and say so (the caller of ``call`` is
        ``stacklevel`` frames up)."""
        self.counts["dropped"] += 1
        try:
            path.unlink(missing_ok=True)
        except OSError:
            pass
        why = " ".join(why.split())
        warnings.warn(
            f"trajrep: deleted the stored program {path}, {why[:300]}; exporting it anew",
            RuntimeWarning,
            stacklevel=stacklevel,
        )

    def _load(self, key: str) -> Callable | None:
        path = self.path(key)
        try:
            data = path.read_bytes()
        except OSError:  # not stored (or not readable): nothing to drop
            return None
        try:
            structure, exported = self._parse(data, key)
        except _Damaged as err:
            self._drop(path, str(err))
            return None
        except Exception as err:  # noqa: BLE001 (e.g. JSON nested too deep: unreadable)
            self._drop(path, f"it cannot be read: {type(err).__name__}: {err}")
            return None
        return self._program(exported, structure)

    @staticmethod
    def _parse(data: bytes, key: str) -> tuple[Any, Any]:
        head, newline, payload = data.partition(b"\n")
        try:
            manifest = json.loads(head)
        except ValueError:
            manifest = None
        if not newline or not isinstance(manifest, dict):
            raise _Damaged("its first line is not a JSON manifest")
        if manifest.get("format") != FORMAT:
            raise _Damaged(f"its format is {manifest.get('format')!r}, not {FORMAT!r}")
        if manifest.get("key") != key:
            raise _Damaged("its manifest names another key")
        sizes = manifest.get("structure_bytes"), manifest.get("program_bytes")
        if not all(type(n) is int and n >= 0 for n in sizes):
            raise _Damaged("its manifest has no sizes")
        if len(payload) != sum(sizes):
            raise _Damaged(f"it holds {len(payload)} bytes, not {sum(sizes)} (truncated?)")
        if hashlib.sha256(payload).hexdigest() != manifest.get("sha256"):
            raise _Damaged("its sha256 does not match its contents")
        try:
            structure = _decode(json.loads(payload[: sizes[0]]))
        except (ValueError, KeyError) as err:
            raise _Damaged(f"its output structure is unusable: {err}") from None
        try:
            exported = jax.export.deserialize(bytearray(payload[sizes[0] :]))
        except Exception as err:  # noqa: BLE001 (whatever the deserialiser raises)
            raise _Damaged(f"it does not deserialise: {type(err).__name__}: {err}") from None
        found = sorted(
            leaf.index
            for leaf in jax.tree_util.tree_leaves(structure, is_leaf=_is_leaf)
            if isinstance(leaf, _Leaf)
        )
        if found != list(range(len(exported.out_avals))):
            raise _Damaged(
                f"its output structure places {len(found)} arrays, its program returns "
                f"{len(exported.out_avals)}"
            )
        return structure, exported

    def _export(self, key, fn, treedef, static, leaves) -> Callable | None:
        structure = []

        def flat(*arrays):
            args, kwargs = eqx.combine(jax.tree_util.tree_unflatten(treedef, arrays), static)
            out_leaves, out_def = jax.tree_util.tree_flatten(fn(*args, **kwargs))
            arrays_out, marked = [], []
            for leaf in out_leaves:
                if eqx.is_array(leaf):
                    marked.append(_Leaf(len(arrays_out)))
                    arrays_out.append(leaf)
                else:
                    marked.append(leaf)
            structure.append(jax.tree_util.tree_unflatten(out_def, marked))
            return arrays_out

        try:
            exported = jax.export.export(jax.jit(flat))(*leaves)
            blob = exported.serialize()
        except Exception:  # noqa: BLE001 (e.g. a host callback in the program: not exportable)
            return None
        try:
            described = json.dumps(_encode(structure[0]), separators=(",", ":")).encode()
        except _Unstable as why:  # this process still uses the program
            _log.debug("program %s kept in memory only: %s", key, why)
        else:
            self._write(key, described, bytes(blob))
        return self._program(exported, structure[0])

    def _write(self, key: str, described: bytes, blob: bytes) -> None:
        manifest = {
            "format": FORMAT,
            "key": key,
            "structure_bytes": len(described),
            "program_bytes": len(blob),
            "sha256": hashlib.sha256(described + blob).hexdigest(),
        }
        head = json.dumps(manifest, separators=(",", ":")).encode() + b"\n"
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            write_atomically(self.path(key), head + described + blob)
        except OSError as err:  # a read-only cache: this process still uses the program
            _log.debug("program %s not written: %s", key, err)


def write_atomically(path: pathlib.Path, data: bytes) -> None:
    """Write ``data`` to ``path`` whole (:func:`trajrep._io.atomic_write`), so that a reader
    (another process, too) sees the old file or the new one, never a part of one."""
    with atomic_write(path, "wb") as f:
        f.write(data)
