"""Adaptive laws and their shared pieces (history stack, projection)."""

from ._history_stack import HistoryStack as HistoryStack
from ._projection import projection as projection, projection_function as projection_function
