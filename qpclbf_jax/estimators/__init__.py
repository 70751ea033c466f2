"""State estimators: the kinematic Kalman filter and its fixed-point smoother; an acceleration oracle for Theorem 4 (not for deployment)."""

from ._kalman import (
    KalmanState as KalmanState,
    KinematicKalmanFilter as KinematicKalmanFilter,
    SignalSmoother as SignalSmoother,
    SmootherState as SmootherState,
)
from ._oracle import ExactAccelerations as ExactAccelerations
