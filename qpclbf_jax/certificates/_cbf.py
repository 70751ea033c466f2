r"""Barrier rows (ZCBF, exponential CBF), control-bound rows, and Lie derivatives by `jax.jvp`.

Every row builder returns `(A, b)` of $A\zeta \le b$ with 2-D `A` and 1-D `b`, so rows stack with
`jnp.concatenate`; `pad_columns` adds the zero columns of slack variables.
"""

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._misc import as_inexact
from ._checks import check_nonnegative, is_concrete


def _directional(fn: Callable, x: Array, directions: Array) -> Array:
    # Derivative of fn at x along each column of `directions` (n,) or (n, m): a vmap of jvp, so the
    # Jacobian of fn is never formed (cbfpy: cbfpy/cbfs/cbf.py). Input axis goes last.
    if directions.ndim == 1:
        return jax.jvp(fn, (x,), (directions,))[1]
    return jax.vmap(lambda d: jax.jvp(fn, (x,), (d,))[1], out_axes=-1)(directions.T)


def lie_derivatives(
    h_fn: Callable[[Array], Array],
    f_fn: Callable[[Array], Array],
    g_fn: Callable[[Array], Array],
    x: Float[ArrayLike, " n"],
) -> tuple[Float[Array, " *k"], Float[Array, " *k"], Float[Array, " *km"]]:
    r"""$h(x)$, $L_fh = \nabla h\cdot f$ and $L_gh = \nabla h\cdot g$ by forward-mode AD.

    Args:
        h_fn: Barrier (or Lyapunov) function, `(n,) -> ()` or `(n,) -> (k,)`.
        f_fn: Drift, `(n,) -> (n,)`.
        g_fn: Input map, `(n,) -> (n, m)`, or `(n,) -> (n,)` for a scalar input.
        x: State.

    Returns:
        `(h, Lfh, Lgh)`; `Lgh` has shape `h.shape + (m,)`, or `h.shape` when `g_fn` returns a vector.
    """
    x = as_inexact(x)
    h, Lfh = jax.jvp(h_fn, (x,), (f_fn(x),))
    return h, Lfh, _directional(h_fn, x, as_inexact(g_fn(x)))


def ecbf_lie_derivatives(
    h_fn: Callable[[Array], Array],
    f_fn: Callable[[Array], Array],
    g_fn: Callable[[Array], Array],
    x: Float[ArrayLike, " n"],
    relative_degree: int,
) -> tuple[Float[Array, " *k r_plus_1"], Float[Array, " *km"]]:
    r"""$[h, L_fh, \dots, L_f^rh]$ and $L_gL_f^{r-1}h$ for a barrier of relative degree $r$ (5.25).

    The derivatives are nested `jax.jvp`s along `f_fn` (the time-varying term $x_d^{(n)}$ of (5.24)
    enters only at the $r$-th derivative, so evaluating at fixed $t$ is exact; ch5 spec §4). The
    relative degree is not verified: $L_gL_f^jh = 0$ for $j < r - 1$ is the caller's claim.

    Args:
        h_fn: Barrier, `(n,) -> ()` or `(n,) -> (k,)`.
        f_fn: Drift, `(n,) -> (n,)`.
        g_fn: Input map, `(n,) -> (n, m)` or `(n,) -> (n,)`.
        x: State.
        relative_degree: $r \ge 1$ (static).

    Returns:
        `(h_derivs, Lg_Lf_rm1_h)`: `h_derivs` has a trailing axis of length $r + 1$ in ascending order
        $h, L_fh, \dots, L_f^rh$; `Lg_Lf_rm1_h` is shaped as in `lie_derivatives`.
    """
    r = int(relative_degree)
    if r < 1:
        raise ValueError(f"`relative_degree` must be >= 1, got {relative_degree}.")
    x = as_inexact(x)
    fns = [h_fn]
    for _ in range(r):
        fns.append(lambda y, prev=fns[-1]: jax.jvp(prev, (y,), (f_fn(y),))[1])
    h_derivs = jnp.stack([fn(x) for fn in fns], axis=-1)
    return h_derivs, _directional(fns[r - 1], x, as_inexact(g_fn(x)))


def _barrier_rows(rhs: Array, Lgh: Array, k: int, name: str) -> tuple[Array, Array]:
    # -Lgh u <= rhs, one row per barrier.
    if Lgh.size == 0 or Lgh.size % k:
        raise ValueError(f"`{name}` must have shape ({k},) + (m,) to match the barriers, got {Lgh.shape}.")
    return -jnp.reshape(Lgh, (k, -1)), jnp.reshape(rhs, (k,))


def zcbf_row(
    h: Float[ArrayLike, " *k"],
    Lfh: Float[ArrayLike, " *k"],
    Lgh: Float[ArrayLike, " *km"],
    alpha: Float[ArrayLike, " *k"] | Callable[[Array], Array],
) -> tuple[Float[Array, "k m"], Float[Array, " k"]]:
    r"""Zeroing-CBF condition $L_fh + L_gh\,u \ge -\alpha(h)$ (2.4), (2.56), written as $A u \le b$.

    $$A = -L_gh,\qquad b = L_fh + \alpha(h).$$

    Args:
        h: Barrier value(s), scalar or `(k,)`.
        Lfh: $L_fh$, same shape as `h`.
        Lgh: $L_gh$, shape `(m,)` for one barrier, or `(k,)` / `(k, m)` for `k` barriers.
        alpha: Linear gain $\alpha$ (traced; scalar or `(k,)`), giving $\alpha(h) = \alpha h$, or an
            extended class-K callable `alpha(h)`.

    Returns:
        `(A, b)`, shapes `(k, m)` and `(k,)`.

    References:
        Ames, Xu, Grizzle, Tabuada, "Control Barrier Function Based Quadratic Programs for Safety
        Critical Systems", IEEE TAC, 2017.
    """
    h, Lfh, Lgh = as_inexact(h), as_inexact(Lfh), as_inexact(Lgh)
    if Lfh.shape != h.shape or h.ndim > 1:
        raise ValueError(f"`h` must be a scalar or vector and `Lfh` have its shape {h.shape}, got {Lfh.shape}.")
    alpha_h = alpha(h) if callable(alpha) else as_inexact(alpha) * h
    return _barrier_rows(Lfh + alpha_h, Lgh, max(h.size, 1), "Lgh")


def ecbf_gains_from_poles(poles: Float[ArrayLike, " r"]) -> Float[Array, " r"]:
    r"""Gains $K = [k_1, \dots, k_r]$ with $s^r + k_1s^{r-1} + \dots + k_r = \prod_i(s + p_i)$.

    Real poles $-p_i < 0$ (Nguyen–Sreenath; ch5 spec §4 [P]). For $r = 2$: $K = [p_1 + p_2,\ p_1p_2]$;
    $p_1 = p_2 = 5$ gives the default $K = [10, 25]$.

    Args:
        poles: $p_i > 0$.

    Returns:
        `K`, in the order of (5.25) ($k_1$ multiplies $L_f^{r-1}h$, $k_r$ multiplies $h$).
    """
    p = as_inexact(poles)
    if p.ndim != 1 or p.shape[0] < 1:
        raise ValueError(f"`poles` must be a non-empty vector, got shape {p.shape}.")
    check_nonnegative(p, "poles")
    c = jnp.ones((1,), dtype=p.dtype)
    zero = jnp.zeros((1,), dtype=p.dtype)
    for i in range(p.shape[0]):  # multiply by (s + p_i)
        c = jnp.concatenate([c, zero]) + p[i] * jnp.concatenate([zero, c])
    return c[1:]


def exponential_cbf_row(
    h_derivs: Float[ArrayLike, " *k r_plus_1"],
    Lg_Lf_rm1_h: Float[ArrayLike, " *km"],
    gains: Float[ArrayLike, " r"],
) -> tuple[Float[Array, "k m"], Float[Array, " k"]]:
    r"""Exponential ZCBF row of relative degree $r$ (5.25)–(5.26), as $A v \le b$.

    $L_f^rh + L_gL_f^{r-1}h\,v \ge -KH$, with $H = [L_f^{r-1}h, \dots, L_fh, h]^T$ and
    $K = [k_1, \dots, k_r]$, so $KH = k_1L_f^{r-1}h + \dots + k_rh$ (equivalently
    $h^{(r)} + k_1h^{(r-1)} + \dots + k_rh \ge 0$). The row is

    $$A = -L_gL_f^{r-1}h,\qquad b = L_f^rh + KH.$$

    For $r = 1$ it is `zcbf_row` with $\alpha = k_1$. Use `ecbf_gains_from_poles` for $K$.

    Args:
        h_derivs: $[h, L_fh, \dots, L_f^rh]$ on the last axis (ascending, as `ecbf_lie_derivatives`
            returns), shape `(r + 1,)` or `(k, r + 1)`.
        Lg_Lf_rm1_h: $L_gL_f^{r-1}h$, shape `(m,)` for one barrier, or `(k,)` / `(k, m)`.
        gains: $K$, shape `(r,)` (shared) or `(k, r)`.

    Returns:
        `(A, b)`, shapes `(k, m)` and `(k,)`.

    References:
        Nguyen and Sreenath, "Exponential control barrier functions for enforcing high relative-degree
        safety-critical constraints", ACC, 2016.
    """
    h_derivs, Lg, K = as_inexact(h_derivs), as_inexact(Lg_Lf_rm1_h), as_inexact(gains)
    if h_derivs.ndim not in (1, 2) or h_derivs.shape[-1] < 2:
        raise ValueError(f"`h_derivs` must have shape (r + 1,) or (k, r + 1) with r >= 1, got {h_derivs.shape}.")
    r = h_derivs.shape[-1] - 1
    if K.shape[-1:] != (r,) or K.ndim > 2:
        raise ValueError(f"`gains` must have shape ({r},) or (k, {r}) to match `h_derivs`, got {K.shape}.")
    lower = h_derivs[..., :r]  # h, L_f h, ..., L_f^{r-1} h
    KH = jnp.sum(jnp.broadcast_to(K[..., ::-1], lower.shape) * lower, axis=-1)
    k = 1 if h_derivs.ndim == 1 else h_derivs.shape[0]
    return _barrier_rows(h_derivs[..., r] + KH, Lg, k, "Lg_Lf_rm1_h")


def robust_input_disturbance_rows(
    A: Float[ArrayLike, "k 1"],
    b: Float[ArrayLike, " k"],
    bound_slope: Float[ArrayLike, ""],
    bound_offset: Float[ArrayLike, ""],
    shift: Float[ArrayLike, ""],
) -> tuple[Float[Array, "2k 1"], Float[Array, " 2k"]]:
    r"""Tighten scalar-input barrier rows $A v \le b$ against an input disturbance $D$, $\lvert D\rvert \le c_0 + c_1\lvert v + w\rvert$.

    The rows of `zcbf_row` / `exponential_cbf_row` (with $A = -L_gL_f^{r-1}h$) hold for $\dot x = f + g(v + D)$,
    i.e. $L_f^rh + L_gL_f^{r-1}h\,(v + D) + KH \ge 0$ for *every* admissible $D$, iff
    $A v + \lvert A\rvert\,(c_0 + c_1\lvert v + w\rvert) \le b$. The absolute value is convex, so this is
    the pair of linear rows ($s = \pm1$)

    $$(A + s\,c_1\lvert A\rvert)\,v \le b - \lvert A\rvert\,(c_0 + s\,c_1 w).$$

    In Chapter 5, $D(\tilde\Theta) = b\,\tilde\Theta^T\hat Y$ with $\hat Y = [x_d^{(n)} + v;\ -\varphi(X)]$ is the term
    that turns the eZCBF guarantee into (5.27); with $\lvert b\rvert\lVert\tilde\Theta\rVert \le \bar\beta$,
    $\lvert D\rvert \le \bar\beta(\lvert x_d^{(n)} + v\rvert + \lVert\varphi(X)\rVert)$: $c_1 = \bar\beta$,
    $c_0 = \bar\beta\lVert\varphi\rVert$, $w = x_d^{(n)}$.

    Args:
        A: Row coefficients, shape `(k, 1)` (one scalar input).
        b: Right-hand sides, shape `(k,)`.
        bound_slope: $c_1 \ge 0$.
        bound_offset: $c_0 \ge 0$.
        shift: $w$.

    Returns:
        `(A', b')`, shapes `(2k, 1)` and `(2k,)`: the rows for $s = +1$, then $s = -1$.
    """
    A, b = as_inexact(A), as_inexact(b)
    if A.ndim != 2 or A.shape[1] != 1 or b.shape != A.shape[:1]:
        raise ValueError(f"`A` must have shape (k, 1) and `b` shape (k,), got {A.shape} and {b.shape}.")
    absA = jnp.abs(A)
    rows = [(A + s * bound_slope * absA, b - absA[:, 0] * (bound_offset + s * bound_slope * shift)) for s in (1.0, -1.0)]
    return jnp.concatenate([r[0] for r in rows]), jnp.concatenate([r[1] for r in rows])


def control_bound_rows(
    u_max: Float[ArrayLike, " *m"],
    u_min: Float[ArrayLike, " *m"] | None = None,
    input_map: Float[ArrayLike, "m p"] | None = None,
    input_offset: Float[ArrayLike, " *m"] | None = None,
) -> tuple[Float[Array, "2m p"], Float[Array, " 2m"]]:
    r"""Box input bounds $u_{min} \le u \le u_{max}$ for $u = c + Mv$, as $A v \le b$.

    $$A = \begin{bmatrix}M\\-M\end{bmatrix},\qquad b = \begin{bmatrix}u_{max} - c\\ c - u_{min}\end{bmatrix}.$$

    $M = I$, $c = 0$ bound the decision vector itself. The affine map covers the virtual-input
    rows: (2.40) with $u^* = (u_s - v)/b_0$ ($M = -1/b_0$, $c = u_s/b_0$), (3.41) with
    $u^* = B_0^{-1}(\ddot q_a^d - v - v_{ad})$, and (5.39) with $u = \hat\Theta^TY^d + \kappa v$. Any sign
    of $M$ is handled.

    Args:
        u_max: Upper bound(s), scalar or `(m,)`.
        u_min: Lower bound(s); default $-u_{max}$.
        input_map: $M$, shape `(m, p)`; default $I_m$.
        input_offset: $c$, shape `(m,)`; default 0.

    Returns:
        `(A, b)`, shapes `(2m, p)` and `(2m,)`: the $m$ upper rows, then the $m$ lower rows.

    Raises:
        ValueError: Mismatched shapes, or (when concrete) $u_{min} > u_{max}$.
    """
    u_max = jnp.atleast_1d(as_inexact(u_max))
    u_min = -u_max if u_min is None else jnp.atleast_1d(as_inexact(u_min))
    m = u_max.shape[0]
    if u_max.ndim != 1 or u_min.shape != (m,):
        raise ValueError(
            f"`u_max` and `u_min` must be scalars or vectors of one length, got {u_max.shape}, {u_min.shape}."
        )
    if is_concrete(u_max) and is_concrete(u_min) and not np.all(np.asarray(u_min) <= np.asarray(u_max)):
        raise ValueError("`u_min` must be <= `u_max` entrywise.")
    M = jnp.eye(m, dtype=u_max.dtype) if input_map is None else as_inexact(input_map)
    if M.ndim == 1 and m == 1:
        M = M[None, :]
    if M.ndim != 2 or M.shape[0] != m:
        raise ValueError(f"`input_map` must have shape ({m}, p), got {M.shape}.")
    c = jnp.zeros_like(u_max) if input_offset is None else jnp.reshape(as_inexact(input_offset), (-1,))
    if c.shape != (m,):
        raise ValueError(f"`input_offset` must have shape ({m},), got {c.shape}.")
    return jnp.concatenate([M, -M]), jnp.concatenate([u_max - c, c - u_min])


def virtual_input_bounds(
    u_s: Float[ArrayLike, " *m"], b0: Float[ArrayLike, " *m"], u_max: Float[ArrayLike, " *m"]
) -> tuple[Float[Array, " *m"], Float[Array, " *m"]]:
    r"""Interval of $v_{opt}$ for which $\lvert u^*\rvert \le u_{max}$, $u^* = (u_s - v_{opt})/b_0$ (2.6).

    $$u_s - \lvert b_0\rvert u_{max} \le v_{opt} \le u_s + \lvert b_0\rvert u_{max}$$

    (ch2 spec §4.1; the thesis rows of (2.40) assume $b_0 > 0$, this form holds for either sign).
    The interval is never empty, so (2.40) is always feasible.

    Args:
        u_s: $u_s = \ddot y_d - v_{ad}$.
        b0: Nominal control coefficient $b_0 \ne 0$.
        u_max: Torque bound $u_{max} \ge 0$.

    Returns:
        `(lower, upper)`.
    """
    u_s, b0, u_max = as_inexact(u_s), as_inexact(b0), as_inexact(u_max)
    check_nonnegative(u_max, "u_max")
    if is_concrete(b0) and np.any(np.asarray(b0) == 0):
        raise ValueError("`b0` must be nonzero (Assumption 1).")
    half_width = jnp.abs(b0) * u_max
    return u_s - half_width, u_s + half_width


def pad_columns(A: Float[ArrayLike, "k p"], before: int = 0, after: int = 0) -> Float[Array, "k q"]:
    r"""Add `before` zero columns on the left and `after` on the right of `A`.

    Places rows built on $v$ into a larger decision vector, e.g. `pad_columns(A, after=1)` for
    $\zeta = [v;\ \rho]$ of (2.40).

    Args:
        A: Row block.
        before: Zero columns to prepend (static).
        after: Zero columns to append (static).

    Returns:
        `A` with shape `(k, before + p + after)`.
    """
    A = as_inexact(A)
    if A.ndim != 2:
        raise ValueError(f"`A` must be 2-D, got shape {A.shape}.")
    return jnp.pad(A, ((0, 0), (int(before), int(after))))
