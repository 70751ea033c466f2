"""Plants of the thesis: each one a pure `equinox.Module` with traced parameters."""

from ._base import AbstractPlant as AbstractPlant, AbstractSecondOrderPlant as AbstractSecondOrderPlant
from ._pendulum import InvertedPendulum as InvertedPendulum
