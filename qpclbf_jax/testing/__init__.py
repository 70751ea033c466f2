"""Independent references used by the tests and benchmarks (NumPy, no JAX)."""

from ._numpy_ch2 import (
    care_double_integrator as care_double_integrator,
    numpy_arclf_loop as numpy_arclf_loop,
    numpy_baseline_loop as numpy_baseline_loop,
)
