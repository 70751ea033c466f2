"""Adaptive laws and their shared pieces (history stack, projection)."""

from ._concurrent_learning import ConcurrentLearning as ConcurrentLearning
from ._filtered_cl import (
    FilteredConcurrentLearning as FilteredConcurrentLearning,
    FilterState as FilterState,
    adaptation_gain as adaptation_gain,
)
from ._history_stack import HistoryStack as HistoryStack, PredictionErrorGate as PredictionErrorGate
from ._projection import projection as projection, projection_function as projection_function
from ._robust_gain import AdaptiveRobustGain as AdaptiveRobustGain
