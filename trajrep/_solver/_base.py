"""The solver protocol: what :func:`trajrep.solve` asks of a method.

Two levels, in the style of optimistix:

* :class:`AbstractSolver` — anything with a pure, traceable ``run(problem, p0)
  -> Solution``. The θ-flow is one: diffrax owns its loop.
* :class:`AbstractIterativeSolver` — a method written as ``init`` / ``step`` /
  ``terminate`` / ``postprocess`` over a named state (an ``eqx.Module`` per
  solver, never a tuple), in ``_iterate.py``. Its ``run`` is the one generic
  driver, :func:`~trajrep._solver._iterate.iterate`, which owns the ``lax.while_loop``,
  the inf-padded histories, the counters, the status and the
  :class:`~trajrep.Solution`. A new method is one file: its state, its
  options (checked in ``__check_init__``) and the four methods.

Capabilities are asked of the objects: a solver says which problems it can
solve (:meth:`AbstractSolver.check`) and which integrator defines its
objective (``integrator``), so the entry points need no ``isinstance`` tests.
"""

from __future__ import annotations

import abc
from typing import ClassVar

import equinox as eqx
from jaxtyping import Array

from .._problem import Problem
from .._solution import Solution


class AbstractSolver(eqx.Module):
    """A method that turns a :class:`~trajrep.Problem` and an initial control into a
    :class:`~trajrep.Solution`.

    ``run`` must be pure and traceable: :func:`trajrep.solve` calls it inside
    ``jax.jit`` (and users may ``jax.vmap`` or differentiate it). Options are
    checked in ``__check_init__`` (skipping traced values) and again by every
    entry point; :meth:`check` says whether the method applies to a problem.

    Every solver has a field ``integrator`` (an
    :class:`~trajrep.AbstractIntegrator`): the rollout that defines the
    objective it minimises, which the drivers and the implicit gradients use.
    (It is not declared here as an abstract field, so that each solver keeps
    its own field order for positional arguments, e.g. ``ThetaFlow(4.0)``.)
    """

    supports_constraints: ClassVar[bool] = False
    supports_warm_start: ClassVar[bool] = False
    """Whether the method imposes a problem's :class:`~trajrep.Constraints` (the entry
    points refuse a constrained problem otherwise, instead of ignoring its constraints)."""

    @abc.abstractmethod
    def run(self, problem: Problem, p0: Array) -> Solution:
        """Solve ``problem`` from the control parameters ``p0``."""

    def check(self, problem: Problem) -> None:
        """Raise ``TypeError`` naming the reason if this method cannot solve ``problem``
        (called before anything is traced). The default accepts every problem."""
