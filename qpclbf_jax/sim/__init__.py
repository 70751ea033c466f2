"""The closed loop: `simulate`, its metrics, references and disturbances."""

from ._metrics import Metrics as Metrics, rmse as rmse
from ._signals import (
    AbstractDisturbance as AbstractDisturbance,
    AbstractReference as AbstractReference,
    ConstantReference as ConstantReference,
    GaussianNoise as GaussianNoise,
    NoDisturbance as NoDisturbance,
    RectangularPush as RectangularPush,
    SinusoidDisturbance as SinusoidDisturbance,
    SinusoidReference as SinusoidReference,
    SumDisturbance as SumDisturbance,
)
from ._simulate import Trajectory as Trajectory, simulate as simulate
from ._solvers import RK4 as RK4
