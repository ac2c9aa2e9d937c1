"""trajrep: trajectory reproduction and tracking for nonholonomic systems.

The Jacobian pseudo-inverse θ-flow of the endogenous configuration space
approach, in JAX. One entry point, :func:`solve`, returning a
:class:`Solution` pytree.
"""

from importlib.metadata import PackageNotFoundError, version

from . import paper as paper
from . import planning as planning
from . import systems as systems
from ._app import setup_application as setup_application
from ._batch import best_index as best_index
from ._batch import solve_batch as solve_batch
from ._batch import take as take
from ._cache import enable_compilation_cache as enable_compilation_cache
from ._certificate import Certificate as Certificate
from ._certificate import certify as certify
from ._constraints import AbstractObstacle as AbstractObstacle
from ._constraints import Box as Box
from ._constraints import Circle as Circle
from ._constraints import Constraints as Constraints
from ._control import AbstractControl as AbstractControl
from ._control import FourierControl as FourierControl
from ._control import LegendreControl as LegendreControl
from ._control import SampledControl as SampledControl
from ._ecsa import BoxedControl as BoxedControl
from ._ecsa import ExtendedSystem as ExtendedSystem
from ._ecsa import ExtendedTaskMap as ExtendedTaskMap
from ._ecsa import extend_problem as extend_problem
from ._grid import TimeGrid as TimeGrid
from ._implicit import implicit_solve as implicit_solve
from ._integrate import RK4 as RK4
from ._integrate import AbstractIntegrator as AbstractIntegrator
from ._integrate import ClassicalRK4 as ClassicalRK4
from ._integrate import DiffraxIntegrator as DiffraxIntegrator
from ._io import load_metadata as load_metadata
from ._io import load_solution as load_solution
from ._io import save_solution as save_solution
from ._jacobian import Linearisation as Linearisation
from ._jacobian import alpha as alpha
from ._jacobian import apply_jacobian as apply_jacobian
from ._jacobian import linearise as linearise
from ._jacobian import paper_pseudo_inverse as paper_pseudo_inverse
from ._jacobian import pseudo_inverse as pseudo_inverse
from ._multistart import multistart as multistart
from ._problem import Problem as Problem
from ._sharding import batch_mesh as batch_mesh
from ._sharding import solve_sharded as solve_sharded
from ._solution import Solution as Solution
from ._solution import Status as Status
from ._solution import StopReason as StopReason
from ._solve import solve as solve
from ._solver import AbstractIterativeSolver as AbstractIterativeSolver
from ._solver import AbstractSolver as AbstractSolver
from ._solver import GaussNewton as GaussNewton
from ._solver import InteriorPoint as InteriorPoint
from ._solver import LevenbergMarquardt as LevenbergMarquardt
from ._solver import MultipleShooting as MultipleShooting
from ._solver import OptaxMinimiser as OptaxMinimiser
from ._solver import PrimalDual as PrimalDual
from ._solver import Report as Report
from ._solver import RosenbrockW as RosenbrockW
from ._solver import Scaling as Scaling
from ._solver import ThetaFlow as ThetaFlow
from ._system import ControlAffineSystem as ControlAffineSystem
from ._system import FunctionSystem as FunctionSystem
from ._task import AbstractTaskMap as AbstractTaskMap
from ._task import ScalarTaskMap as ScalarTaskMap
from ._task import VectorTaskMap as VectorTaskMap

try:
    __version__ = version("trajrep")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0"
