"""Solvers of the tracking problem besides the paper's θ-flow."""

from .first_order import OptaxMinimiser as OptaxMinimiser
from .gauss_newton import GaussNewton as GaussNewton
from .gauss_newton import LevenbergMarquardt as LevenbergMarquardt
from .multiple_shooting import MultipleShooting as MultipleShooting
