r"""Common interface of the QP layer: problem form, solution, status and validation.

Every controller of the library poses one small dense QP,

$$\min_z\ \tfrac12 z^\top H z + c^\top z \quad\text{s.t.}\quad A z \le b,$$

with $H$ symmetric positive definite (slack variables always carry a positive weight), $n \le 6$
decision variables and $k \lesssim 8$ rows. Rows that do not exist are switched off with a boolean
`row_mask` so that every shape stays static under `jit`/`vmap`.
"""

import abc
import functools

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float


class QPStatus(eqx.Enumeration):
    """Outcome of a QP solve, carried as data (STYLE.md §6): infeasibility is not an exception."""

    solved = "The QP was solved: the returned point satisfies its KKT conditions."
    relaxed = (
        "The QP had no feasible point; the documented relaxation of the solver was solved instead "
        "and `violation` reports how far the original rows are violated."
    )
    max_iter = (
        "The iterative path did not reach its tolerance within its iteration budget."
    )


class QPSolution(eqx.Module):
    r"""Solution of $\min \tfrac12 z^\top H z + c^\top z$ s.t. $A z \le b$.

    Attributes:
        z: The minimiser (of the relaxed problem when `status` is `relaxed`).
        multipliers: $\lambda \ge 0$ of the rows, so that $H z + c + A^\top \lambda = 0$; zero for
            masked rows. They are those of the relaxed problem when `status` is `relaxed`.
        status: A `QPStatus` item (an array-backed leaf, so it batches under `vmap`).
        violation: $\max(0, \max_i (A z - b)_i)$ over the rows that exist; zero when solved.
    """

    z: Float[Array, " n"]
    multipliers: Float[Array, " k"]
    status: QPStatus
    violation: Float[Array, ""]


class AbstractQPSolver(eqx.Module):
    """A solver of the dense inequality-constrained QP used by every controller."""

    @abc.abstractmethod
    def solve(
        self,
        H: Float[Array, "n n"],
        c: Float[Array, " n"],
        A: Float[Array, "k n"],
        b: Float[Array, " k"],
        row_mask: Bool[Array, " k"] | None = None,
    ) -> QPSolution:
        r"""Solve $\min \tfrac12 z^\top H z + c^\top z$ s.t. $A z \le b$ on the rows in `row_mask`.

        Args:
            H: Symmetric positive definite Hessian.
            c: Linear cost.
            A: Constraint matrix, one row per constraint.
            b: Right-hand side; a row with $b_i = +\infty$ is treated as absent.
            row_mask: `False` where a row does not exist; `None` means every row exists.

        Returns:
            A `QPSolution`.
        """


def _shape_str(shape: tuple[int, ...]) -> str:
    return "(" + ", ".join(str(s) for s in shape) + (",)" if len(shape) == 1 else ")")


def check_qp_shapes(
    H: ArrayLike, c: ArrayLike, A: ArrayLike, b: ArrayLike, row_mask
) -> None:
    """Raise `ValueError` naming the argument whose shape does not fit the problem form.

    This runs at the Python level (shapes are static, also under `jit` and inside `vmap`), so a
    malformed problem fails before anything is traced.
    """
    H_shape, c_shape = np.shape(H), np.shape(c)
    if len(H_shape) != 2 or H_shape[0] != H_shape[1]:
        raise ValueError(
            f"`H` must be a square matrix of shape (n, n), got {_shape_str(H_shape)}."
        )
    n = H_shape[0]
    if n == 0:
        raise ValueError(
            "`H` must have at least one decision variable, got shape (0, 0)."
        )
    if c_shape != (n,):
        raise ValueError(
            f"`c` must have shape ({n},) to match `H`, got {_shape_str(c_shape)}."
        )
    A_shape = np.shape(A)
    if len(A_shape) != 2 or A_shape[1] != n:
        raise ValueError(
            f"`A` must have shape (k, {n}) to match `H`, got {_shape_str(A_shape)}."
        )
    k = A_shape[0]
    if np.shape(b) != (k,):
        raise ValueError(
            f"`b` must have shape ({k},) to match `A`, got {_shape_str(np.shape(b))}."
        )
    if row_mask is not None and np.shape(row_mask) != (k,):
        raise ValueError(
            f"`row_mask` must have shape ({k},) to match `A`, got {_shape_str(np.shape(row_mask))}."
        )


def prepare_problem(H, c, A, b, row_mask):
    """Cast to one floating dtype and fold the mask into the data.

    Returns `(H, c, A, b, mask)` where masked rows have $A_i = 0$, $b_i = 0$: a masked row may hold
    anything (NaN, inf) and, because it is removed with `where` (a select, not a product), neither
    its value nor its gradient can leak into the solution.
    """
    check_qp_shapes(H, c, A, b, row_mask)
    dtypes = [jnp.asarray(x).dtype for x in (H, c, A, b)]
    dtype = functools.reduce(jnp.promote_types, dtypes)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.asarray(0.0).dtype  # default float of the current x64 setting
    H, c, A, b = (jnp.asarray(x, dtype=dtype) for x in (H, c, A, b))
    k = A.shape[0]
    mask = (
        jnp.ones((k,), dtype=bool)
        if row_mask is None
        else jnp.asarray(row_mask, dtype=bool)
    )
    # b_i = +inf is the natural way to write "no bound"; such a row can never be active.
    mask = mask & (b < jnp.inf)
    A = jnp.where(mask[:, None], A, 0)
    b = jnp.where(mask, b, 0)
    # Only the symmetric part of H enters the objective; symmetrising keeps the KKT solve (and its
    # derivative w.r.t. H) consistent with that.
    H = 0.5 * (H + H.T)
    return H, c, A, b, mask


def violation_of(A, b, mask, z) -> Float[Array, ""]:
    r"""$\max(0, \max_{i \in \text{mask}} (A z - b)_i)$."""
    res = jnp.where(mask, A @ z - b, 0)
    return jnp.maximum(jnp.max(res, initial=0), 0)
