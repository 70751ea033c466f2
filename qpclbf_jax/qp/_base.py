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
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from .._linalg import max_last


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


def power_of_two(e: Array, dtype) -> Array:
    r"""$2^{e}$ for an integer array $e$, built from its bits (exact; `e` must lie in the normal range of `dtype`).

    `jnp.exp2` is not exact on integers (it rounds through `exp`), and `jnp.ldexp` is a dozen
    operations; the exponent field written directly is one shift and one bitcast.
    """
    info = jnp.finfo(dtype)
    bits, mant = (jnp.int64, 52) if info.bits == 64 else (jnp.int32, 23)
    bias = info.maxexp - 1
    return jax.lax.bitcast_convert_type((e.astype(bits) + bias) << mant, dtype)


def _float_bits(dtype):
    """(integer type of the same width, mantissa bits, exponent bias) of a float dtype."""
    return (jnp.int64, 52, 1023) if jnp.finfo(dtype).bits == 64 else (jnp.int32, 23, 127)


def frexp_exponent(x: Array) -> Array:
    r"""The exponent of `jnp.frexp` for finite $x \ge 0$ ($x = m 2^e$, $m \in [\tfrac12, 1)$; $e = 0$ at $x = 0$), from the bits.

    Three integer operations on a normal number (a subnormal is first brought into the normal range
    by an exact power of two). `jnp.frexp` handles the signs, infinities and NaNs as well, about 25
    operations; under `vmap` XLA copies the row scales of `EquilibratedRows` into every kernel that
    reads them, so their length counts several times over.
    """
    ibits, mant, bias = _float_bits(x.dtype)
    tiny = jnp.finfo(x.dtype).tiny
    sub = x < tiny
    xn = jnp.where(sub, x * power_of_two(jnp.asarray(mant, jnp.int32), x.dtype), x)
    e = (jax.lax.bitcast_convert_type(xn, ibits) >> mant) - (bias - 1)
    e = e - jnp.where(sub, mant, 0)
    return jnp.where(x == 0, 0, e).astype(jnp.int32)


def round_log2_exponent(x: Array) -> Array:
    r"""$k$ with $x\,2^{-k} \in [2^{-1/2}, 2^{1/2})$ for a finite normal $x > 0$ ($\sqrt{\tfrac12}$ as rounded), from the bits.

    The same as `e - (m < sqrt(0.5))` with `m, e = jnp.frexp(x)`: the IEEE exponent, plus one when the
    significand is at least that of $\sqrt 2$ (positive floats order as their bit patterns).
    """
    ibits, mant, bias = _float_bits(x.dtype)
    bits = jax.lax.bitcast_convert_type(x, ibits)
    low = (1 << mant) - 1
    sqrt2 = int(np.sqrt(np.array(2.0, x.dtype)).view(np.dtype(ibits))) & low
    return ((bits >> mant) - bias + ((bits & low) >= sqrt2).astype(ibits)).astype(jnp.int32)


class EquilibratedRows:
    r"""The rows scaled by powers of two: $\tilde a_i = 2^{-k_i} a_i$, $\tilde b_i = 2^{-k_i} b_i$, $k_i = \mathrm{round}(\log_2 \lVert a_i\rVert)$.

    The solvers' internal tolerances (the dual method's row scale $1 + |b_i| + \ldots$, the
    residual scale $1 + \max|r|$) and the conditioning of $M = AH^{-1}A^\top$ are not invariant
    to the scale of a row, so a well-posed problem whose rows are tiny or huge against $H$ came
    back `inaccurate`. The solve therefore works on rows of norm in $[2^{-1/2}, 2^{1/2})$ and
    returns $\lambda_i = 2^{-k_i}\tilde\lambda_i$. A power of two changes only the exponent, so the
    scaled data, every product $\tilde a_{ij}\tilde\lambda_i = a_{ij}\lambda_i$ and the unrolled
    factorisations of $\tilde M = D M D$ are exact images of the unscaled ones (no new rounding):
    on well-scaled problems the point, the active set and the multipliers are those of the
    unscaled solve, to the last bit unless the selection breaks a tie differently.

    The factors are constants of the differentiation (`stop_gradient`): the solution map does not
    depend on them, so its derivative with them held fixed is the exact derivative.

    $k_i = 0$ for masked and zero rows. The exponents are clipped so that $2^{\pm k_i}$ stays a
    normal number and so that $|\tilde b_i|$ cannot overflow (a row with $|b_i|/\lVert a_i\rVert$
    beyond the dtype's range is scaled less). The relaxation keeps the user's weights: the penalty
    $\tfrac w2 (a_i z - b_i)_+^2$ is $\tfrac{w 4^{k_i}}2 (\tilde a_i z - \tilde b_i)_+^2$, so the
    scaled solve uses the per-row weights `relax_weights(w)` $= w\,4^{k_i}$ (exponents capped at
    $\pm\tfrac34$ of the dtype's range, i.e. exact for rows of norm within $2^{\pm 384}$ in float64 and
    $2^{\pm 48}$ in float32; beyond that the relaxation of an *infeasible* problem weighs those
    rows less or more than `relax_weight`, and only then).

    A plain container built and consumed inside one trace, like `Whitened`.
    """

    def __init__(self, A: Float[Array, "k n"], b: Float[Array, " k"], mask: Bool[Array, " k"]):
        sg = jax.lax.stop_gradient
        dtype = A.dtype
        info = jnp.finfo(dtype)
        self.A, self.b = A, b
        A0, b0 = sg(A), sg(b)
        # The norm from rows brought to a maximum entry in [0.5, 1) first, so it cannot overflow or
        # underflow; round(log2 |a|) from the exponent and mantissa of that norm (bit operations).
        # (Elementwise chains, not reductions: see `qpclbf_jax._linalg.max_last`.)
        amax = max_last(jnp.abs(A0), 0)
        scaled = mask & (amax > 0) & jnp.isfinite(amax)
        lo, hi = 1 - info.maxexp, -info.minexp  # 2^{-e} is a normal number for e in [lo, hi]
        e_max = frexp_exponent(jnp.where(scaled, amax, 1))
        e_max = jnp.clip(e_max, lo, hi)
        An = A0 * power_of_two(-e_max, dtype)[:, None]
        sq = functools.reduce(jnp.add, [An[:, j] * An[:, j] for j in range(A.shape[1])])
        # The largest entry of An is in [1/2, 1), so sq is in [1/4, n): the norm is a normal number.
        k = e_max + round_log2_exponent(jnp.sqrt(jnp.where(scaled, sq, 1)))
        # |b_i| 2^{-k_i} below 2^{maxexp-2}: never an overflow made by the scaling itself.
        e_b = frexp_exponent(jnp.where(scaled, jnp.abs(b0), 0))
        k = jnp.maximum(k, e_b - (info.maxexp - 2))
        k = jnp.where(scaled, jnp.clip(k, lo, hi), 0)
        self.k = k
        # 2^{-k_i} = 2 / 2^{k_i+1} (exact; 2^{k_i+1} is normal for k_i in [lo, hi], 2^{k_i} may not be). XLA copies
        # cheap elementwise producers into each kernel that reads them, and under vmap the scales are read by
        # most kernels of the solve; it does not copy a division, so written as one the scales are computed
        # once: with f = power_of_two(-k) the vmapped solve took 1.15-1.35x longer at 1x2 and 2x4.
        self.f = 2 / power_of_two(k + 1, dtype)
        self.A_s = A * self.f[:, None]
        self.b_s = b * self.f
        cap = (3 * (info.maxexp - 1)) // 4
        self._k2 = jnp.clip(2 * k, -cap, cap)

    def multipliers(self, lam_s: Float[Array, " k"]) -> Float[Array, " k"]:
        r"""The user's multipliers $\lambda_i = 2^{-k_i}\tilde\lambda_i$ (so $A^\top\lambda = \tilde A^\top\tilde\lambda$)."""
        return lam_s * self.f

    def relax_weights(self, w: Float[Array, ""]) -> Float[Array, " k"]:
        r"""Per-row relaxation weights of the scaled rows, $w\,4^{k_i}$ (see the class)."""
        return w * power_of_two(self._k2, self.A.dtype)

    def relax_diag(self, w: Float[Array, ""]) -> Float[Array, " k"]:
        r"""$D_i = 1/(w\,4^{k_i})$, the diagonal the relaxation adds to $\tilde M$."""
        return power_of_two(-self._k2, self.A.dtype) / w
