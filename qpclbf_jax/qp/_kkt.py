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

import functools

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from .._linalg import backward_sub_t, forward_sub, matvec, max_last


def _ldl_factor(get_M, m: int, rtol: float):
    r"""Unrolled $LDL^\top$ factorisation on an entry getter; bad pivots are replaced by 1."""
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
    return Lf, d, ok


def _ldl_apply(Lf, d, get_r, m: int):
    r"""Solve with the factors of `_ldl_factor` (forward, diagonal, backward)."""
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
    return x


def _ldl_core(get_M, get_r, m: int, rtol: float):
    r"""Unrolled $LDL^\top$ solve on entry getters; shared by both memory layouts below."""
    Lf, d, ok = _ldl_factor(get_M, m, rtol)
    return _ldl_apply(Lf, d, get_r, m), ok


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


def kkt_rtol(dtype) -> float:
    r"""Tolerance of the scaled KKT check that grants `solved`: $\varepsilon^{2/3}$.

    3.7e-11 in float64, 2.4e-5 in float32; the residuals it bounds are relative (see
    `scaled_kkt_residual`), so it holds whatever the magnitudes of the problem.
    """
    return float(jnp.finfo(dtype).eps) ** (2 / 3)


def hessian_rtol(dtype, n: int) -> float:
    r"""Relative pivot threshold $n\varepsilon$ below which $H$ is not positive definite in its dtype."""
    return n * float(jnp.finfo(dtype).eps)


def cholesky_checked(
    H: Float[Array, "n n"], rtol: float
) -> tuple[list[list[Array]], Bool[Array, ""]]:
    r"""Unrolled Cholesky factor of $H$ and whether $H$ is positive definite in its dtype.

    The pivot test is $d_j > \texttt{rtol}\cdot H_{jj}$ with $d_j = H_{jj} - \sum_{p<j} L_{jp}^2$:
    exact for the sign (a non-positive or NaN pivot fails), and relative to the diagonal, so it
    does not depend on how the variables are scaled. A failed pivot is replaced by 1 *before* the
    square root, so the factor stays finite (and differentiable) whatever $H$ is; the caller
    discards the result when the test fails. This is the factorisation the solve needs anyway, so
    the test costs $n$ comparisons.
    """
    n = H.shape[-1]
    one = jnp.ones_like(H[0, 0])
    ok = jnp.ones((), dtype=bool)
    L: list[list[Array]] = [[None] * n for _ in range(n)]  # type: ignore[list-item]
    for j in range(n):
        d = H[j, j]
        for p in range(j):
            d = d - L[j][p] * L[j][p]
        okj = d > rtol * H[j, j]
        ok = ok & okj
        L[j][j] = jnp.sqrt(jnp.where(okj, d, one))
        for i in range(j + 1, n):
            s = H[i, j]
            for p in range(j):
                s = s - L[i][p] * L[j][p]
            L[i][j] = s / L[j][j]
    return L, ok


class Whitened:
    r"""The problem in whitened dual form: $L$, $y = L^{-1}c$, $V = L^{-1}A^\top$, $M$, $r$.

    A plain container (built and consumed inside one trace, never a PyTree leaf). `pd` is False
    when $H$ is not positive definite in its dtype (`cholesky_checked`); every other field is
    finite then, but meaningless.
    """

    def __init__(self, H, c, A, b):
        self.L, self.pd = cholesky_checked(H, hessian_rtol(H.dtype, H.shape[0]))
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


class ActiveSystem:
    r"""The factored KKT system of one active set: $(M + \mathrm{diag}\,D)_{SS}$, identity elsewhere.

    Built once; `solve` is the differentiable KKT solve, `refine` one step of iterative
    refinement on the same factors.
    """

    def __init__(self, W: Whitened, active: Bool[Array, " k"], D: Float[Array, " k"], rtol: float):
        self.W = W
        self.active = jax.lax.stop_gradient(active)
        self.D = D
        Mt = masked_system(W.M, D, self.active)
        self.k = Mt.shape[-1]
        self.Lf, self.d, self.ok = _ldl_factor(lambda i, j: Mt[i, j], self.k, rtol)

    def _lam(self, r):
        x = _ldl_apply(self.Lf, self.d, lambda i: r[i], self.k)
        return jnp.where(self.active, jnp.stack(x), 0)

    def solve(self) -> tuple[Float[Array, " n"], Float[Array, " k"]]:
        r"""$\lambda_S = (M + D)_{SS}^{-1} r_S$, $\lambda_{\bar S} = 0$, $z = -L^{-\top}(y + V\lambda)$."""
        lam = self._lam(jnp.where(self.active, self.W.r, 0))
        return self.W.z_of(lam), lam

    def refine(self, H, c, A, b, z, lam) -> tuple[Float[Array, " n"], Float[Array, " k"]]:
        r"""One step of iterative refinement of $(z, \lambda)$ on the same active set and factors.

        With the residuals $g = Hz + c + A^\top\lambda$ and $e_S = (Az - b - D\lambda)_S$ (in the
        original coordinates, where the rounding of the whitening does not hide them) the
        correction solves the same KKT system with $c \to g$, $b \to -e$:
        $q = L^{-1}g$, $(M+D)_{SS}\,\delta\lambda_S = e_S - (V^\top q)_S$,
        $\delta z = -L^{-\top}(q + V\delta\lambda)$. The correction is a constant of the
        differentiation: the derivative stays that of the active set's KKT system.
        """
        sg = jax.lax.stop_gradient
        H, c, A, b, z0, lam0 = (sg(x) for x in (H, c, A, b, z, lam))
        W = self.W
        g = H @ z0 + c + A.T @ lam0
        e = jnp.where(self.active, A @ z0 - b - sg(self.D) * lam0, 0)
        q = forward_sub(W.L, g[:, None])[:, 0]
        dlam = self._lam(jnp.where(self.active, e - sg(W.V).T @ q, 0))
        dz = backward_sub_t(W.L, -(q + sg(W.V) @ dlam))
        return z + sg(dz), lam + sg(dlam)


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
    system = ActiveSystem(W, active, D, rtol)
    z, lam = system.solve()
    return z, lam, system.ok


def scaled_kkt_residual(
    H: Float[Array, "n n"],
    c: Float[Array, " n"],
    A: Float[Array, "k n"],
    b: Float[Array, " k"],
    mask: Bool[Array, " k"],
    z: Float[Array, " n"],
    lam: Float[Array, " k"],
) -> Float[Array, ""]:
    r"""Scaled KKT residual of $(z, \lambda)$, in $[0, 1]$: $\lesssim n\varepsilon$ for an exact answer.

    Every part is a residual divided by the sum of the magnitudes it is made of (so it does not
    depend on how rows, variables or the objective are scaled, and a part is 1 only when its
    terms cancel by chance), with $t_j = (|H||z|)_j + |c_j| + (|A|^\top|\lambda|)_j$ and
    $s_i = |b_i| + |a_i|(|z| + \zeta)$, $\zeta_j = t_j / H_{jj}$ (the size of a change of $z_j$
    that moves the gradient by its own magnitude: it keeps a row through $z = 0$, $b_i = 0$
    from reading its rounding as a 100 % violation, and scales like $z$):

    - primal feasibility $\max_i (Az - b)_i^+ / s_i$ over the rows in `mask`;
    - stationarity $\max_j |Hz + c + A^\top\lambda|_j / t_j$;
    - multiplier signs $\max_{\lambda_i < 0} w_i$ with $w_i = |\lambda_i| \max_j |A_{ij}| / t_j$, the
      share of the stationarity scale that multiplier $i$ takes;
    - complementarity $\max_{\lambda_i > 0} \min(w_i, |Az - b|_i / s_i)$: a multiplier that
      matters sits on a tight row.

    Masked rows must hold $A_i = 0$, $b_i = 0$ (as `prepare_problem` leaves them). Vectorised
    arithmetic on the tiny problem, $O(n^2 + nk)$; it is a status test, not differentiated. Where the
    problem's entries are scalars with structural zeros (the closed form), `kkt_residual_of_entries`
    computes the same residual elementwise.
    """
    sg = jax.lax.stop_gradient
    H, c, A, b, z, lam = (sg(x) for x in (H, c, A, b, z, lam))
    tiny = jnp.finfo(z.dtype).tiny
    lam = jnp.where(mask, lam, 0)
    absA, absz = jnp.abs(A), jnp.abs(z)
    # Unrolled products and maxima for the few-by-few problems of the closed loop (`qpclbf_jax._linalg`):
    # under vmap, dots and reductions here were the costliest kernels of a closed-loop step.
    g = matvec(H, z) + c + matvec(A.T, lam)
    t = jnp.maximum(matvec(jnp.abs(H), absz) + jnp.abs(c) + matvec(absA.T, jnp.abs(lam)), tiny)
    zeta = t / jnp.maximum(jnp.abs(jnp.diagonal(H)), tiny)
    res = matvec(A, z) - b
    s = jnp.maximum(jnp.abs(b) + matvec(absA, absz + zeta), tiny)
    zero = jnp.zeros((), z.dtype)
    primal = max_last(jnp.where(mask, jnp.maximum(res, 0) / s, 0), zero)
    stat = max_last(jnp.abs(g) / t, zero)
    share = jnp.abs(lam) * max_last(absA / t[None, :], zero)
    sign = max_last(jnp.where(lam < 0, share, 0), zero)
    comp = max_last(jnp.where(lam > 0, jnp.minimum(share, jnp.abs(res) / s), 0), zero)
    out = jnp.maximum(jnp.maximum(primal, stat), jnp.maximum(sign, comp))
    # A NaN anywhere (an overflow) must read as a failed check, never as a pass.
    return jnp.where(jnp.isnan(out), jnp.ones_like(out), out)


def _sum(terms):
    """Left-to-right sum of the terms that are not `None` (a structural zero); `None` when all are."""
    terms = [t for t in terms if t is not None]
    return functools.reduce(jnp.add, terms) if terms else None


def _times(a, x):
    """$a x$, or `None` (a structural zero) when the entry `a` is `None`."""
    return None if a is None else a * x


def kkt_residual_of_entries(H, c, A, b, mask, z, lam) -> Array:
    r"""`scaled_kkt_residual` on the entries of the problem: nested lists of scalars (batch arrays).

    `H[i][j]`, `c[j]`, `A[i][j]` may be `None` for an entry that is zero by the problem's structure
    (the term is then left out, not multiplied by 0). Every operation is elementwise on the
    entries, with no stacked intermediate: under `vmap` the stacked form of the closed form's
    problem (products and maxima over `(batch, 3, 2)` arrays) became layout-changing kernels of its
    own and XLA copied its producers into them, 1.5x the rest of the Monte Carlo step. The sums run
    in the order of `scaled_kkt_residual` (`tests/test_qp.py` checks that the two agree). For the
    general solver the stacked form is the faster one: on `ActiveSetQP` batches of 10^4 the entry
    form, with or without a batch-last vmap rule, took 1.15-1.3x the time at 2x4 and 3x5.
    """
    sg = jax.lax.stop_gradient
    leaf = lambda x: None if x is None else sg(jnp.asarray(x))
    H = [[leaf(h) for h in row] for row in H]
    A = [[leaf(a) for a in row] for row in A]
    c, b, z, lam = ([leaf(x) for x in v] for v in (c, b, z, lam))
    n, k = len(z), len(b)
    dtype = z[0].dtype
    zero = jnp.zeros(z[0].shape, dtype)
    tiny = jnp.finfo(dtype).tiny
    orzero = lambda x: zero if x is None else x
    lam = [jnp.where(mask[i], lam[i], 0) for i in range(k)]
    absz, abslam = [jnp.abs(x) for x in z], [jnp.abs(x) for x in lam]
    absH = [[None if h is None else jnp.abs(h) for h in row] for row in H]
    absA = [[None if a is None else jnp.abs(a) for a in row] for row in A]
    absc = [None if x is None else jnp.abs(x) for x in c]
    # Stationarity g = Hz + c + A^T lam and its scale t = |H||z| + |c| + |A|^T|lam|.
    g = [orzero(_sum([_sum([_times(H[j][p], z[p]) for p in range(n)]), c[j],
                      _sum([_times(A[i][j], lam[i]) for i in range(k)])])) for j in range(n)]
    t = [jnp.maximum(orzero(_sum([_sum([_times(absH[j][p], absz[p]) for p in range(n)]), absc[j],
                                  _sum([_times(absA[i][j], abslam[i]) for i in range(k)])])), tiny)
         for j in range(n)]
    zeta = [t[j] / jnp.maximum(orzero(absH[j][j]), tiny) for j in range(n)]
    # Row residuals Az - b and their scales s = |b| + |A|(|z| + zeta).
    res = [orzero(_sum([_times(A[i][j], z[j]) for j in range(n)])) - b[i] for i in range(k)]
    s = [jnp.maximum(jnp.abs(b[i]) + orzero(_sum([_times(absA[i][j], absz[j] + zeta[j]) for j in range(n)])), tiny)
         for i in range(k)]
    chain = lambda xs: functools.reduce(jnp.maximum, xs, zero)
    primal = chain(jnp.where(mask[i], jnp.maximum(res[i], 0) / s[i], 0) for i in range(k))
    stat = chain(jnp.abs(g[j]) / t[j] for j in range(n))
    share = [abslam[i] * chain(absA[i][j] / t[j] for j in range(n) if absA[i][j] is not None) for i in range(k)]
    sign = chain(jnp.where(lam[i] < 0, share[i], 0) for i in range(k))
    comp = chain(jnp.where(lam[i] > 0, jnp.minimum(share[i], jnp.abs(res[i]) / s[i]), 0) for i in range(k))
    out = jnp.maximum(jnp.maximum(primal, stat), jnp.maximum(sign, comp))
    # A NaN anywhere (an overflow) must read as a failed check, never as a pass.
    return jnp.where(jnp.isnan(out), jnp.ones_like(out), out)


def farkas_certified(
    A: Float[Array, "k n"],
    b: Float[Array, " k"],
    mask: Bool[Array, " k"],
    y: Float[Array, " k"],
    rtol_rows: float,
    rtol_gap: float,
) -> Bool[Array, ""]:
    r"""Whether $y$ certifies that $Az \le b$ (rows in `mask`) has no solution (Farkas' lemma).

    $y \ge 0$ with $A^\top y = 0$ and $b^\top y < 0$ proves infeasibility: every feasible $z$ would
    give $0 = y^\top A z \le b^\top y < 0$. Checked in the original coordinates, componentwise
    relative to the magnitudes that cancel: $|A^\top y|_j \le$ `rtol_rows` $(|A|^\top y)_j$ and
    $b^\top y < -$`rtol_gap` $|b|^\top y$. Both are invariant to the scaling of rows and variables.
    """
    sg = jax.lax.stop_gradient
    A, b, y = sg(A), sg(b), sg(y)
    y = jnp.where(mask, jnp.maximum(y, 0), 0)
    rows_ok = jnp.all(jnp.abs(A.T @ y) <= rtol_rows * (jnp.abs(A).T @ y))
    gap_ok = b @ y < -rtol_gap * (jnp.abs(b) @ y)
    return rows_ok & gap_ok & jnp.any(y > 0)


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
