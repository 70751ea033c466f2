"""`solve_qp`: the entry point every controller calls."""

from jaxtyping import ArrayLike, Bool, Float

from ._active_set import ActiveSetQP
from ._base import AbstractQPSolver, QPSolution, check_qp_shapes


def solve_qp(
    H: Float[ArrayLike, "n n"],
    c: Float[ArrayLike, " n"],
    A: Float[ArrayLike, "k n"],
    b: Float[ArrayLike, " k"],
    row_mask: Bool[ArrayLike, " k"] | None = None,
    *,
    solver: AbstractQPSolver | None = None,
) -> QPSolution:
    r"""Solve $\min_z \tfrac12 z^\top H z + c^\top z$ s.t. $A z \le b$ (rows where `row_mask`).

    Args:
        H: Symmetric positive definite Hessian, shape `(n, n)`.
        c: Linear cost, shape `(n,)`.
        A: Constraint matrix, shape `(k, n)`.
        b: Right-hand side, shape `(k,)`; a row with $b_i = +\infty$ is absent.
        row_mask: Boolean `(k,)`, `False` where a row does not exist; `None` keeps every row.
        solver: The solver; `None` means `ActiveSetQP()` (exact).

    Returns:
        A `QPSolution` (`z`, `multipliers`, `status`, `violation`).

    Raises:
        ValueError: If a shape does not fit the problem form; the message names the argument.
    """
    check_qp_shapes(H, c, A, b, row_mask)
    if solver is None:
        solver = ActiveSetQP()
    return solver.solve(H, c, A, b, row_mask)
