"""Plants of the thesis: each one a pure `equinox.Module` with traced parameters."""

from ._base import AbstractPlant as AbstractPlant, AbstractSecondOrderPlant as AbstractSecondOrderPlant
from ._control_affine import (
    ControlAffinePlant as ControlAffinePlant,
    control_affine_view as control_affine_view,
    euler_lagrange as euler_lagrange,
)
from ._crane import HoistingCrane as HoistingCrane, OverheadCrane as OverheadCrane
from ._flexible_joint import (
    AbstractSeriesElasticChain as AbstractSeriesElasticChain,
    DoubleFlexibleJoint as DoubleFlexibleJoint,
    FlexibleJoint as FlexibleJoint,
)
from ._foot_leg import FootLeg as FootLeg
from ._mass_damper import AbstractIsolatedPlant as AbstractIsolatedPlant, MassDamper as MassDamper
from ._pendulum import InvertedPendulum as InvertedPendulum
from ._underactuated import AbstractUnderactuatedPlant as AbstractUnderactuatedPlant
from ._underwater_vehicle import UnderwaterVehicle as UnderwaterVehicle
