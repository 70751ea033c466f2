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
    """Outcome of a QP solve, carried as data (STYLE.md §6): infeasibility is not an exception.

    The integer codes (`._value`) are stable: 0 solved, 1 relaxed, 2 max_iter, 3 inaccurate,
    4 invalid_input. Every status comes with finite `z`, `multipliers` and `violation`.
    """

    solved = (
        "The QP was solved: the returned point passed the scaled KKT check (primal feasibility, "
        "stationarity, multiplier signs and complementarity, each relative to the magnitudes of "
        "the problem, `scaled_kkt_residual`)."
    )
    relaxed = (
        "The QP has no feasible point (a Farkas certificate was checked in the original "
        "coordinates); the documented relaxation of the solver was solved instead and "
        "`violation` reports how far the original rows are violated."
    )
    max_iter = (
        "The iterative path did not converge within its iteration budget (the returned point "
        "failed the KKT check)."
    )
    inaccurate = (
        "A point was computed but failed the scaled KKT check even after one step of iterative "
        "refinement (ill-conditioning beyond the dtype), or an infeasibility could not be "
        "certified; the point is the best one found (zeros if it overflowed)."
    )
    invalid_input = (
        "The problem is not one the solver accepts: a NaN or infinite entry in an existing row "
        "or in H/c (b = +inf, an absent row, excepted; b = -inf is a row that can never hold), "
        "or H not positive definite in its dtype. z, multipliers and violation are zeros."
    )


class QPSolution(eqx.Module):
    r"""Solution of $\min \tfrac12 z^\top H z + c^\top z$ s.t. $A z \le b$.

    Attributes:
        z: The minimiser (of the relaxed problem when `status` is `relaxed`; zeros when
            `invalid_input`).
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
            b: Right-hand side; a row with $b_i = +\infty$ is treated as absent, one with
                $b_i = -\infty$ makes the problem `invalid_input`.
            row_mask: `False` where a row does not exist; `None` means every row exists.

        Returns:
            A `QPSolution`, always finite; see `QPStatus` for what each status guarantees.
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
    r"""Cast to one floating dtype, fold the mask into the data and test the data for finiteness.

    Returns `(H, c, A, b, mask, finite)` where masked rows have $A_i = 0$, $b_i = 0$: a masked
    row may hold anything (NaN, inf) and, because it is removed with `where` (a select, not a
    product), neither its value nor its gradient can leak into the solution. A row with
    $b_i = +\infty$ is absent (so its $A_i$ may hold anything too). `finite` is False when $H$,
    $c$ or an existing row holds a NaN or an infinity, or when an existing row has
    $b_i = -\infty$ (it can never hold, by an infinite margin, so no relaxation is finite);
    the returned data are then replaced by a harmless problem ($H = I$, the rest zero) that
    the caller solves only to keep shapes static, and reports as `invalid_input`.
    """
    check_qp_shapes(H, c, A, b, row_mask)
    dtypes = [jnp.asarray(x).dtype for x in (H, c, A, b)]
    dtype = functools.reduce(jnp.promote_types, dtypes)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.asarray(0.0).dtype  # default float of the current x64 setting
    H, c, A, b = (jnp.asarray(x, dtype=dtype) for x in (H, c, A, b))
    k = A.shape[0]
    exists = (
        jnp.ones((k,), dtype=bool)
        if row_mask is None
        else jnp.asarray(row_mask, dtype=bool)
    )
    # b_i = +inf is the natural way to write "no bound"; such a row can never be active.
    mask = exists & (b != jnp.inf)
    finite = (
        jnp.all(jnp.isfinite(H))
        & jnp.all(jnp.isfinite(c))
        & jnp.all(jnp.where(mask[:, None], jnp.isfinite(A), True))
        & jnp.all(jnp.where(mask, jnp.isfinite(b), True))
    )
    A = jnp.where(mask[:, None] & finite, A, 0)
    b = jnp.where(mask & finite, b, 0)
    c = jnp.where(finite, c, 0)
    H = jnp.where(finite, H, jnp.eye(H.shape[0], dtype=dtype))
    # Only the symmetric part of H enters the objective; symmetrising keeps the KKT solve (and its
    # derivative w.r.t. H) consistent with that.
    H = 0.5 * (H + H.T)
    return H, c, A, b, mask, finite


def guard_solution(sol: QPSolution, invalid) -> QPSolution:
    """Zeros and `invalid_input` where `invalid`; zeros and `inaccurate` where anything overflowed.

    The last line of every solver: whatever happened inside, what leaves is finite.
    """
    finite_out = (
        jnp.all(jnp.isfinite(sol.z))
        & jnp.all(jnp.isfinite(sol.multipliers))
        & jnp.isfinite(sol.violation)
    )
    bad = invalid | ~finite_out
    status = QPStatus.where(
        invalid,
        QPStatus.invalid_input,
        QPStatus.where(finite_out, sol.status, QPStatus.inaccurate),
    )
    return QPSolution(
        z=jnp.where(bad, jnp.zeros_like(sol.z), sol.z),
        multipliers=jnp.where(bad, jnp.zeros_like(sol.multipliers), sol.multipliers),
        status=status,
        violation=jnp.where(bad, jnp.zeros_like(sol.violation), sol.violation),
    )


def violation_of(A, b, mask, z) -> Float[Array, ""]:
    r"""$\max(0, \max_{i \in \text{mask}} (A z - b)_i)$."""
    res = jnp.where(mask, A @ z - b, 0)
    return jnp.maximum(jnp.max(res, initial=0), 0)
