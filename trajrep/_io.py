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
import secrets
import stat
import tempfile
import zipfile
import zlib
from collections.abc import Iterator
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ._solution import Solution, Status, StopReason

FORMAT_VERSION = 2
"""2: the Solution with progress, reason and progress_label (1: theta, theta_final)."""
_META_KEY = "__metadata__"
# Array-valued fields up to this size are written into the metadata as lists.
_MAX_LISTED = 64


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "wb") -> Iterator[Any]:
    """A new file object for ``path`` that replaces ``path`` only once it is complete.

    The data go to a temporary file beside ``path`` (the same directory, so the
    rename cannot cross file systems; its name ends with ``path``'s suffix, so
    writers that pick a format by name, e.g. ``f.name``, still do). When the
    block ends without an error the file is flushed, ``fsync``-ed and renamed
    over ``path`` (``os.replace``, atomic on POSIX), so ``path`` holds either
    its previous content or the new one, never a part: a full disk, an error
    of the writer or an interrupt leaves the previous file intact, and the
    temporary file is removed. The new file gets the mode of the file it
    replaces, else the usual ``0o666`` less the umask. A symbolic link is
    followed: its target is replaced. A device or a pipe (``/dev/null``) is
    written directly.

    Args:
        path: the file to write.
        mode: ``"wb"`` (default) or ``"w"`` (text, UTF-8).
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"mode must be 'wb' or 'w'; got {mode!r}")
    target = os.path.realpath(os.fspath(path))
    text = {} if "b" in mode else {"encoding": "utf-8"}
    try:
        kind = stat.S_IFMT(os.stat(target).st_mode)
    except OSError:
        kind = None  # no file yet (or none to look at): a new one is written
    if kind not in (None, stat.S_IFREG, stat.S_IFDIR):
        # A device or a pipe (e.g. /dev/null): written as it is, never replaced.
        with open(target, mode, **text) as f:
            yield f
        return
    directory, name = os.path.split(target)
    suffix = os.path.splitext(name)[1]
    exclusive = mode.replace("w", "x")  # O_CREAT | O_EXCL, 0o666 less the umask
    while True:
        # The name cut short: the temporary one must fit the file system's name limit too.
        tmp = os.path.join(directory, f".{name[:200]}.{secrets.token_hex(4)}.tmp{suffix[:16]}")
        try:
            f = open(tmp, exclusive, **text)
            break
        except FileExistsError:
            continue
    try:
        with f:
            with contextlib.suppress(OSError):
                os.chmod(f.fileno(), stat.S_IMODE(os.stat(target).st_mode))
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    _fsync_directory(directory)


def probe_directory(path: str | os.PathLike) -> None:
    """Create the directory ``path`` if it is missing, and a file in it (removed at once).

    Raises:
        OSError: where ``path`` cannot take new files. Permission bits alone say little
            (root ignores them; a read-only mount does not): the probe tries it.
    """
    os.makedirs(path, exist_ok=True)
    with tempfile.TemporaryFile(dir=path, prefix=".probe-"):
        pass


def _fsync_directory(directory: str) -> None:
    """Make a rename in ``directory`` durable (where the platform allows it)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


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


_NOT_SAVED = ("solver_state",)  # a solver's own warm-start pytree, not a result


def _array_fields() -> list[str]:
    return [
        f.name
        for f in dataclasses.fields(Solution)
        if not f.metadata.get("static", False) and f.name not in _NOT_SAVED
    ]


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
    # A file object, so that numpy does not append ".npz" to a name without it; written
    # beside the target and renamed over it once complete (the previous file survives a
    # failure).
    with atomic_write(path, "wb") as f:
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


_CODES = ("status", "reason", "num_steps", "num_rejected", "num_evaluations")
_LABELS = ("theta", "iteration")
# The trailing axes of each array past the batch axes: names shared between arrays
# must agree (H the history, s the error components, K the grid's nodes).
_TRAILING = {
    "progress": ("H",),
    "error_history": ("H", "s"),
    "error_initial": ("s",),
    "error_final": ("s",),
    "tracking_error_final": ("s",),
    "progress_final": (),
    "ts": ("K",),
    "controls": ("K", "m"),
    "states": ("K", "n"),
    "outputs": ("K", "o"),
    "desired": ("K", "o"),
    **dict.fromkeys(_CODES, ()),
}


def _check_arrays(path: str, arrays: dict[str, np.ndarray]) -> None:
    """The arrays make a :class:`Solution`: integer codes that are known statuses and stop
    rules (the status the rule's own), floating-point data, and shapes that agree."""
    for n, a in arrays.items():
        integer = n in _CODES
        kind = "an integer" if integer else "a floating-point"
        if not np.issubdtype(a.dtype, np.integer if integer else np.floating):
            raise _damaged(path, f"array {n!r} of dtype {a.dtype} (expected {kind} dtype)")
    batch = arrays["status"].shape
    sizes: dict[str, tuple[int, str]] = {}
    for n, names in _TRAILING.items():
        shape = arrays[n].shape
        expected = "(" + ", ".join([*(str(b) for b in batch), *names]) + ")"
        if len(shape) != len(batch) + len(names) or shape[: len(batch)] != batch:
            raise _damaged(
                path,
                f"array {n!r} of shape {shape} (expected {expected}: the batch shape of "
                f"'status', {batch}, then {len(names)} more ax{'i' if len(names) == 1 else 'e'}s)",
            )
        for name, size in zip(names, shape[len(batch) :], strict=True):
            first = sizes.setdefault(name, (size, n))
            if first[0] != size:
                raise _damaged(
                    path,
                    f"array {n!r} of shape {shape}, whose {name} = {size} disagrees with "
                    f"array {first[1]!r} ({name} = {first[0]})",
                )
    for n, enum in (("status", Status), ("reason", StopReason)):
        values = np.unique(arrays[n])
        unknown = [int(v) for v in values if int(v) not in enum._value2member_map_]
        if unknown:
            known = ", ".join(f"{m.value} {m.name.lower()}" for m in enum)
            raise _damaged(
                path,
                f"unknown {n} code(s) {', '.join(map(str, unknown[:8]))} in array {n!r} "
                f"(known: {known})",
            )
    implied = np.vectorize(lambda r: int(StopReason(int(r)).status), otypes=[np.int64])
    if arrays["reason"].size and np.any(implied(arrays["reason"]) != arrays["status"]):
        status, reason = arrays["status"].ravel(), arrays["reason"].ravel()
        i = int(np.flatnonzero(implied(reason) != status)[0])
        raise _damaged(
            path,
            f"array 'status' = {int(status[i])} ({Status(int(status[i])).name.lower()}) "
            f"where array 'reason' = {int(reason[i])} "
            f"({StopReason(int(reason[i])).name.lower()}) implies "
            f"{StopReason(int(reason[i])).status.name.lower()}",
        )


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
            another format version, missing arrays, arrays whose dtype or shape
            differs from what the metadata records or that do not make a Solution
            (unknown status or stop-rule codes, a status other than its stop rule's,
            shapes that disagree, a float array of integers); the message names the
            file and the array.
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
    _check_arrays(path, arrays)
    static = meta.get("static") or {}
    if not isinstance(static, dict):
        raise _damaged(path, "metadata whose 'static' entry is not a JSON object")
    # Static fields the file does not record keep their defaults.
    fields = {n: static[n] for n in _static_fields() if n in static}
    label = fields.get("progress_label", "theta")
    if label not in _LABELS:
        raise _damaged(
            path, f"a 'progress_label' of {label!r} (expected one of {', '.join(_LABELS)})"
        )
    for n, a in arrays.items():
        j = jnp.asarray(a)
        fields[n] = j if j.dtype == a.dtype else a
    return Solution(**fields)
