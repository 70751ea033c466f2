r"""Iterative path: accelerated projected gradient on the dual, then an exact polish."""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from .._misc import as_float
from ._active_set import _solve_unconstrained, elastic_newton, finish
from ._base import AbstractQPSolver, EquilibratedRows, QPSolution, guard_solution, prepare_problem
from ._kkt import (
    ActiveSystem,
    Whitened,
    farkas_certified,
    feas_rtol,
    kkt_rtol,
    pivot_rtol,
    residual_scale,
    scaled_kkt_residual,
)


class ProjectedGradientQP(AbstractQPSolver):
    r"""Accelerated projected gradient on the dual with a fixed budget, then a KKT polish.

    With the whitened quantities of `ActiveSetQP` ($M = AH^{-1}A^\top$, $r = Az_u - b$), the dual
    of $\min \tfrac12 z^\top H z + c^\top z$ s.t. $Az \le b$ is the bound-constrained QP
    $\min_{\lambda \ge 0} \tfrac12 \lambda^\top M \lambda - r^\top\lambda$. It is solved by FISTA
    with gradient-based adaptive restart for a static `num_iters` steps (a `lax.fori_loop`; step
    $1/\lVert M \rVert_\infty$, an upper bound of $\lambda_{\max}(M)$ by Gershgorin). The rows with
    $\lambda_i > 0$ are the identified active set and the *polish* is the same differentiable
    KKT solve as `ActiveSetQP`'s: once the active set is identified the solution is exact, and
    gradients are the exact ones of the solution map. The cost per step is $O(k^2)$, independent
    of the number of subsets, which is what makes it the path for larger problems.

    **Status.** `solved` when the polished point (or its one refinement step) passes the scaled
    KKT check of `ActiveSetQP` (`scaled_kkt_residual` at most `kkt_rtol`), whatever the
    iteration count. Otherwise, if the dual drift $\delta = \lambda_T - \lambda_{T/2}$ (at least a
    quarter of $\lVert\lambda_T\rVert_\infty$) is a Farkas certificate of infeasibility checked in
    the original coordinates ($|A^\top\delta^+|_j \le$ `infeas_tol` $(|A|^\top\delta^+)_j$ and
    $b^\top\delta^+ < -$`infeas_tol` $|b|^\top\delta^+$, `farkas_certified`), the elastic relaxation
    of `ActiveSetQP` ($\min \tfrac12 z^\top Hz + c^\top z + \tfrac w2\lVert s\rVert^2$ s.t.
    $Az - s \le b$) is solved exactly and the status is `relaxed`; else the polished point is
    returned with status `max_iter`. Non-finite data or a non-PD $H$ give `invalid_input` and
    zeros, as in `ActiveSetQP`. At a weakly active row the derivative is that of the set the
    dual iterate identified ($\lambda_i > 0$ after `num_iters` steps), deterministic but not
    tied to one side as `ActiveSetQP`'s is.

    Attributes:
        num_iters: Number of dual projected-gradient steps (static).
        relax_weight: $w > 0$ of the relaxation (traced).
        max_relax_iter: Iteration budget of the relaxation's finite Newton method.
        infeas_tol: Relative tolerance of the infeasibility certificate.

    References:
        A. Beck, M. Teboulle, "A fast iterative shrinkage-thresholding algorithm", SIAM J. Imaging
        Sciences 2(1), 2009. B. O'Donoghue, E. Candès, "Adaptive restart for accelerated gradient
        schemes", Found. Comput. Math. 15, 2015. G. Banjac et al., "Infeasibility detection in
        the alternating direction method of multipliers for convex optimization", JOTA 183, 2019.
    """

    num_iters: int = eqx.field(static=True, default=500)
    relax_weight: Float[Array, ""] = eqx.field(converter=as_float, default=1e4)
    max_relax_iter: int = eqx.field(static=True, default=50)
    infeas_tol: float = eqx.field(static=True, default=1e-4)

    def solve(
        self,
        H: Float[Array, "n n"],
        c: Float[Array, " n"],
        A: Float[Array, "k n"],
        b: Float[Array, " k"],
        row_mask: Bool[Array, " k"] | None = None,
    ) -> QPSolution:
        r"""Solve $\min \tfrac12 z^\top H z + c^\top z$ s.t. $A z \le b$ iteratively, then polish.

        Args:
            H: Symmetric positive definite Hessian (only its symmetric part is used).
            c: Linear cost.
            A: Constraint matrix.
            b: Right-hand side; rows with $b_i = +\infty$ are treated as absent.
            row_mask: `False` where a row does not exist; `None` means every row exists.

        Returns:
            A `QPSolution` with status `solved`, `relaxed`, `max_iter`, `inaccurate` or
            `invalid_input`; always finite.

        Raises:
            ValueError: If a shape does not fit the problem form (checked before tracing).
        """
        H, c, A, b, mask, finite = prepare_problem(H, c, A, b, row_mask)
        dtype = H.dtype
        k = A.shape[0]
        if k == 0:
            W = Whitened(H, c, A, b)
            return guard_solution(_solve_unconstrained(W, H, c, dtype), ~finite | ~W.pd)
        # The iteration, polish and relaxation run on the equilibrated rows, as in `ActiveSetQP`.
        rows = EquilibratedRows(A, b, mask)
        A, b = rows.A_s, rows.b_s
        W = Whitened(H, c, A, b)
        invalid = ~finite | ~W.pd
        w = jnp.asarray(self.relax_weight, dtype=dtype)
        rtol = pivot_rtol(dtype)
        sg = jax.lax.stop_gradient
        M, r = sg(W.M), sg(W.r)
        tol = feas_rtol(dtype) * residual_scale(r, mask)
        lam, lam_half = _fista(M, r, mask, self.num_iters)

        # The polish on the identified set, judged by the same scaled KKT check as ActiveSetQP
        # (not by the iteration count): a degenerate set (duplicate rows sharing a multiplier)
        # gives a singular system whose failed pivots are replaced, which still yields the exact
        # point, and the check says so.
        active = mask & (lam > 0)
        zeros = jnp.zeros((k,), dtype)
        polish = ActiveSystem(W, active, zeros, rtol)
        z0, lam0 = polish.solve()
        z1, lam1 = polish.refine(H, c, A, b, z0, lam0)
        kkt_tol = kkt_rtol(dtype)
        # On the user's rows with unscaled multipliers, as in `finish`.
        passed = (
            jnp.minimum(
                scaled_kkt_residual(H, c, rows.A, rows.b, mask, z0, rows.multipliers(lam0)),
                scaled_kkt_residual(H, c, rows.A, rows.b, mask, z1, rows.multipliers(lam1)),
            )
            <= kkt_tol
        )

        # Infeasibility: the dual drift over the second half of the budget (on an infeasible QP
        # the dual iterates diverge linearly, so the drift is about half of |lambda_T|; requiring
        # that rules out a merely slow convergence), checked as a Farkas certificate in the
        # original coordinates.
        delta = lam - lam_half
        dn = jnp.max(jnp.abs(delta))
        drifting = (dn > 0) & (dn >= 0.25 * jnp.max(jnp.abs(lam)))
        infeasible = (
            (~passed)
            & (~invalid)
            & drifting
            & farkas_certified(A, b, mask, delta, self.infeas_tol, self.infeas_tol)
        )
        active_relax, converged = elastic_newton(
            W, b, mask, rows.relax_weights(w), ~infeasible, self.max_relax_iter, rtol, tol
        )
        # exact_converged=False: a polished point that fails the check is `max_iter` (the budget
        # did not identify the active set).
        sol = finish(
            W, H, c, rows, mask, w, ~infeasible, active, active_relax, converged,
            jnp.array(True), jnp.array(False), rtol,
        )
        return guard_solution(sol, invalid)


def _fista(
    M: Float[Array, "k k"],
    r: Float[Array, " k"],
    mask: Bool[Array, " k"],
    num_iters: int,
) -> tuple[Float[Array, " k"], Float[Array, " k"]]:
    r"""FISTA with adaptive restart on $\min_{\lambda\ge0,\ \lambda_{\bar{\text{mask}}} = 0} \tfrac12\lambda^\top M\lambda - r^\top\lambda$.

    Returns the last iterate and the one at half the budget (for the infeasibility test).
    """
    Lc = jnp.max(jnp.sum(jnp.abs(M), axis=1))
    step = 1 / jnp.where(Lc > 0, Lc, 1)
    zero = jnp.zeros_like(r)

    def body(_, carry):
        lam, mu, t, _ = carry
        grad = M @ mu - r
        lam_new = jnp.where(mask, jnp.maximum(mu - step * grad, 0), 0)
        t_new = 0.5 * (1 + jnp.sqrt(1 + 4 * t * t))
        # Restart the momentum when the step goes uphill (O'Donoghue & Candès, gradient scheme).
        restart = grad @ (lam_new - lam) > 0
        beta = jnp.where(restart, 0, (t - 1) / t_new)
        mu_new = lam_new + beta * (lam_new - lam)
        t_new = jnp.where(restart, jnp.ones_like(t), t_new)
        return lam_new, mu_new, t_new, lam

    one = jnp.ones_like(r[0])
    half = num_iters // 2
    carry = jax.lax.fori_loop(0, half, body, (zero, zero, one, zero))
    lam_half = carry[0]
    lam, *_ = jax.lax.fori_loop(half, num_iters, body, carry)
    return lam, lam_half
