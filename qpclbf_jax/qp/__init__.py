r"""Small dense QPs $\min \tfrac12 z^\top H z + c^\top z$ s.t. $Az \le b$: exact, batched, differentiable."""

from ._active_set import ActiveSetQP as ActiveSetQP
from ._base import (
    AbstractQPSolver as AbstractQPSolver,
    QPSolution as QPSolution,
    QPStatus as QPStatus,
)
from ._closed_form import (
    intersect_bounds as intersect_bounds,
    intersect_intervals as intersect_intervals,
    scalar_slack_standard_form as scalar_slack_standard_form,
    solve_scalar_slack_qp as solve_scalar_slack_qp,
)
from ._projected_gradient import ProjectedGradientQP as ProjectedGradientQP
from ._solve import solve_qp as solve_qp

__all__ = [
    "AbstractQPSolver",
    "ActiveSetQP",
    "ProjectedGradientQP",
    "QPSolution",
    "QPStatus",
    "intersect_bounds",
    "intersect_intervals",
    "scalar_slack_standard_form",
    "solve_qp",
    "solve_scalar_slack_qp",
]
