r"""Active-set selection by the dual method of Goldfarb and Idnani, with a batch-last vmap rule.

The selection is a constant of the differentiation (the caller re-solves the chosen set with
`kkt_solve`), so it is free to use its own batching: under `jax.vmap` a `custom_vmap` rule moves
the batch axis *last*. Every per-QP quantity is then a contiguous vector over the batch, and the
unrolled $k\times k$ factorisations become unit-stride elementwise loops; with the batch axis
first (what plain `vmap` gives) the same loops read with stride $k^2$ and ran ~5x slower on CPU.
"""

import functools

import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap
from jaxtyping import Array, Bool, Float

from ._kkt import ldl_solve_lead


def _usum(x: Array, axis: int) -> Array:
    """Sum over a short static axis as unrolled adds.

    XLA:CPU lowers a reduction over a non-minor axis to a slow loop (3 ms for a (4, 8, 10^4)
    array, against 0.2 ms for the unrolled adds, which fuse with their producers).
    """
    parts = [
        jax.lax.index_in_dim(x, i, axis, keepdims=False) for i in range(x.shape[axis])
    ]
    return functools.reduce(jnp.add, parts)


def _gi_native(V, y, M, b, mask, tol, max_iter: int, rtol: float):
    r"""Goldfarb–Idnani on a batch with the batch axes last: `V (n, k, *B)`, `b (k, *B)`, ...

    The active rows live in $m = \min(n, k)$ *slots* (the active set of the dual method is
    always linearly independent, so it never has more rows than that), each holding its column
    $V_i$, its row index and its multiplier. Per step this factorises the $m\times m$ Gram matrix
    of the slots instead of the masked $k \times k$ matrix: 4x4 instead of 8x8 for $n=4$, $k=8$.
    """
    del M  # the slots hold the columns of V, which is all the method needs
    n, k = V.shape[0], V.shape[1]
    m = min(n, k)
    bshape = V.shape[2:]
    ex = (1,) * len(bshape)
    rows = jnp.arange(k, dtype=jnp.int32).reshape((k,) + ex)
    slots = jnp.arange(m, dtype=jnp.int32).reshape((m,) + ex)
    eye_m = jnp.eye(m, dtype=V.dtype).reshape((m, m) + ex)
    one = jnp.ones_like(tol)
    zero = jnp.zeros_like(tol)
    Vnorm = jnp.sqrt(_usum(V * V, 0))  # |V_i| = |a_i|_{H^{-1}}, (k, *B)

    def body(carry):
        u, lam_s, used, srow, Vs, p, lam_p, done, infeasible, cert, it = carry
        stopped = done | infeasible
        Vtu = V * u[:, None]
        res = _usum(Vtu, 0) - b  # (A z - b), (k, *B)
        # Row-wise scale of the residual, 1 + |b_i| + |V_i| |u|: the rounding error of a_i^T z - b_i
        # is proportional to it, so `tol` is relative to it (not to the far-away z_u).
        row_scale = 1 + jnp.abs(b) + Vnorm * jnp.sqrt(_usum(u * u, 0))[None]
        in_S = functools.reduce(
            jnp.logical_or, [used[s][None] & (srow[s][None] == rows) for s in range(m)]
        )
        viol = jnp.where(mask & ~in_S, res / row_scale, -jnp.inf)
        need_new = p < 0
        p = jnp.where(need_new, jnp.argmax(viol, axis=0).astype(jnp.int32), p)
        lam_p = jnp.where(need_new, zero, lam_p)
        e_p = rows == p[None]
        done_now = need_new & (jnp.max(viol, axis=0) <= tol)
        Vp = _usum(
            jnp.where(e_p[None], V, 0), 1
        )  # column p of V without a gather, (n, *B)
        s_p = _usum(jnp.where(e_p, res, 0), 0)
        Mpp = _usum(Vp * Vp, 0)
        # Gram matrix of the used slots (identity on free slots) and the right-hand side V_S^T V_p.
        used2 = used[:, None] & used[None, :]
        G = jnp.where(used2, _usum(Vs[:, :, None] * Vs[:, None, :], 0), eye_m)
        rhs = jnp.where(used, _usum(Vs * Vp[:, None], 0), 0)
        dlam, _ = ldl_solve_lead(G, rhs, rtol)
        dlam = jnp.where(used, dlam, 0)
        du = -(Vp - _usum(Vs * dlam[None], 1))
        gamma = _usum(du * du, 0)
        dependent = gamma <= rtol * Mpp
        t_full = jnp.where(dependent, jnp.inf, s_p / jnp.where(dependent, one, gamma))
        blocks = used & (dlam > 0)
        ratios = jnp.where(blocks, lam_s / jnp.where(blocks, dlam, 1), jnp.inf)
        l = jnp.argmin(ratios, axis=0).astype(jnp.int32)
        t_part = jnp.min(ratios, axis=0)
        infeasible_now = (~stopped) & (~done_now) & dependent & ~jnp.any(blocks, axis=0)
        full = t_full <= t_part
        stop = stopped | done_now | infeasible_now
        # The Farkas vector of an infeasibility: a_p = A_S^T dlam with dlam <= 0 (nothing blocks),
        # so y = e_p - dlam_S >= 0 has A^T y = 0 and b^T y = b_p - a_p^T z < 0. The caller checks
        # it in the original coordinates (the test above is in the H^{-1} metric).
        cert_now = jnp.where(e_p, one[None], zero[None]) - functools.reduce(
            jnp.add, [jnp.where(used[s][None] & (srow[s][None] == rows), dlam[s][None], 0) for s in range(m)]
        )
        cert = jnp.where(infeasible_now[None], cert_now, cert)
        t = jnp.where(stop, zero, jnp.where(full, t_full, t_part))
        u_new = u + jnp.where(dependent, zero, t)[None] * du
        lam_s_new = jnp.where(used, lam_s - t[None] * dlam, lam_s)
        lam_p_new = lam_p + t
        # Full step: p enters the first free slot with its accumulated multiplier.
        free = jnp.argmin(used, axis=0).astype(jnp.int32)
        put = (full & ~stop)[None] & (slots == free[None])
        drop = (~full & ~stop)[None] & (slots == l[None])
        used_new = (used | put) & ~drop
        lam_s_new = jnp.where(put, lam_p_new[None], jnp.where(drop, 0, lam_s_new))
        srow_new = jnp.where(put, p[None], srow)
        Vs_new = jnp.where(put[None], Vp[:, None], Vs)
        keep = stop[None]
        return (
            jnp.where(keep, u, u_new),
            jnp.where(keep, lam_s, lam_s_new),
            jnp.where(keep, used, used_new),
            srow_new,
            Vs_new,
            jnp.where(full | stop, -1, p),
            jnp.where(stop, lam_p, lam_p_new),
            done | done_now,
            infeasible | infeasible_now,
            cert,
            it + 1,
        )

    def cond(carry):
        *_, done, infeasible, _, it = carry
        return jnp.any(~(done | infeasible)) & (it < max_iter)

    init = (
        -y,
        jnp.zeros((m,) + bshape, V.dtype),
        jnp.zeros((m,) + bshape, bool),
        jnp.zeros((m,) + bshape, jnp.int32),
        jnp.zeros((n, m) + bshape, V.dtype),
        jnp.full(bshape, -1, jnp.int32),
        zero,
        jnp.zeros(bshape, bool),
        jnp.zeros(bshape, bool),
        jnp.zeros((k,) + bshape, V.dtype),
        jnp.array(0),
    )
    out = jax.lax.while_loop(cond, body, init)
    _, lam_s, used, srow, _, _, _, done, infeasible, cert, _ = out
    in_slot = [used[s][None] & (srow[s][None] == rows) for s in range(m)]
    S = functools.reduce(jnp.logical_or, in_slot)
    lam_rows = functools.reduce(jnp.add, [jnp.where(in_slot[s], lam_s[s][None], 0) for s in range(m)])
    return S, ~infeasible, done | infeasible, lam_rows, cert


@functools.cache
def _gi_select(max_iter: int, rtol: float):
    @custom_vmap
    def select(V, y, M, b, mask, tol):
        out = _gi_native(
            *(x[..., None] for x in (V, y, M, b, mask, tol)), max_iter, rtol
        )
        return tuple(o[..., 0] for o in out)

    @select.def_vmap
    def _rule(axis_size, in_batched, V, y, M, b, mask, tol):
        args = [
            jnp.moveaxis(x, 0, -1)
            if batched
            else jnp.broadcast_to(x[..., None], x.shape + (axis_size,))
            for x, batched in zip((V, y, M, b, mask, tol), in_batched, strict=True)
        ]
        out = _gi_native(*args, max_iter, rtol)
        return tuple(jnp.moveaxis(o, -1, 0) for o in out), (True,) * len(out)

    return select


def dual_active_set(
    V: Float[Array, "n k"],
    y: Float[Array, " n"],
    M: Float[Array, "k k"],
    b: Float[Array, " k"],
    mask: Bool[Array, " k"],
    tol: Float[Array, ""],
    max_iter: int,
    rtol: float,
) -> tuple[
    Bool[Array, " k"], Bool[Array, ""], Bool[Array, ""], Float[Array, " k"], Float[Array, " k"]
]:
    r"""Optimal active set by the dual method of Goldfarb and Idnani (finite, exact).

    Works in the whitened coordinates $u = L^\top z$ (so $H = I$, $Az = V^\top u$). It starts
    from the unconstrained minimiser ($S = \emptyset$, $\lambda = 0$) and repeatedly takes the most
    violated row $p$. Adding $p$ with multiplier $t$ while the rows of $S$ stay active moves $u$
    along $\delta u = -(V_p - V_S\,\delta\lambda_S)$ with $M_{SS}\delta\lambda_S = M_{Sp}$, and
    the multipliers of $S$ along $-\delta\lambda_S$. The step is the smaller of the *full* step
    $t = (Az - b)_p / \lVert\delta u\rVert^2$ (then $p$ joins $S$) and the *partial* step at which
    a multiplier of $S$ reaches 0 (that row leaves, $p$ is kept). If $\delta u = 0$ ($a_p$
    depends on $A_S$) and no multiplier blocks, the QP is infeasible. The dual objective
    increases at every full step, so the method stops after finitely many steps. Each step
    re-solves the fixed-size masked $k\times k$ system from scratch (no factor updates, so no
    drift). It stops when no row is violated by more than `tol` relative to
    $1 + |b_i| + \lVert a_i\rVert_{H^{-1}}\lVert z\rVert_H$ (the scale of its rounding error).

    All inputs must be constants of the differentiation (`jax.lax.stop_gradient`).

    Returns:
        `(active, feasible, converged, multipliers, certificate)`; `converged` is False when
        `max_iter` steps did not suffice; `multipliers` are the method's own ($\lambda_S$, zero
        elsewhere); `certificate` is the Farkas vector $y \ge 0$ of the infeasibility (zero when
        feasible).

    References:
        D. Goldfarb, A. Idnani, "A numerically stable dual method for solving strictly convex
        quadratic programs", Mathematical Programming 27, 1983.
    """
    return _gi_select(max_iter, rtol)(V, y, M, b, mask, tol)
