"""The paper's two test-bed systems, and the car with one trailer of the planning problems."""

from ._rrbar import RRbarManipulator as RRbarManipulator
from ._trailer_car import TrailerCar as TrailerCar
from ._unicycle import Unicycle as Unicycle
