"""The paper's two test-bed systems."""

from ._rrbar import RRbarManipulator as RRbarManipulator
from ._unicycle import Unicycle as Unicycle
