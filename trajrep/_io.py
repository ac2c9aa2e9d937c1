"""Save and load a :class:`Solution`: its arrays in one ``.npz`` plus JSON metadata.

The arrays are stored as they are (same dtypes, same bits), so that
``load_solution(save_solution(...))`` is an exact round trip. The metadata
(trajrep version, the problem's parameters, the method, the status) is a
JSON string kept inside the same ``.npz`` under ``"__metadata__"``, so that
one file says what it holds and loads without ``pickle``.

Example:
    >>> sol = trajrep.solve(sim.problem, solver)
    >>> save_solution("sim2.npz", sol, problem=sim.problem, solver=solver)
    >>> sol2 = load_solution("sim2.npz")
    >>> load_metadata("sim2.npz")["status"]
    'converged'
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import json
import math
import os
import zipfile
import zlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ._solution import Solution, Status

FORMAT_VERSION = 2
"""2: the Solution with progress, reason and progress_label (1: theta, theta_final)."""
_META_KEY = "__metadata__"
# Array-valued fields up to this size are written into the metadata as lists.
_MAX_LISTED = 64


def _describe_value(v) -> Any:
    """A JSON-able description of one module field, or ``None`` to leave it out."""
    if isinstance(v, bool | int | str) or v is None:
        return v
    if isinstance(v, float):
        return v if math.isfinite(v) else str(v)
    if isinstance(v, jax.core.Tracer):
        return None
    if isinstance(v, np.ndarray | jax.Array | np.generic):
        a = np.asarray(v)
        if a.size > _MAX_LISTED or not (
            np.issubdtype(a.dtype, np.number) or np.issubdtype(a.dtype, np.bool_)
        ):
            return {"array": {"shape": list(a.shape), "dtype": str(a.dtype)}}
        out = a.tolist()
        return out
    if dataclasses.is_dataclass(v):
        return describe(v)
    if callable(v):
        return {"function": getattr(v, "__qualname__", type(v).__name__)}
    return None


def describe(obj) -> dict[str, Any]:
    """``{"class": ..., <field>: <value>}`` for an equinox module (fields that JSON can hold)."""
    out: dict[str, Any] = {"class": type(obj).__name__}
    if dataclasses.is_dataclass(obj):
        for f in dataclasses.fields(obj):
            value = _describe_value(getattr(obj, f.name, None))
            if value is not None:
                out[f.name] = value
    return out


def _problem_metadata(problem) -> dict[str, Any]:
    system = problem.system
    grid = problem.grid
    return {
        "system": describe(system),
        "state_dim": int(system.state_dim),
        "control_dim": int(system.control_dim),
        "output_dim": int(system.output_dim),
        "task": describe(problem.task),
        "control": describe(problem.control),
        "horizon": _describe_value(grid.horizon),
        "num_steps": int(grid.num_steps),
        "q0": _describe_value(problem.q0),
    }


def _status_name(status) -> str | list:
    a = np.asarray(status)
    if a.ndim == 0:
        return Status(int(a)).name.lower()
    return [Status(int(s)).name.lower() for s in a.ravel()]


def _array_fields() -> list[str]:
    return [f.name for f in dataclasses.fields(Solution) if not f.metadata.get("static", False)]


def _static_fields() -> list[str]:
    return [f.name for f in dataclasses.fields(Solution) if f.metadata.get("static", False)]


def _is_json_scalar(v) -> bool:
    return (
        v is None or isinstance(v, bool | int | str) or (isinstance(v, float) and math.isfinite(v))
    )


def save_solution(
    path: str | os.PathLike,
    solution: Solution,
    *,
    problem=None,
    solver=None,
    metadata: dict[str, Any] | None = None,
) -> None:
    """Write ``solution`` to ``path`` (an ``.npz``; the name is used as given).

    Args:
        path: the file to write.
        solution: a :class:`Solution` (batched ones too).
        problem: the :class:`Problem` it solved; its system, task map, control
            representation, horizon ``T``, ``N`` and ``q0`` go into the metadata.
        solver: the method (e.g. :class:`ThetaFlow`); its class and options go
            into the metadata.
        metadata: extra JSON-serialisable entries, stored under ``"user"``.

    Raises:
        TypeError: ``solution`` is not a :class:`Solution`, or ``metadata`` is
            not JSON-serialisable.
    """
    import trajrep

    if not isinstance(solution, Solution):
        raise TypeError(f"solution must be a trajrep.Solution; got {type(solution).__name__}")
    arrays = {name: np.asarray(getattr(solution, name)) for name in _array_fields()}
    meta: dict[str, Any] = {
        "format": "trajrep.Solution",
        "format_version": FORMAT_VERSION,
        "trajrep_version": trajrep.__version__,
        "jax_version": jax.__version__,
        "status": _status_name(solution.status),
        "dtypes": {k: str(v.dtype) for k, v in arrays.items()},
        "shapes": {k: list(v.shape) for k, v in arrays.items()},
    }
    static = {name: getattr(solution, name) for name in _static_fields()}
    if static:
        # Static (non-array) fields, e.g. labels: JSON in the metadata, not arrays.
        meta["static"] = {k: v for k, v in static.items() if _is_json_scalar(v)}
    if problem is not None:
        meta["problem"] = _problem_metadata(problem)
    if solver is not None:
        meta["solver"] = describe(solver)
    if metadata is not None:
        meta["user"] = metadata
    try:
        text = json.dumps(meta, allow_nan=False)
    except (TypeError, ValueError) as err:
        raise TypeError(f"metadata must be JSON-serialisable; got {metadata!r}: {err}") from err
    # A file object, so that numpy does not append ".npz" to a name without it.
    with open(path, "wb") as f:
        np.savez(f, **arrays, **{_META_KEY: np.array(text)})


def _expected() -> str:
    return (
        f"a trajrep solution file written by trajrep.save_solution "
        f"(format version {FORMAT_VERSION})"
    )


def _damaged(path: str, found: str) -> ValueError:
    return ValueError(f"cannot load {path!r}: expected {_expected()}; found {found}")


def _names(names) -> str:
    names = sorted(names)
    shown = ", ".join(repr(n) for n in names[:8])
    return shown + (f", ... ({len(names)} in all)" if len(names) > 8 else "")


# The first bytes of a zip archive (np.savez writes one), of an empty zip, of a .npy file.
_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")
_NPY_MAGIC = b"\x93NUMPY"
# What reading a damaged archive or member can raise (zipfile, zlib, numpy's .npy reader).
_READ_ERRORS = (zipfile.BadZipFile, zlib.error, ValueError, EOFError, OSError, KeyError)


@contextlib.contextmanager
def _open(path: str):
    """``np.load`` of ``path`` as an ``NpzFile``, or a clear error for anything else."""
    try:
        f = open(path, "rb")
    except FileNotFoundError as err:
        raise FileNotFoundError(
            errno.ENOENT, f"no such file; expected {_expected()}", path
        ) from err
    # Our own file object: np.load leaves the file it opened unclosed when zipfile fails.
    with f:
        head = f.read(8)
        if not head:
            raise _damaged(path, "an empty file (0 bytes)")
        if head.startswith(_NPY_MAGIC):
            raise _damaged(path, "a single .npy array, not an .npz archive")
        if not head.startswith(_ZIP_MAGIC):
            raise _damaged(path, f"a file that is not a zip/npz archive (it begins {head!r})")
        f.seek(0)
        try:
            data = np.load(f, allow_pickle=False)
        except _READ_ERRORS as err:
            size = os.fstat(f.fileno()).st_size
            raise _damaged(
                path,
                f"a truncated or damaged zip archive ({size} bytes; it begins like one but "
                f"its zip directory cannot be read: {err})",
            ) from err
        with data:
            yield data


def _shape(recorded) -> str:
    return str(tuple(recorded)) if isinstance(recorded, list) else repr(recorded)


def _read_array(path: str, data, name: str) -> np.ndarray:
    try:
        return data[name]
    except _READ_ERRORS as err:
        raise _damaged(path, f"a damaged array {name!r} ({type(err).__name__}: {err})") from err


def _read_metadata(path: str, data) -> dict[str, Any]:
    if _META_KEY not in data:
        held = _names(data.files)
        raise _damaged(
            path,
            f"an npz archive without the {_META_KEY!r} entry (missing metadata); it holds "
            + (held or "nothing"),
        )
    raw = _read_array(path, data, _META_KEY)
    if raw.ndim != 0 or raw.dtype.kind != "U":
        raise _damaged(
            path, f"metadata that is not a JSON string (a {raw.dtype} array of shape {raw.shape})"
        )
    try:
        meta = json.loads(str(raw))
    except ValueError as err:
        raise _damaged(path, f"metadata that is not JSON ({err})") from err
    if not isinstance(meta, dict):
        raise _damaged(path, f"metadata that is not a JSON object (a {type(meta).__name__})")
    if meta.get("format") != "trajrep.Solution":
        raise _damaged(path, f"metadata of another format ({meta.get('format')!r})")
    version = meta.get("format_version")
    if type(version) is not int or version != FORMAT_VERSION:
        by = meta.get("trajrep_version")
        raise _damaged(
            path,
            f"unsupported format version {version!r}"
            + (f" (written by trajrep {by})" if by is not None else "")
            + f"; this trajrep reads version {FORMAT_VERSION}",
        )
    return meta


def load_metadata(path: str | os.PathLike) -> dict[str, Any]:
    """The JSON metadata of a file written by :func:`save_solution`.

    Raises:
        FileNotFoundError: there is no file at ``path``.
        ValueError: the file is not a complete trajrep solution file of this format
            version (the message says what was found instead).
    """
    path = os.fspath(path)
    with _open(path) as data:
        return _read_metadata(path, data)


def load_solution(path: str | os.PathLike) -> Solution:
    """Read a :class:`Solution` written by :func:`save_solution`, bit for bit.

    Arrays come back as JAX arrays when JAX can hold their dtype as it is
    (float64 needs ``jax_enable_x64``); otherwise as NumPy arrays, never cast.

    Raises:
        FileNotFoundError: there is no file at ``path``.
        ValueError: the file is not a complete trajrep solution file of this format
            version: not an npz archive, truncated, without (JSON) metadata, of
            another format version, missing arrays, or arrays whose dtype or shape
            differs from what the metadata records.
    """
    path = os.fspath(path)
    names = _array_fields()
    with _open(path) as data:
        meta = _read_metadata(path, data)
        missing = [n for n in names if n not in data]
        if missing:
            raise _damaged(path, f"missing array(s) {_names(missing)}")
        arrays = {n: _read_array(path, data, n) for n in names}
    dtypes = meta.get("dtypes") or {}
    shapes = meta.get("shapes") or {}
    if not isinstance(dtypes, dict) or not isinstance(shapes, dict):
        raise _damaged(path, "metadata whose 'dtypes' or 'shapes' entry is not a JSON object")
    for n, a in arrays.items():
        if n in dtypes and str(a.dtype) != dtypes[n]:
            raise _damaged(
                path, f"array {n!r} of dtype {a.dtype} (the metadata records {dtypes[n]})"
            )
        if n in shapes and list(a.shape) != shapes[n]:
            raise _damaged(
                path,
                f"array {n!r} of shape {a.shape} (the metadata records {_shape(shapes[n])})",
            )
        if n == "status" and not np.issubdtype(a.dtype, np.integer):
            raise _damaged(path, f"array 'status' of dtype {a.dtype} (expected an integer dtype)")
    static = meta.get("static") or {}
    if not isinstance(static, dict):
        raise _damaged(path, "metadata whose 'static' entry is not a JSON object")
    # Static fields the file does not record keep their defaults.
    fields = {n: static[n] for n in _static_fields() if n in static}
    for n, a in arrays.items():
        j = jnp.asarray(a)
        fields[n] = j if j.dtype == a.dtype else a
    return Solution(**fields)
