"""The solvers of the tracking problem, one file per method.

* ``_base.py``: :class:`AbstractSolver`, what :func:`trajrep.solve` asks of a method.
* ``_iterate.py``: the iterative protocol (``init`` / ``step`` / ``terminate`` /
  ``postprocess`` over a named state) and the one driver that runs it.
* ``_lq_model.py``: the Gauss-Newton (LQ) model of the discrete problem, shared by
  the Riccati solvers.
* ``theta_flow.py``: the paper's θ-flow (13) (diffrax owns its loop).
* ``rosenbrock.py``: its linearly implicit θ integrator (a diffrax solver).
* ``gauss_newton.py``: Gauss-Newton and Levenberg-Marquardt (single shooting).
* ``multiple_shooting.py``: lifted Gauss-Newton / SQP with a filter.
* ``interior_point.py``: primal-dual interior point on the lifted problem with
  constraints (bounds, obstacles, path inequalities, a goal pose).
* ``optax_minimiser.py``: optax optimisers (L-BFGS, Adam) in the L2 geometry.
"""

from ._base import AbstractSolver as AbstractSolver
from ._iterate import AbstractIterativeSolver as AbstractIterativeSolver
from ._iterate import Report as Report
from .gauss_newton import GaussNewton as GaussNewton
from .gauss_newton import LevenbergMarquardt as LevenbergMarquardt
from .interior_point import InteriorPoint as InteriorPoint
from .interior_point import PrimalDual as PrimalDual
from .interior_point import Scaling as Scaling
from .multiple_shooting import MultipleShooting as MultipleShooting
from .optax_minimiser import OptaxMinimiser as OptaxMinimiser
from .rosenbrock import RosenbrockW as RosenbrockW
from .theta_flow import ThetaFlow as ThetaFlow
