"""State estimators: the kinematic Kalman filter and its fixed-point smoother."""

from ._kalman import (
    KalmanState as KalmanState,
    KinematicKalmanFilter as KinematicKalmanFilter,
    SignalSmoother as SignalSmoother,
    SmootherState as SmootherState,
)
