"""Independent references used by the tests and benchmarks.

NumPy per-step loops, and two hand-written JAX formulations (`straight_line_arclf_surface_cost`, and
`straight_line_clf_surface` for the baseline QP-CLF) that share no code with the library.
"""

from ._numpy_ch2 import (
    care_double_integrator as care_double_integrator,
    numpy_arclf_loop as numpy_arclf_loop,
    numpy_baseline_loop as numpy_baseline_loop,
)
from ._straight_line_arclf import straight_line_arclf_surface_cost as straight_line_arclf_surface_cost
from ._straight_line_clf import straight_line_clf_surface as straight_line_clf_surface
