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

import dataclasses
import json
import math
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ._solution import Solution, Status

FORMAT_VERSION = 1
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
    arrays = {f.name: np.asarray(getattr(solution, f.name)) for f in dataclasses.fields(Solution)}
    meta: dict[str, Any] = {
        "format": "trajrep.Solution",
        "format_version": FORMAT_VERSION,
        "trajrep_version": trajrep.__version__,
        "jax_version": jax.__version__,
        "status": _status_name(solution.status),
        "dtypes": {k: str(v.dtype) for k, v in arrays.items()},
    }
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


def load_metadata(path: str | os.PathLike) -> dict[str, Any]:
    """The JSON metadata of a file written by :func:`save_solution`."""
    with np.load(path, allow_pickle=False) as data:
        if _META_KEY not in data:
            raise ValueError(f"{os.fspath(path)!r} is not a saved trajrep.Solution (no metadata)")
        return json.loads(str(data[_META_KEY]))


def load_solution(path: str | os.PathLike) -> Solution:
    """Read a :class:`Solution` written by :func:`save_solution`, bit for bit.

    Arrays come back as JAX arrays when JAX can hold their dtype as it is
    (float64 needs ``jax_enable_x64``); otherwise as NumPy arrays, never cast.

    Raises:
        ValueError: the file is not a saved solution or misses a field.
    """
    meta = load_metadata(path)
    if meta.get("format") != "trajrep.Solution":
        raise ValueError(f"{os.fspath(path)!r} is not a saved trajrep.Solution")
    fields = {}
    with np.load(path, allow_pickle=False) as data:
        for f in dataclasses.fields(Solution):
            if f.name not in data:
                raise ValueError(f"{os.fspath(path)!r} misses the Solution field {f.name!r}")
            a = data[f.name]
            j = jnp.asarray(a)
            fields[f.name] = j if j.dtype == a.dtype else a
    return Solution(**fields)
