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
    parts = [jax.lax.index_in_dim(x, i, axis, keepdims=False) for i in range(x.shape[axis])]
    return functools.reduce(jnp.add, parts)


def _gi_native(V, y, M, b, mask, tol, max_iter: int, rtol: float):
    r"""Goldfarb–Idnani on a batch with the batch axes last: `V (n, k, *B)`, `M (k, k, *B)`, ..."""
    k = M.shape[0]
    bshape = M.shape[2:]
    rows = jnp.arange(k).reshape((k,) + (1,) * len(bshape))
    eye = jnp.eye(k, dtype=bool).reshape((k, k) + (1,) * len(bshape))
    diag = jnp.stack([M[i, i] for i in range(k)])
    zeros_k = jnp.zeros_like(b)
    one = jnp.ones_like(tol)

    def Vt(u):  # A z = V^T u, shape (k, *B)
        return _usum(V * u[:, None], 0)

    def Vl(lam):  # V lam, shape (n, *B)
        return _usum(V * lam[None], 1)

    def body(carry):
        u, lam, S, p, done, infeasible, it = carry
        stopped = done | infeasible
        res = Vt(u) - b
        viol = jnp.where(mask & ~S, res, -jnp.inf)
        need_new = p < 0
        p = jnp.where(need_new, jnp.argmax(viol, axis=0).astype(p.dtype), p)
        e_p = rows == p[None]
        done_now = need_new & (jnp.max(viol, axis=0) <= tol)
        # Column p of M and V, and the row-p entries, by masked sums (no gathers).
        col = _usum(jnp.where(e_p[None], M, 0), 1)
        Vp = _usum(jnp.where(e_p[None], V, 0), 1)
        s_p = _usum(jnp.where(e_p, res, 0), 0)
        Mpp = _usum(jnp.where(e_p, diag, 0), 0)
        SS = S[:, None] & S[None, :]
        dlam, _ = ldl_solve_lead(jnp.where(SS, M, eye.astype(M.dtype)), jnp.where(S, col, 0), rtol)
        dlam = jnp.where(S, dlam, 0)
        du = -(Vp - Vl(dlam))
        gamma = _usum(du * du, 0)
        dependent = gamma <= rtol * Mpp
        t_full = jnp.where(dependent, jnp.inf, s_p / jnp.where(dependent, one, gamma))
        blocks = S & (dlam > 0)
        ratios = jnp.where(blocks, lam / jnp.where(blocks, dlam, 1), jnp.inf)
        l = jnp.argmin(ratios, axis=0)
        t_part = jnp.min(ratios, axis=0)
        infeasible_now = (~done_now) & dependent & ~jnp.any(blocks, axis=0)
        full = t_full <= t_part
        stop = stopped | done_now | infeasible_now
        t = jnp.where(stop, 0, jnp.where(full, t_full, t_part))
        u_new = u + jnp.where(dependent, 0, t)[None] * du
        lam_new = jnp.where(S, lam - t[None] * dlam, lam) + jnp.where(e_p, t[None], 0)
        drop = (~full)[None] & (rows == l[None])
        add = full[None] & e_p
        S_new = jnp.where(stop[None], S, (S | add) & ~drop)
        lam_new = jnp.where(stop[None], lam, jnp.where(drop, 0, lam_new))
        u_new = jnp.where(stop[None], u, u_new)
        p_next = jnp.where(full | stop, -1, p)
        return u_new, lam_new, S_new, p_next, done | done_now, infeasible | infeasible_now, it + 1

    def cond(carry):
        *_, done, infeasible, it = carry
        return jnp.any(~(done | infeasible)) & (it < max_iter)

    init = (
        -y,
        zeros_k,
        jnp.zeros(b.shape, bool),
        jnp.full(bshape, -1, jnp.int32),
        jnp.zeros(bshape, bool),
        jnp.zeros(bshape, bool),
        jnp.array(0),
    )
    _, _, S, _, done, infeasible, _ = jax.lax.while_loop(cond, body, init)
    return S, ~infeasible, done | infeasible


@functools.lru_cache(maxsize=None)
def _gi_select(max_iter: int, rtol: float):
    @custom_vmap
    def select(V, y, M, b, mask, tol):
        out = _gi_native(*(x[..., None] for x in (V, y, M, b, mask, tol)), max_iter, rtol)
        return tuple(o[..., 0] for o in out)

    @select.def_vmap
    def _rule(axis_size, in_batched, V, y, M, b, mask, tol):
        args = [
            jnp.moveaxis(x, 0, -1) if batched else jnp.broadcast_to(x[..., None], x.shape + (axis_size,))
            for x, batched in zip((V, y, M, b, mask, tol), in_batched)
        ]
        out = _gi_native(*args, max_iter, rtol)
        return tuple(jnp.moveaxis(o, -1, 0) for o in out), (True, True, True)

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
) -> tuple[Bool[Array, " k"], Bool[Array, ""], Bool[Array, ""]]:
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
    drift). It stops when no row is violated by more than `tol`.

    All inputs must be constants of the differentiation (`jax.lax.stop_gradient`).

    Returns:
        `(active, feasible, converged)`; `converged` is False when `max_iter` steps did not suffice.

    References:
        D. Goldfarb, A. Idnani, "A numerically stable dual method for solving strictly convex
        quadratic programs", Mathematical Programming 27, 1983.
    """
    return _gi_select(max_iter, rtol)(V, y, M, b, mask, tol)
