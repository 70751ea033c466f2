r"""Small unrolled linear algebra and the one differentiable KKT solve shared by every QP path.

Everything works in the *whitened dual* form. With $H = L L^\top$ (Cholesky), $y = L^{-1} c$ and
$V = L^{-1} A^\top$, the KKT conditions of $\min \tfrac12 z^\top H z + c^\top z$ s.t. $A z \le b$
read

$$z = -L^{-\top}(y + V\lambda), \qquad A z - b = r - M\lambda, \qquad
M = V^\top V = A H^{-1} A^\top, \quad r = -V^\top y - b = A z_u - b,$$

so an active set $S$ fixes $\lambda_S = M_{SS}^{-1} r_S$, $\lambda_{\bar S} = 0$. The elastic
relaxation adds $D = I / w$ to $M$ (see `_active_set.py`).

Matrices here have at most 8 rows, so factorisations are unrolled at trace time into elementwise
operations on the leading (batch/subset) axes: XLA fuses them into a few loops, which on CPU and
GPU is much faster than a batched LAPACK/cuSOLVER call per tiny matrix, and each operation is
plainly differentiable.
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from .._linalg import backward_sub_t, cholesky_unrolled, forward_sub


def _ldl_core(get_M, get_r, m: int, rtol: float):
    r"""Unrolled $LDL^\top$ solve on entry getters; shared by both memory layouts below."""
    one = jnp.ones_like(get_M(0, 0))
    ok = jnp.ones(one.shape, dtype=bool)
    Lf: list[list[Array]] = [[None] * m for _ in range(m)]  # type: ignore[list-item]
    d: list[Array] = [None] * m  # type: ignore[list-item]
    for j in range(m):
        Mjj = get_M(j, j)
        dj = Mjj
        for p in range(j):
            dj = dj - Lf[j][p] * Lf[j][p] * d[p]
        okj = dj > rtol * Mjj
        ok = ok & okj
        d[j] = jnp.where(okj, dj, one)
        for i in range(j + 1, m):
            s = get_M(i, j)
            for p in range(j):
                s = s - Lf[i][p] * Lf[j][p] * d[p]
            Lf[i][j] = s / d[j]
    yv: list[Array] = [None] * m  # type: ignore[list-item]
    for i in range(m):
        s = get_r(i)
        for p in range(i):
            s = s - Lf[i][p] * yv[p]
        yv[i] = s
    x: list[Array] = [None] * m  # type: ignore[list-item]
    for i in reversed(range(m)):
        s = yv[i] / d[i]
        for p in range(i + 1, m):
            s = s - Lf[p][i] * x[p]
        x[i] = s
    return x, ok


def ldl_solve(
    M: Float[Array, "*batch m m"], r: Float[Array, "*batch m"], rtol: float
) -> tuple[Float[Array, "*batch m"], Bool[Array, "*batch"]]:
    r"""Solve $M x = r$ for symmetric positive semi-definite $M$ by an unrolled $L D L^\top$.

    A pivot $d_j \le$ `rtol` $\cdot M_{jj}$ marks $M$ as (numerically) singular: the rows of $A$
    in the subset are linearly dependent in the $H^{-1}$ metric ($d_j / M_{jj}$ is the squared sine
    of the angle between row $j$ and the span of the previous ones). Such a pivot is replaced by 1
    *before* dividing, so an unselected singular subset never produces an inf/NaN whose zero
    cotangent would still poison a gradient (the `jnp.where` NaN trap).

    Returns:
        `(x, ok)`: the solution and whether every pivot passed the test.
    """
    m = M.shape[-1]
    x, ok = _ldl_core(lambda i, j: M[..., i, j], lambda i: r[..., i], m, rtol)
    return jnp.stack(x, axis=-1), ok


def ldl_solve_lead(
    M: Float[Array, " m m *batch"], r: Float[Array, " m *batch"], rtol: float
) -> tuple[Float[Array, " m *batch"], Bool[Array, " *batch"]]:
    """`ldl_solve` with the matrix axes *leading* (batch axes last, contiguous: see `_select.py`)."""
    m = M.shape[0]
    x, ok = _ldl_core(lambda i, j: M[i, j], lambda i: r[i], m, rtol)
    return jnp.stack(x, axis=0), ok


def pivot_rtol(dtype) -> float:
    r"""Relative pivot threshold of `ldl_solve`: $\varepsilon^{3/4}$ (2e-12 in float64, 6e-6 in float32)."""
    return float(jnp.finfo(dtype).eps) ** 0.75


def gi_rtol(dtype) -> float:
    r"""Row-relative stopping tolerance of the dual active-set method: $10\,\varepsilon^{3/4}$.

    1.8e-11 in float64, 6.5e-5 in float32; rows are scaled by the size of their rounding error.
    """
    return 10.0 * float(jnp.finfo(dtype).eps) ** 0.75


def feas_rtol(dtype) -> float:
    r"""Relative KKT tolerance deciding feasibility/convergence: $10\sqrt{\varepsilon}$."""
    return 10.0 * float(jnp.finfo(dtype).eps) ** 0.5


class Whitened:
    r"""The problem in whitened dual form: $L$, $y = L^{-1}c$, $V = L^{-1}A^\top$, $M$, $r$.

    A plain container (built and consumed inside one trace, never a PyTree leaf).
    """

    def __init__(self, H, c, A, b):
        self.L = cholesky_unrolled(H)
        k = A.shape[0]
        self.y = forward_sub(self.L, c[:, None])[:, 0]
        if k:
            self.V = forward_sub(self.L, A.T)  # (n, k)
        else:
            self.V = jnp.zeros((H.shape[0], 0), dtype=H.dtype)
        self.M = self.V.T @ self.V
        self.r = -(self.V.T @ self.y) - b

    def z_of(self, lam: Float[Array, " k"]) -> Float[Array, " n"]:
        r"""$z = -L^{-\top}(y + V\lambda)$."""
        return backward_sub_t(self.L, -(self.y + self.V @ lam))


def masked_system(
    M: Float[Array, "*batch k k"],
    D: Float[Array, "*batch k"],
    active: Bool[Array, "*batch k"],
) -> Float[Array, "*batch k k"]:
    r"""Fixed-size system of an active set: $(M + \mathrm{diag}\,D)_{SS}$ on $S$, identity elsewhere.

    The identity rows encode $\lambda_i = 0$ for inactive rows, so one static $k \times k$ solve
    serves every active set (shapes stay static under `jit`).
    """
    k = M.shape[-1]
    eye = jnp.eye(k, dtype=M.dtype)
    both = active[..., :, None] & active[..., None, :]
    return jnp.where(both, M + D[..., :, None] * eye, eye)


def kkt_solve(
    W: Whitened, active: Bool[Array, " k"], D: Float[Array, " k"], rtol: float
) -> tuple[Float[Array, " n"], Float[Array, " k"], Bool[Array, ""]]:
    r"""The differentiable KKT solve on a given active set.

    Solves $(M_{SS} + D_S)\lambda_S = r_S$, $\lambda_{\bar S} = 0$, then $z = -L^{-\top}(y + V\lambda)$.
    `active` must be a constant of the differentiation (the caller wraps its selection in
    `jax.lax.stop_gradient`), so `jax.grad`/`jax.jvp` through this function give the exact
    derivative of the solution map on that active set: the implicit-function derivative of the
    KKT system, not a smoothing.

    Returns:
        `(z, lam, ok)` with `ok` False when the active rows are numerically dependent.
    """
    active = jax.lax.stop_gradient(active)
    Mt = masked_system(W.M, D, active)
    lam, ok = ldl_solve(Mt, jnp.where(active, W.r, 0), rtol)
    lam = jnp.where(active, lam, 0)
    return W.z_of(lam), lam, ok


def kkt_score(
    M: Float[Array, "*batch k k"],
    D: Float[Array, "*batch k"],
    r: Float[Array, "*batch k"],
    mask: Bool[Array, "*batch k"],
    active: Bool[Array, "*batch k"],
    lam: Float[Array, "*batch k"],
) -> Float[Array, "*batch"]:
    r"""Largest KKT violation of a candidate $(\lambda, S)$, in units of the row residuals.

    $\max\big(\max_{i\in S} -\lambda_i (M_{ii} + D_i),\ \max_{i\in\text{mask}} (r - (M + D)\lambda)_i,
    \ 0\big)$. The dual part is scaled by the diagonal so both parts are residuals of the rows
    ($\lambda_i M_{ii}$ is how far row $i$ moves the residual), which makes one tolerance serve both.
    """
    diag = jnp.diagonal(M, axis1=-2, axis2=-1) + D
    res = r - jnp.einsum("...ij,...j->...i", M, lam) - D * lam
    zero = jnp.zeros_like(r[..., 0])
    dual = jnp.max(jnp.where(active, -lam * diag, -jnp.inf), axis=-1, initial=-jnp.inf)
    primal = jnp.max(jnp.where(mask, res, -jnp.inf), axis=-1, initial=-jnp.inf)
    return jnp.maximum(jnp.maximum(dual, primal), zero)


def residual_scale(r: Float[Array, " k"], mask: Bool[Array, " k"]) -> Float[Array, ""]:
    r"""$1 + \max_{i \in \text{mask}} |r_i|$: the scale of the row residuals for relative tolerances."""
    return 1 + jnp.max(jnp.where(mask, jnp.abs(r), 0), initial=0)
