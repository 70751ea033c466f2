"""Certificates: CARE, (robust) CLFs, CBF rows and the pointwise min-norm control."""

from ._barriers import (
    AbstractLyapunov as AbstractLyapunov,
    Barrier as Barrier,
    Lyapunov as Lyapunov,
    TrackingCLF as TrackingCLF,
    cubic_class_k as cubic_class_k,
    linear_class_k as linear_class_k,
)
from ._cbf import (
    control_bound_rows as control_bound_rows,
    ecbf_gains_from_poles as ecbf_gains_from_poles,
    ecbf_lie_derivatives as ecbf_lie_derivatives,
    exponential_cbf_row as exponential_cbf_row,
    lie_derivatives as lie_derivatives,
    pad_columns as pad_columns,
    robust_input_disturbance_rows as robust_input_disturbance_rows,
    virtual_input_bounds as virtual_input_bounds,
    zcbf_row as zcbf_row,
)
from ._clf import (
    RESCLF as RESCLF,
    AbstractCLF as AbstractCLF,
    QuadraticCLF as QuadraticCLF,
    clf_row_standard as clf_row_standard,
    quadratic_clf as quadratic_clf,
    rapid_exponential_clf as rapid_exponential_clf,
    rclf_row as rclf_row,
    robust_term_norm as robust_term_norm,
)
from ._pwmnc import pwmnc as pwmnc
from ._riccati import (
    care_integrator_chain as care_integrator_chain,
    care_residual as care_residual,
    integrator_chain as integrator_chain,
    rapid_exponential_scaling as rapid_exponential_scaling,
    solve_care as solve_care,
)

__all__ = [
    "AbstractCLF",
    "AbstractLyapunov",
    "Barrier",
    "Lyapunov",
    "TrackingCLF",
    "cubic_class_k",
    "linear_class_k",
    "QuadraticCLF",
    "RESCLF",
    "care_integrator_chain",
    "care_residual",
    "clf_row_standard",
    "control_bound_rows",
    "ecbf_gains_from_poles",
    "ecbf_lie_derivatives",
    "exponential_cbf_row",
    "robust_input_disturbance_rows",
    "integrator_chain",
    "lie_derivatives",
    "pad_columns",
    "pwmnc",
    "quadratic_clf",
    "rapid_exponential_clf",
    "rapid_exponential_scaling",
    "rclf_row",
    "robust_term_norm",
    "solve_care",
    "virtual_input_bounds",
    "zcbf_row",
]
