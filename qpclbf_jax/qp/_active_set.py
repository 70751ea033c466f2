r"""Exact solver for small dense QPs: enumerate the active sets, then one differentiable KKT solve."""

import itertools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from .._linalg import backward_sub_t, forward_sub
from .._misc import as_float
from ._base import (
    AbstractQPSolver,
    EquilibratedRows,
    QPSolution,
    QPStatus,
    guard_solution,
    prepare_problem,
    violation_of,
)
from ._kkt import (
    ActiveSystem,
    Whitened,
    farkas_certified,
    feas_rtol,
    gi_rtol,
    kkt_rtol,
    kkt_score,
    ldl_solve,
    masked_system,
    pivot_rtol,
    residual_scale,
    scaled_kkt_residual,
)
from ._select import dual_active_set


def subset_table(k: int, max_size: int) -> list[np.ndarray]:
    """Static index subsets of `range(k)` of each size `1..max_size` (built with itertools at trace time)."""
    return [
        np.array(list(itertools.combinations(range(k), j)), dtype=np.int32)
        for j in range(1, max_size + 1)
    ]


def enumerate_active_sets(
    M: Float[Array, "k k"],
    r: Float[Array, " k"],
    mask: Bool[Array, " k"],
    max_size: int,
    rtol: float,
) -> tuple[Bool[Array, " k"], Float[Array, ""]]:
    r"""Best active set among all subsets of at most `max_size` rows, by KKT violation.

    For each subset $S$ (rows linearly independent, all in `mask`) the dual solve
    $M_{SS}\lambda_S = r_S$ gives the unique KKT candidate of that set; its score is the largest
    violation of dual feasibility ($\lambda_S \ge 0$) and primal feasibility ($r - M\lambda \le 0$),
    see `kkt_score`. The optimum of a feasible QP has a KKT multiplier supported on at most
    $\min(n, k)$ linearly independent rows (Carathéodory), so the minimum score is ~0 exactly when
    the QP is feasible, and then that subset's point is the unique minimiser. Subsets are
    grouped by size so each group is one batched, unrolled $j \times j$ solve.

    Returns:
        `(active, score)`: the membership of the best subset and its score. Ties to rounding
        (degenerate problems, where several sets give the same $z$) go to the smallest, first
        subset.
    """
    k = M.shape[-1]
    diag = jnp.diagonal(M)
    neg_inf = -jnp.inf
    empty_primal = jnp.max(jnp.where(mask, r, neg_inf), initial=neg_inf)
    scores = [jnp.maximum(empty_primal, jnp.zeros_like(r[0]))[None]]
    members = [np.zeros((1, k), dtype=bool)]
    for idx in subset_table(k, max_size):
        j = idx.shape[1]
        MSS = M[idx[:, :, None], idx[:, None, :]]  # (C, j, j)
        lam, ok = ldl_solve(MSS, r[idx], rtol)  # (C, j), (C,)
        res = r[None, :]
        for p in range(j):
            res = (
                res - M[idx[:, p], :] * lam[:, p : p + 1]
            )  # (C, k): r - M[:, S] lambda_S
        dual = jnp.max(-lam * diag[idx], axis=1)
        primal = jnp.max(jnp.where(mask[None, :], res, neg_inf), axis=1)
        valid = ok & jnp.all(mask[idx], axis=1)
        score = jnp.maximum(jnp.maximum(dual, primal), jnp.zeros_like(dual))
        scores.append(jnp.where(valid, score, jnp.inf))
        member = np.zeros((idx.shape[0], k), dtype=bool)
        np.put_along_axis(member, idx, True, axis=1)
        members.append(member)
    scores_all = jnp.concatenate(scores)
    # Ties at rounding level (degenerate problems: several sets give the same z, e.g. with a
    # weakly active row) go to the first, smallest set, so weakly active rows stay out of the
    # differentiated set, as in the dual method.
    lowest = jnp.min(scores_all)
    tie = 100 * jnp.finfo(r.dtype).eps * (1 + jnp.max(jnp.where(mask, jnp.abs(r), 0), initial=0))
    best = jnp.argmax(scores_all <= lowest + tie)
    return jnp.asarray(np.concatenate(members))[best], scores_all[best]


def elastic_newton(
    W: Whitened,
    b: Float[Array, " k"],
    mask: Bool[Array, " k"],
    w: Float[Array, " k"],
    skip: Bool[Array, ""],
    max_iter: int,
    rtol: float,
    tol: Float[Array, ""],
) -> tuple[Bool[Array, " k"], Bool[Array, ""]]:
    r"""Active set of the elastic relaxation, by a finite Newton method with exact line search.

    The relaxation $\min \tfrac12 z^\top H z + c^\top z + \tfrac12\sum_i w_i s_i^2$ s.t.
    $Az - s \le b$ has optimal $s = (Az - b)_+$, i.e. it minimises the strongly convex piecewise
    quadratic $f(z) = \tfrac12 z^\top H z + c^\top z + \tfrac12\sum_i w_i (Az-b)_{i+}^2$ (per-row
    weights $w_i$: the equilibrated rows carry $w\,4^{k_i}$, `EquilibratedRows`). On the piece
    $S = \{i : (Az - b)_i > 0\}$ the minimiser is the KKT point of $S$ with $D = \mathrm{diag}(1/w_i)$
    (the solve is the well-conditioned dual $(M + D)_{SS}\lambda_S = r_S$, never
    $H + A_S^\top W A_S$); an
    exact line search along the step to it gives strict descent, and a piece whose own minimiser
    satisfies the KKT conditions ends the loop (Mangasarian's finite Newton method). The loop
    works in $u = L^\top z$, where $Az = V^\top u$.

    All inputs are constants of the differentiation: the caller re-solves the final set with
    `kkt_solve`. Under `vmap` the loop runs until every batch element has converged; it does
    not run at all when every element has `skip` (a feasible QP).

    Returns:
        `(active, converged)`.

    References:
        O. L. Mangasarian, "A finite Newton method for classification", Optimization Methods and
        Software 17(5), 2002.
    """
    sg = jax.lax.stop_gradient
    V, y, M, r = sg(W.V), sg(W.y), sg(W.M), sg(W.r)
    b, w = sg(b), sg(w)
    D = 1 / w
    zero = jnp.zeros_like(w[0])

    def newton_point(S):
        lam, _ = ldl_solve(masked_system(M, D, S), jnp.where(S, r, 0), rtol)
        lam = jnp.where(S, lam, 0)
        return -(y + V @ lam), kkt_score(M, D, r, mask, S, lam) <= tol

    def body(carry):
        u, S, _, it = carry
        uS, conv = newton_point(S)
        d = uS - u
        az = V.T @ u - b
        ad = V.T @ d
        g0 = d @ (u + y)
        hdd = d @ d

        def dphi(
            t,
        ):  # derivative of f(u + t d); continuous, piecewise linear, non-decreasing
            return (
                g0
                + t * hdd
                + jnp.sum(jnp.where(mask, w * ad * jnp.maximum(az + t * ad, 0), 0))
            )

        has_bp = mask & (ad != 0)
        t_bp = -az / jnp.where(has_bp, ad, 1)
        has_bp = has_bp & (t_bp > 0)
        dphi_bp = jax.vmap(dphi)(t_bp)
        t_lo = jnp.max(jnp.where(has_bp & (dphi_bp < 0), t_bp, zero), initial=zero)
        # Rows active just to the right of t_lo, decided from the breakpoints (not from a
        # rounded residual), so the row whose breakpoint *is* t_lo is classified exactly.
        right = mask & jnp.where(
            ad > 0, t_lo >= t_bp, jnp.where(ad < 0, t_lo < t_bp, az > 0)
        )
        slope = hdd + jnp.sum(jnp.where(right, w * ad * ad, 0))
        slope_safe = jnp.where(slope > 0, slope, 1)
        t_star = jnp.where(slope > 0, t_lo - dphi(t_lo) / slope_safe, zero)
        t_star = jnp.maximum(t_star, zero)
        u_new = jnp.where(conv, uS, u + t_star * d)
        S_new = jnp.where(conv, S, mask & (V.T @ u_new - b > 0))
        return u_new, S_new, conv, it + 1

    def cond(carry):
        _, _, conv, it = carry
        return (~conv) & (it < max_iter)

    u0 = -y
    S0 = mask & (r > 0)
    _, S, conv, _ = jax.lax.while_loop(cond, body, (u0, S0, skip, jnp.array(0)))
    return S, conv


class ActiveSetQP(AbstractQPSolver):
    r"""Exact solver for small dense QPs: identify the optimal active set, then one KKT solve.

    Solves $\min_z \tfrac12 z^\top H z + c^\top z$ s.t. $A z \le b$ (rows in `row_mask`) with
    $H \succ 0$, in three steps:

    1. *Whitening.* $H = LL^\top$; $V = L^{-1}A^\top$, $M = V^\top V = AH^{-1}A^\top$ and
       $r = A z_u - b$ with $z_u = -H^{-1}c$ (all unrolled, `_kkt.py`).
    2. *Selection* of the optimal active set, under `jax.lax.stop_gradient`:
       - `method="dual"` (default): the dual method of Goldfarb and Idnani (`dual_active_set`),
         finite and exact; from $z_u$ it adds the most violated row and drops rows whose
         multiplier would turn negative, at $O(k\min(n,k)^2)$ per step. Under `vmap` it batches
         through its own batch-last rule, and runs until the slowest element has finished.
       - `method="enumerate"`: every subset of at most $\min(n, k)$ rows is tried at once
         ($\lambda_S = M_{SS}^{-1} r_S$) and the one with the smallest KKT violation wins
         (`enumerate_active_sets`; 163 subsets for $n=4$, $k=8$). Branch-free, but more work.
    3. *One KKT solve* on the selected set, with a fixed-size masked $k\times k$ system
       ($\lambda_i = 0$ rows for inactive $i$), differentiable in every input. `jax.grad` and
       `jax.jvp` through `solve` therefore give the exact derivative of the solution map for the
       optimal active set (implicit differentiation of the KKT system, not a smoothing), and
       singular subsets that are not selected cannot produce NaN gradients.

    **Relaxation.** When the QP has no feasible point (the dual method meets a violated row
    that depends linearly on the active ones with no multiplier to release, which is a Farkas
    certificate; or no subset passes the KKT test), the elastic problem

    $$\min_{z, s}\ \tfrac12 z^\top H z + c^\top z + \tfrac{w}{2}\lVert s \rVert^2
    \quad\text{s.t.}\quad Az - s \le b \qquad (w = \texttt{relax\_weight})$$

    is solved exactly instead (optimal $s = (Az - b)_+ \ge 0$; it is always feasible and strongly
    convex). Its active set comes from a finite Newton method (`elastic_newton`) and its solution
    from the same differentiable KKT solve with $M + I/w$; the status is `relaxed`,
    `multipliers` are $\lambda = w s$ and `violation` is $\max_i s_i$. The relaxation is never
    used on a feasible QP, so there the solution is exact whatever $w$ (and $\partial z/\partial
    w = 0$). With `method="dual"` the infeasibility must also be *certified*: the dual method's
    Farkas vector $y \ge 0$ is checked in the original coordinates (`farkas_certified`:
    $|A^\top y| \le \varepsilon^{3/4}|A|^\top y$ componentwise, $b^\top y < -\sqrt\varepsilon\,|b|^\top y$),
    because its dependence test works in the $H^{-1}$ metric, which an ill-conditioned $H$
    distorts; an uncertified infeasibility gives `inaccurate` (with the relaxed point).

    **Row equilibration.** Before step 1 every row is scaled by a power of two,
    $(a_i, b_i) \to 2^{-k_i}(a_i, b_i)$ with $k_i = \mathrm{round}(\log_2\lVert a_i\rVert)$
    (`EquilibratedRows`), and the multipliers are scaled back, $\lambda_i = 2^{-k_i}\tilde\lambda_i$.
    The scaling is exact in floating point, so on rows of moderate norm nothing changes beyond the
    selection's tie-breaking, while rows tiny or huge against $H$ (1e-150 ... 1e150, fuzzed) are
    solved like unit rows. The relaxation keeps the user's weight $w$ on the user's rows. Columns
    and the objective are *not* scaled: an $H$ or $c$ far from unit magnitude still meets the
    absolute parts ($1 + \ldots$) of the selection's tolerances.

    **Statuses you can trust.** `solved` is granted only when the returned point passes the
    scaled KKT check (`scaled_kkt_residual` $\le$ `kkt_rtol`: 3.7e-11 in float64, 2.4e-5 in
    float32). When the first KKT solve fails it, one step of iterative refinement on the same
    factors follows (`ActiveSystem.refine`); if that fails too, the status is `inaccurate`
    (`max_iter` when the selection ran out of steps) and the point with the smaller residual is
    returned. NaN or infinite data ($b_i = +\infty$, an absent row, excepted; $b_i = -\infty$ is
    a row that can never hold) and an $H$ that is not positive definite in its dtype (a Cholesky
    pivot $d_j \le n\varepsilon H_{jj}$, `cholesky_checked`: $H \preceq 0$, $H$ indefinite,
    singular, or in float32 a condition number beyond ~1e6) give `invalid_input`, with `z`,
    `multipliers` and `violation` all zero. Every output is finite, in every dtype (an overflow
    inside gives zeros and `inaccurate`); the dtype of the result is that of the inputs. In
    float32 a relaxed solution is accurate to about $\varepsilon\, w \lVert A\rVert^2 /
    \lambda_{\min}(H)$ relative (the conditioning of the elastic problem).

    **Derivative at a weakly active row** (active with $\lambda_i = 0$, where the solution map
    has a kink): such rows are left out of the differentiated set (multipliers zero to rounding
    are dropped after the dual method, `weak_rows`; the enumeration breaks ties to rounding
    towards the smallest set). The gradient is therefore the derivative of the QP *without* the
    weakly active rows: the one-sided derivative for perturbations that make those rows slack
    (e.g. $\partial z/\partial b_i = 0$, the right derivative in $b_i$). It is the same on every
    call and under `vmap`, whatever path the selection took.

    Attributes:
        relax_weight: $w > 0$, the weight of the squared row violations in the relaxation
            (traced: vmappable and differentiable).
        method: `"dual"` or `"enumerate"` (static).
        max_iter: Step budget of the dual method; `None` means $4k + 10$ (static).
        max_relax_iter: Iteration budget of the finite Newton method of the relaxation.

    References:
        D. Goldfarb, A. Idnani, "A numerically stable dual method for solving strictly convex
        quadratic programs", Mathematical Programming 27, 1983.
    """

    relax_weight: Float[Array, ""] = eqx.field(converter=as_float, default=1e4)
    method: str = eqx.field(static=True, default="dual")
    max_iter: int | None = eqx.field(static=True, default=None)
    max_relax_iter: int = eqx.field(static=True, default=50)

    def __check_init__(self):
        if self.method not in ("dual", "enumerate"):
            raise ValueError(
                f"`method` must be 'dual' or 'enumerate', got {self.method!r}."
            )

    def solve(
        self,
        H: Float[Array, "n n"],
        c: Float[Array, " n"],
        A: Float[Array, "k n"],
        b: Float[Array, " k"],
        row_mask: Bool[Array, " k"] | None = None,
    ) -> QPSolution:
        r"""Solve $\min \tfrac12 z^\top H z + c^\top z$ s.t. $A z \le b$ exactly.

        Args:
            H: Symmetric positive definite Hessian (only its symmetric part is used).
            c: Linear cost.
            A: Constraint matrix.
            b: Right-hand side; rows with $b_i = +\infty$ are treated as absent.
            row_mask: `False` where a row does not exist; `None` means every row exists.

        Returns:
            A `QPSolution`, always finite; `status` is `solved`, `relaxed` (a certified
            infeasible QP), `inaccurate`, `max_iter` or `invalid_input` (see above).

        Raises:
            ValueError: If a shape does not fit the problem form (checked before tracing).
        """
        H, c, A, b, mask, finite = prepare_problem(H, c, A, b, row_mask)
        max_iter = 4 * A.shape[0] + 10 if self.max_iter is None else self.max_iter
        return _solve_exact(
            H,
            c,
            A,
            b,
            mask,
            finite,
            self.relax_weight,
            self.method,
            max_iter,
            self.max_relax_iter,
        )


def weak_rows(lam, Vnorm, y, active, dtype):
    r"""Rows of `active` whose multiplier is zero to rounding: $\lambda_i\lVert V_i\rVert \le 10k\varepsilon\,(\lVert y\rVert + \sum_j \lambda_j \lVert V_j\rVert)$.

    $\lambda_i \lVert V_i\rVert$ is how far row $i$ moves the whitened minimiser $u = L^\top z$.
    """
    k = lam.shape[0]
    moves = jnp.where(active, jnp.abs(lam) * Vnorm, 0)
    scale = jnp.sqrt(y @ y) + jnp.sum(moves)
    return active & (moves <= 10 * k * jnp.finfo(dtype).eps * scale)


def certificate_rtols(dtype) -> tuple[float, float]:
    r"""`(rtol_rows, rtol_gap)` of `farkas_certified` for the dual method: $\varepsilon^{3/4}$, $\sqrt\varepsilon$."""
    eps = float(jnp.finfo(dtype).eps)
    return eps**0.75, eps**0.5


def _solve_unconstrained(W, H, c, dtype) -> QPSolution:
    """No rows: $z = -H^{-1}c$, checked and refined like every other solve."""
    zeros = jnp.zeros((0,), dtype)
    A0, b0, m0 = jnp.zeros((0, H.shape[0]), dtype), zeros, jnp.zeros((0,), bool)
    z0 = W.z_of(zeros)
    sg = jax.lax.stop_gradient
    g = sg(H) @ sg(z0) + sg(c)
    z1 = z0 + sg(_whitened_correction(W, g))
    res0 = scaled_kkt_residual(H, c, A0, b0, m0, z0, zeros)
    res1 = scaled_kkt_residual(H, c, A0, b0, m0, z1, zeros)
    tol = kkt_rtol(dtype)
    z = jnp.where((res0 > tol) & (res1 < res0), z1, z0)
    status = QPStatus.where(jnp.minimum(res0, res1) <= tol, QPStatus.solved, QPStatus.inaccurate)
    return QPSolution(z, zeros, status, jnp.zeros((), dtype))


def _whitened_correction(W, g):
    r"""$-H^{-1} g$ with the factor of $W$: $-L^{-\top}L^{-1}g$."""
    return backward_sub_t(W.L, -forward_sub(W.L, g[:, None])[:, 0])


def _solve_exact(
    H, c, A, b, mask, finite, relax_weight, method, max_iter, max_relax_iter
) -> QPSolution:
    n, k = H.shape[0], A.shape[0]
    dtype = H.dtype
    if k == 0:
        W = Whitened(H, c, A, b)
        return guard_solution(_solve_unconstrained(W, H, c, dtype), ~finite | ~W.pd)
    # Everything below works on the equilibrated rows (`EquilibratedRows`): exact powers of two,
    # undone on the multipliers in `finish`.
    rows = EquilibratedRows(A, b, mask)
    A, b = rows.A_s, rows.b_s
    W = Whitened(H, c, A, b)
    invalid = ~finite | ~W.pd
    w = jnp.asarray(relax_weight, dtype=dtype)
    rtol = pivot_rtol(dtype)
    sg = jax.lax.stop_gradient
    Ms, rs = sg(W.M), sg(W.r)
    tol = feas_rtol(dtype) * residual_scale(rs, mask)
    if method == "enumerate":
        active_exact, best = enumerate_active_sets(Ms, rs, mask, min(n, k), rtol)
        feasible = best <= tol
        exact_converged = jnp.array(True)
        # No certificate on this path: "no subset passes the KKT test" is its infeasibility test.
        certified = jnp.array(True)
    else:
        gi_tol = jnp.asarray(gi_rtol(dtype), dtype)
        active_exact, feasible, exact_converged, lam_gi, cert = dual_active_set(
            sg(W.V), sg(W.y), Ms, sg(b), mask, gi_tol, max_iter, rtol
        )
        # Weakly active rows (multiplier zero to rounding) leave the differentiated set: the
        # documented one-sided derivative (see `ActiveSetQP`), independent of the path taken.
        Vnorm = jnp.sqrt(jnp.maximum(jnp.diagonal(Ms), 0))
        active_exact = active_exact & ~weak_rows(lam_gi, Vnorm, sg(W.y), active_exact, dtype)
        # On the scaled rows with the scaled certificate: both tests are invariant to a positive
        # scaling of the rows (and of y with them), and these are the data the vector was built on.
        certified = farkas_certified(A, b, mask, cert, *certificate_rtols(dtype))
    active_relax, converged = elastic_newton(
        W, b, mask, rows.relax_weights(w), feasible | invalid, max_relax_iter, rtol, tol
    )
    sol = finish(
        W, H, c, rows, mask, w, feasible, active_exact, active_relax, converged, certified,
        exact_converged, rtol,
    )
    return guard_solution(sol, invalid)


def finish(
    W, H, c, rows, mask, w, feasible, active_exact, active_relax, relax_converged, certified,
    exact_converged, rtol,
) -> QPSolution:
    r"""The one differentiable KKT solve on the selected set, its check, and the `QPSolution`.

    `W` is built on the equilibrated rows `rows.A_s`, `rows.b_s` (`EquilibratedRows`); the solve
    and its refinement run there, the multipliers are unscaled, and the check and `violation`
    are on the user's rows `rows.A`, `rows.b`.

    On the exact branch the point is granted `solved` only when `scaled_kkt_residual` is at most
    `kkt_rtol`; otherwise one step of iterative refinement on the same factors is taken (kept
    when it lowers the residual) and the status is `solved` if that passes, else `max_iter`
    (selection not converged) or `inaccurate`. Under `vmap` both are computed: the refinement is
    a few triangular solves on the factors already built, no new factorisation. On the relaxed
    branch the status is `relaxed` when the relaxation converged and the infeasibility is
    `certified`, else `max_iter` / `inaccurate`.
    """
    A, b = rows.A, rows.b
    k = A.shape[0]
    dtype = w.dtype
    active = jax.lax.stop_gradient(jnp.where(feasible, active_exact, active_relax))
    # D only for the relaxation; `where` (not a product) keeps d/dw exactly 0 when feasible.
    D = jnp.where(feasible, jnp.zeros((k,), dtype), rows.relax_diag(w))
    system = ActiveSystem(W, active, D, rtol)
    z0, lam0 = system.solve()
    z1, lam1 = system.refine(H, c, rows.A_s, rows.b_s, z0, lam0)
    lam0, lam1 = rows.multipliers(lam0), rows.multipliers(lam1)
    # The check that grants `solved` is on the user's data (original rows, unscaled multipliers):
    # the status must certify the user's problem. `scaled_kkt_residual` is invariant to a positive
    # scaling of a row with its multiplier, and a power of two is exact, so wherever the scaling
    # itself was exact this is bit for bit the residual of the scaled problem; where it was not (a
    # multiplier 2^{-k} lam_s that overflows, a b_i 2^{-k_i} that went subnormal), the user's data
    # are what must pass.
    res0 = scaled_kkt_residual(H, c, A, b, mask, z0, lam0)
    res1 = scaled_kkt_residual(H, c, A, b, mask, z1, lam1)
    tol = kkt_rtol(dtype)
    use_refined = feasible & (res0 > tol) & (res1 < res0)
    z = jnp.where(use_refined, z1, z0)
    lam = jnp.where(use_refined, lam1, lam0)
    passed = jnp.minimum(res0, res1) <= tol
    status_exact = QPStatus.where(
        passed,
        QPStatus.solved,
        QPStatus.where(exact_converged, QPStatus.inaccurate, QPStatus.max_iter),
    )
    status_relax = QPStatus.where(
        relax_converged,
        QPStatus.where(certified, QPStatus.relaxed, QPStatus.inaccurate),
        QPStatus.max_iter,
    )
    status = QPStatus.where(feasible, status_exact, status_relax)
    viol = jnp.where(feasible & passed, jnp.zeros_like(w), violation_of(A, b, mask, z))
    return QPSolution(z, lam, status, viol)
