"""The abstract solver that :func:`trajrep.solve` drives."""

from __future__ import annotations

import abc

import equinox as eqx
from jaxtyping import Array

from ._problem import Problem
from ._solution import Solution


class AbstractSolver(eqx.Module):
    """A method that turns a :class:`Problem` and an initial control into a :class:`Solution`.

    ``run`` must be pure and traceable: :func:`trajrep.solve` calls it inside
    ``jax.jit`` (and users may ``jax.vmap`` or differentiate it).
    """

    @abc.abstractmethod
    def run(self, problem: Problem, p0: Array) -> Solution:
        """Solve ``problem`` from the control parameters ``p0``."""
