r"""Closed form of the scalar-input CLF-CBF-QP with one slack, (2.40)/(2.63)/(5.39).

Decision $\zeta = [v, \rho]$:

$$\min_{v,\rho}\ v^2 + l\rho^2 \quad\text{s.t.}\quad \psi_0 + \psi_1 v \le \rho,
\qquad \underline v \le v \le \overline v,$$

where the CLF row carries the slack $\rho$ and every control-bound and barrier row is a bound on
the scalar $v$, so they reduce to one interval. In the standard form of the QP layer
(`H = diag(2, 2l)`, `c = 0`) the rows are, in this order,
$[\psi_1, -1]\zeta \le -\psi_0$, $[-1, 0]\zeta \le -\underline v$, $[1, 0]\zeta \le \overline v$.
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

from ._base import QPSolution, QPStatus
from ._kkt import kkt_residual_of_entries, kkt_rtol, scaled_kkt_residual

_PSI1_TINY = 1e-12


def intersect_bounds(
    lowers: Float[ArrayLike, " p"],
    uppers: Float[ArrayLike, " q"],
    lower_mask: Bool[ArrayLike, " p"] | None = None,
    upper_mask: Bool[ArrayLike, " q"] | None = None,
) -> tuple[Float[Array, ""], Float[Array, ""]]:
    r"""Intersect several bounds on a scalar: $[\max_i \underline v_i, \min_j \overline v_j]$.

    Args:
        lowers: Lower bounds $v \ge \underline v_i$.
        uppers: Upper bounds $v \le \overline v_j$.
        lower_mask: `False` for lower bounds that do not exist (static shapes); `None` keeps all.
        upper_mask: Likewise for `uppers`.

    Returns:
        `(lower, upper)`; $-\infty$/$+\infty$ when no bound of that side exists. The interval is
        empty when `lower > upper`; see `intersect_intervals` for the relaxation then.
    """
    lowers, uppers = jnp.asarray(lowers), jnp.asarray(uppers)
    if lower_mask is not None:
        lowers = jnp.where(jnp.asarray(lower_mask), lowers, -jnp.inf)
    if upper_mask is not None:
        uppers = jnp.where(jnp.asarray(upper_mask), uppers, jnp.inf)
    return jnp.max(lowers, initial=-jnp.inf), jnp.min(uppers, initial=jnp.inf)


def intersect_intervals(
    hard_lower: Float[ArrayLike, ""],
    hard_upper: Float[ArrayLike, ""],
    soft_lower: Float[ArrayLike, ""],
    soft_upper: Float[ArrayLike, ""],
) -> tuple[Float[Array, ""], Float[Array, ""], Bool[Array, ""]]:
    r"""Intersect a hard interval (control bounds) with a soft one (barrier rows), hard first.

    The relaxation rule: when $[\underline h, \overline h] \cap [\underline s, \overline s]$ is
    non-empty it is returned. Otherwise the hard interval wins: the result is the single point
    $p = \mathrm{clip}\big(\tfrac12(\underline s + \overline s), \underline h, \overline h\big)$,
    which is the end of the hard interval nearest to the soft interval when the soft interval is
    non-empty (and, when the soft rows contradict each other, the point of the hard interval
    that violates the two soft bounds least in the max sense).

    Args:
        hard_lower: Lower end of the hard interval (must not exceed `hard_upper`).
        hard_upper: Upper end of the hard interval.
        soft_lower: Lower end of the soft interval.
        soft_upper: Upper end of the soft interval.

    Returns:
        `(lower, upper, relaxed)` where `relaxed` is True when the intersection was empty.
    """
    hl, hu, sl, su = (
        jnp.asarray(x) for x in (hard_lower, hard_upper, soft_lower, soft_upper)
    )
    lo, up = jnp.maximum(hl, sl), jnp.minimum(hu, su)
    relaxed = lo > up
    # Midpoint only where it is used: with infinite soft ends it would be inf - inf = NaN.
    mid = jnp.where(
        relaxed, 0.5 * (jnp.where(relaxed, sl, 0) + jnp.where(relaxed, su, 0)), 0
    )
    p = jnp.clip(mid, hl, hu)
    return jnp.where(relaxed, p, lo), jnp.where(relaxed, p, up), relaxed


def solve_scalar_slack_qp(
    psi0: Float[ArrayLike, ""],
    psi1: Float[ArrayLike, ""],
    slack_weight: Float[ArrayLike, ""],
    lower: Float[ArrayLike, ""],
    upper: Float[ArrayLike, ""],
    hard_lower: Float[ArrayLike, ""] | None = None,
    hard_upper: Float[ArrayLike, ""] | None = None,
) -> QPSolution:
    r"""Exact closed-form solution of $\min v^2 + l\rho^2$ s.t. $\psi_0 + \psi_1 v \le \rho$, $v \in [\underline v, \overline v]$.

    Eliminating $\rho = \max(0, \psi_0 + \psi_1 v)$ leaves the convex scalar function
    $f(v) = v^2 + l \max(0, \psi_0 + \psi_1 v)^2$, whose unconstrained minimiser is

    $$v_u = -\frac{l\psi_1\psi_0}{1 + l\psi_1^2}\ \text{ if } \psi_0 > 0, \qquad v_u = 0 \text{ otherwise}$$

    ($v_u = 0$ also when $|\psi_1| < 10^{-12}$). A convex function of one variable is minimised
    on an interval by clipping: $v = \mathrm{clip}(v_u, \underline v, \overline v)$, and
    $\rho = \max(0, \psi_0 + \psi_1 v)$. The multipliers of the standard-form rows
    ($[\psi_1,-1]\zeta \le -\psi_0$, $[-1,0]\zeta \le -\underline v$, $[1,0]\zeta \le \overline v$)
    follow from stationarity of $\tfrac12\zeta^\top\mathrm{diag}(2, 2l)\zeta$:
    $\lambda_\text{clf} = 2l\rho$ and $\lambda_\text{lo} - \lambda_\text{up} = f'(v) = 2v + 2l\psi_1\rho$.

    **Relaxation.** With `hard_lower`/`hard_upper` given (control bounds), `[lower, upper]`
    (the barrier rows) is intersected with them by `intersect_intervals`: if that is empty the
    hard interval wins, $v$ is pinned to the point it returns, the status is `relaxed` and
    `violation` is the violation of the soft bounds, $\max(0, \underline v - v, v - \overline v)$.
    Without a hard interval, an empty `[lower, upper]` is relaxed the same way against
    $(-\infty, \infty)$: $v = \tfrac12(\underline v + \overline v)$.

    Args:
        psi0: Constant term of the CLF row.
        psi1: Coefficient of $v$ in the CLF row.
        slack_weight: $l > 0$.
        lower: Lower end of the (soft) interval; may be $-\infty$.
        upper: Upper end of the (soft) interval; may be $+\infty$.
        hard_lower: Lower end of the hard interval, or `None` for $-\infty$.
        hard_upper: Upper end of the hard interval, or `None` for $+\infty$.

    **Status** from the scaled KKT check (`scaled_kkt_residual`) of the standard form of the
    problem solved (exact, so it fails only on overflow: `inaccurate`, zeros). A NaN argument,
    an infinite `psi0`, `psi1` or `slack_weight`, `slack_weight` $\le 0$ (not a convex QP), a
    lower end $+\infty$ or an upper end $-\infty$ (a bound that can never hold) give
    `invalid_input` and zeros.

    Returns:
        A `QPSolution` with `z = [v, rho]` and multipliers of `[CLF, lower, upper]`, the same
        format as `ActiveSetQP` on the standard-form problem; always finite. Differentiable in
        every argument.
    """
    psi0, psi1, l, lower, upper = (
        jnp.asarray(x)
        for x in jnp.broadcast_arrays(psi0, psi1, slack_weight, lower, upper)
    )
    dtype = jnp.result_type(psi0, psi1, l, lower, upper)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.asarray(0.0).dtype
    psi0, psi1, l, lower, upper = (
        x.astype(dtype) for x in (psi0, psi1, l, lower, upper)
    )
    hl = (
        jnp.full_like(lower, -jnp.inf)
        if hard_lower is None
        else jnp.asarray(hard_lower, dtype)
    )
    hu = (
        jnp.full_like(upper, jnp.inf)
        if hard_upper is None
        else jnp.asarray(hard_upper, dtype)
    )
    lo, up, relaxed = intersect_intervals(hl, hu, lower, upper)

    zero = jnp.zeros_like(psi0)
    # 1 + l psi1^2 >= 1 for l > 0, so the formula itself never divides by zero; the psi1 test
    # is the documented convention of the spec and keeps v_u exactly 0 there.
    v_unc = -l * psi1 * psi0 / (1 + l * psi1 * psi1)
    v_unc = jnp.where((psi0 > 0) & (jnp.abs(psi1) >= _PSI1_TINY), v_unc, zero)
    v = jnp.clip(v_unc, lo, up)
    rho = jnp.maximum(zero, psi0 + psi1 * v)

    g = 2 * v + 2 * l * psi1 * rho  # f'(v)
    at_lo = v <= lo
    at_up = v >= up
    lam_clf = 2 * l * rho
    lam_lo = jnp.where(at_lo, jnp.maximum(g, zero), zero)
    lam_up = jnp.where(at_up, jnp.maximum(-g, zero), zero)
    # Both bounds equal (a pinned v): the sign of f'(v) picks the bound that holds the multiplier.
    lam_lo = jnp.where(at_lo & at_up, jnp.maximum(g, zero), lam_lo)

    soft_viol = jnp.maximum(jnp.maximum(lower - v, v - upper), zero)
    z = jnp.stack([v, rho], axis=-1)
    multipliers = jnp.stack([lam_clf, lam_lo, lam_up], axis=-1)

    # The status comes from the scaled KKT check of the standard form of the problem actually
    # solved (psi1 = 0 below the documented threshold; [lo, up] after the relaxation rule). The
    # closed form is exact, so this only fails on overflow; it is ~50 flops per QP.
    psi1_used = jnp.where(jnp.abs(psi1) >= _PSI1_TINY, psi1, zero)
    residual = _standard_form_residual(psi0, psi1_used, l, lo, up, v, rho, lam_clf, lam_lo, lam_up)
    invalid = ~(
        jnp.isfinite(psi0) & jnp.isfinite(psi1) & jnp.isfinite(l) & (l > 0)
        & ~jnp.isnan(lower) & ~jnp.isnan(upper) & (lower < jnp.inf) & (upper > -jnp.inf)
        & ~jnp.isnan(hl) & ~jnp.isnan(hu) & (hl < jnp.inf) & (hu > -jnp.inf)
    )
    violation = jnp.where(relaxed, soft_viol, zero)
    # Component by component, not a reduction over the stacked `z`: under vmap a reduce kernel would
    # recompute the whole QP once per reduced element.
    finite_out = (
        jnp.isfinite(v) & jnp.isfinite(rho)
        & jnp.isfinite(lam_clf) & jnp.isfinite(lam_lo) & jnp.isfinite(lam_up)
        & jnp.isfinite(violation)
    )
    bad = invalid | ~finite_out
    status = QPStatus.where(
        invalid,
        QPStatus.invalid_input,
        QPStatus.where(
            finite_out & (residual <= kkt_rtol(dtype)),
            QPStatus.where(relaxed, QPStatus.relaxed, QPStatus.solved),
            QPStatus.inaccurate,
        ),
    )
    # Zeroed component by component and then stacked, so that a caller's `z[0]` reads `v` itself (the
    # slice of a stack folds away; the slice of a `where` over the stack would keep the stack alive).
    zero_if_bad = lambda a: jnp.where(bad, 0, a)
    return QPSolution(
        z=jnp.stack([zero_if_bad(v), zero_if_bad(rho)], axis=-1),
        multipliers=jnp.stack([zero_if_bad(lam_clf), zero_if_bad(lam_lo), zero_if_bad(lam_up)], axis=-1),
        status=status,
        violation=jnp.where(bad, 0, violation),
    )


def _standard_form_residual(psi0, psi1, l, lo, up, v, rho, lam_clf, lam_lo, lam_up):
    r"""`scaled_kkt_residual` of the standard form (rows [CLF, lower, upper]; infinite ends absent), on its entries.

    $H = \mathrm{diag}(2, 2l)$, $c = 0$ and the rows $[\psi_1, -1]$, $[-1, 0]$, $[1, 0]$, with the
    zero entries passed as structural zeros to `kkt_residual_of_entries`: every operation is
    elementwise, so under `vmap` the check fuses into the kernel that computes the solution. The
    matrix form on stacked `H`, `A` (`_standard_form_residual_matrix`) cost 1.5x the rest of the
    noisy QP-ARCLF Monte Carlo step (590 against 233 ns per member-step with the check removed,
    250 members, one core); the entry form takes 255, and this adapter the same as the hand-folded
    form it replaced (0.99x, interleaved). `tests/test_qp.py` checks that the two forms agree.
    """
    sg = jax.lax.stop_gradient
    psi0, psi1, l, lo, up, v, rho, lam_clf, lam_lo, lam_up = (
        sg(x) for x in (psi0, psi1, l, lo, up, v, rho, lam_clf, lam_lo, lam_up))
    b = [-psi0, -lo, up]
    mask = [jnp.isfinite(x) for x in b]
    # Rows of absent constraints are zero (as `prepare_problem` leaves them).
    b = [jnp.where(m, x, 0) for m, x in zip(mask, b)]
    one = [jnp.where(m, 1.0, 0.0).astype(v.dtype) for m in mask]
    two = jnp.asarray(2, v.dtype)
    H = [[two, None], [None, 2 * l]]
    A = [[jnp.where(mask[0], psi1, 0), -one[0]], [-one[1], None], [one[2], None]]
    return kkt_residual_of_entries(H, [None, None], A, b, mask, [v, rho], [lam_clf, lam_lo, lam_up])


def _standard_form_residual_matrix(psi0, psi1, l, lo, up, z, multipliers):
    """The reference: `scaled_kkt_residual` on the stacked standard form (tests only)."""
    H, c, A, b = scalar_slack_standard_form(psi0, psi1, l, lo, up)
    mask = jnp.isfinite(b)
    A = jnp.where(mask[:, None], A, 0)
    b = jnp.where(mask, b, 0)
    return scaled_kkt_residual(H, c, A, b, mask, z, multipliers)


def scalar_slack_standard_form(
    psi0: Float[ArrayLike, ""],
    psi1: Float[ArrayLike, ""],
    slack_weight: Float[ArrayLike, ""],
    lower: Float[ArrayLike, ""],
    upper: Float[ArrayLike, ""],
) -> tuple[
    Float[Array, "2 2"], Float[Array, " 2"], Float[Array, "3 2"], Float[Array, " 3"]
]:
    r"""The same QP in the standard form $(H, c, A, b)$ of `solve_qp`, rows `[CLF, lower, upper]`.

    Infinite bounds give $b_i = \pm\infty$; a $+\infty$ entry of `b` is an absent row for
    `ActiveSetQP` (a $-\infty$ lower bound becomes $b = +\infty$).
    """
    psi0, psi1, l, lower, upper = jnp.broadcast_arrays(
        psi0, psi1, slack_weight, lower, upper
    )
    zero, one = jnp.zeros_like(psi0), jnp.ones_like(psi0)
    H = jnp.stack([jnp.stack([2 * one, zero]), jnp.stack([zero, 2 * l])])
    A = jnp.stack(
        [jnp.stack([psi1, -one]), jnp.stack([-one, zero]), jnp.stack([one, zero])]
    )
    b = jnp.stack([-psi0, -lower, upper])
    return H, jnp.zeros_like(H[0]), A, b
