"""Check primitives for the API boundary (clear errors, not NaNs or tracebacks from JAX).

Every message names the parameter, what was expected and what was given, e.g.
``"gamma must be a finite number > 0; got -1.0"``. Checks only look at
concrete values: inside ``jax.jit``/``jax.vmap`` a traced value is skipped,
so that batching over problem or solver parameters keeps working.

This module is a leaf: it imports nothing from trajrep. Each module checks
its own fields with these primitives, in equinox's ``__check_init__`` (options
of solvers, integrators and controls) or in a ``check`` method that the entry
points call again on every solve (:meth:`trajrep.Problem.check`,
:meth:`trajrep.AbstractSolver.check`), so that an object changed with
``equinox.tree_at`` (which skips ``__init__``) gets the same message as a
freshly built one.
"""

from __future__ import annotations

import math
import numbers
import weakref

import jax
import numpy as np

INTEGRATOR = "a trajrep integrator (trajrep.RK4 or trajrep.DiffraxIntegrator)"
"""What an ``integrator`` field must be, for messages."""


def is_concrete(x) -> bool:
    """Whether no leaf of ``x`` is a tracer (so its values can be checked now)."""
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(x))


def check_finite(name: str, x) -> None:
    """All entries of ``x`` finite; skipped when traced."""
    if is_concrete(x):
        a = np.asarray(x)
        if not bool(np.all(np.isfinite(a))):
            bad = np.argwhere(~np.isfinite(a))
            where = tuple(int(i) for i in bad[0]) if a.ndim else ()
            raise ValueError(
                f"{name} must be finite; got {a.size - np.count_nonzero(np.isfinite(a))} "
                f"non-finite value(s), the first at index {where} ({a[where]!r})"
            )


def as_real_array(name: str, x) -> np.ndarray | None:
    """``x`` as a NumPy array of real numbers, or ``None`` when it is traced."""
    if not is_concrete(x):
        return None
    try:
        a = np.asarray(x)
    except Exception as err:  # e.g. ragged nested lists
        raise TypeError(f"{name} must be an array of real numbers; got {x!r}") from err
    if a.dtype == bool or not (
        np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)
    ):
        raise TypeError(f"{name} must be an array of real numbers; got dtype {a.dtype} ({x!r})")
    return a


def check_number(name: str, x, *, low=None, high=None, low_open=True, high_open=True, expect=""):
    """A real scalar in an interval; skipped when traced.

    Raises:
        TypeError: not a real scalar (a string, ``None``, a vector...).
        ValueError: not finite, or outside the interval.
    """
    if not is_concrete(x):
        return
    msg = f"{name} must be {expect}; got {x!r}"
    if isinstance(x, bool | str) or x is None:
        raise TypeError(msg)
    try:
        a = np.asarray(x)
    except Exception as err:
        raise TypeError(msg) from err
    if a.shape != () or not (
        np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)
    ):
        raise TypeError(msg)
    v = float(a)
    if not math.isfinite(v):
        raise ValueError(msg)
    if low is not None and (v <= low if low_open else v < low):
        raise ValueError(msg)
    if high is not None and (v >= high if high_open else v > high):
        raise ValueError(msg)


def check_positive(name: str, x, *, optional: str | None = None) -> None:
    """``x`` a finite number > 0 (or ``None`` when ``optional`` says what ``None`` means)."""
    if x is None and optional is not None:
        return
    expect = "a finite number > 0" + (f" (or None: {optional})" if optional else "")
    check_number(name, x, low=0.0, expect=expect)


def check_nonnegative(name: str, x) -> None:
    check_number(name, x, low=0.0, low_open=False, expect="a finite number >= 0")


def check_fraction(name: str, x) -> None:
    """``x`` in the open interval (0, 1)."""
    check_number(name, x, low=0.0, high=1.0, expect="a number in (0, 1)")


def check_int(name: str, x, *, low: int = 1) -> None:
    """``x`` a Python int ``>= low`` (static options: budgets, degrees)."""
    if not isinstance(x, numbers.Integral) or isinstance(x, bool) or x < low:
        raise ValueError(f"{name} must be an int >= {low}; got {x!r}")


def check_choice(name: str, x, choices) -> None:
    """``x`` one of ``choices`` (a static string option)."""
    if x not in choices:
        options = ", ".join(repr(c) for c in choices)
        raise ValueError(f"{name} must be one of {options}; got {x!r}")


def check_instance(name: str, x, cls, expect: str) -> None:
    """``x`` an instance of ``cls``; the message says ``expect``."""
    if not isinstance(x, cls):
        raise TypeError(f"{name} must be {expect}; got {type(x).__name__}")


def recheck(module) -> None:
    """Run every ``__check_init__`` of ``module``'s classes again (as equinox does at init).

    ``equinox.tree_at`` and unflattening build modules without ``__init__``,
    so their checks do not run; the entry points call this instead.
    """
    for cls in type(module).__mro__:
        check = cls.__dict__.get("__check_init__")
        if check is not None:
            check(module)


_PASSED: set[int] = set()


def once_per_object(check, obj) -> None:
    """``check(obj)``, skipped for an object that already passed it.

    trajrep's modules are immutable (frozen dataclasses holding immutable arrays),
    so a check that passed stays passed for the object's lifetime; a changed copy
    (``equinox.tree_at``) is a new object and is checked again. Objects holding
    tracers are always checked (their checks skip the traced values anyway).
    """
    key = (id(check), id(obj))
    if key in _PASSED:
        return
    check(obj)
    if is_concrete(obj):
        try:
            weakref.finalize(obj, _PASSED.discard, key)
        except TypeError:  # not weak-referenceable: check every time
            return
        _PASSED.add(key)
