"""Controllers: each one pure, with gains as traced leaves (vmappable, differentiable)."""

from ._backstepping import (
    BacksteppingTVRQP as BacksteppingTVRQP,
    RBFNetworks as RBFNetworks,
    StrictFeedbackModel as StrictFeedbackModel,
    kernel_barrier_gain as kernel_barrier_gain,
    random_networks as random_networks,
    to_x as to_x,
    to_z as to_z,
)
from ._base import AbstractController as AbstractController, Diagnostics as Diagnostics
from ._fcl_qp_clbf import (
    FCLQPCLBF as FCLQPCLBF,
    FCLState as FCLState,
    ParameterErrorBound as ParameterErrorBound,
    estimates_from_theta as estimates_from_theta,
    lyapunov_w as lyapunov_w,
    theorem7_rate as theorem7_rate,
    theta_from_estimates as theta_from_estimates,
)
from ._qp_arclbf import QPARCLBF as QPARCLBF
from ._qp_arclf import QPARCLF as QPARCLF, cl_lyapunov as cl_lyapunov
from ._presets import ARCLFLayer as ARCLFLayer, FCLLayer as FCLLayer, fcl_qp_clbf as fcl_qp_clbf, qp_arclf as qp_arclf, qp_clf as qp_clf
from ._qp_clbf_fl import QPCLBFFL as QPCLBFFL, linearising_coordinates as linearising_coordinates
from ._qp_controller import (
    AbstractLayer as AbstractLayer,
    AbstractNominal as AbstractNominal,
    ChainFeedforward as ChainFeedforward,
    ChainInputWeight as ChainInputWeight,
    ConcurrentLearning as ConcurrentLearning,
    NominalFunction as NominalFunction,
    QPController as QPController,
)
from ._qp_irclf import QPIRCLF as QPIRCLF, ActiveSpaceState as ActiveSpaceState, error_state_clf as error_state_clf
from ._qp_rclf import QPRCLF as QPRCLF, AdaptiveQPRCLF as AdaptiveQPRCLF
from ._robust_gain_layer import RobustGainAdaptation as RobustGainAdaptation, RobustGainState as RobustGainState
from ._siso_clf_baselines import QPCLBF as QPCLBF, QPCLF as QPCLF
from ._smoother_cl_qp_clbf import CLDiscreteState as CLDiscreteState, SmootherCLQPCLBF as SmootherCLQPCLBF
