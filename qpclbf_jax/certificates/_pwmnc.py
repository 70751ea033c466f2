"""Pointwise min-norm control (PWMNC) (2.22), (2.39), (5.19)."""

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from .._misc import as_inexact

# |psi1|^2 below this counts as psi1 = 0: spec §3 treats |Psi1| < 1e-12 as v_opt = 0 (§8 #30).
_PSI1_SQ_TOL = 1e-24


def pwmnc(
    psi0: Float[ArrayLike, ""],
    psi1: Float[ArrayLike, " *m"],
    *,
    tol: float = _PSI1_SQ_TOL,
) -> Float[Array, " *m"]:
    r"""Pointwise min-norm control $m = \arg\min\{u^Tu : \Psi_0 + \Psi_1^Tu \le 0\}$ (2.22), (2.39).

    $$m = \begin{cases}-\dfrac{\Psi_0\,\Psi_1}{\Psi_1^T\Psi_1} & \Psi_0 > 0\\[4pt] 0 & \Psi_0 \le 0\end{cases}$$

    When $\Psi_0 > 0$ the constraint is active: $\Psi_0 + \Psi_1^Tm = 0$. It never divides by zero:
    $\Psi_1^T\Psi_1 <$ `tol` returns $0$ (for an RCLF, $\Psi_1 = 0$ implies $\Psi_0 \le 0$, spec §3).
    The division is guarded by the double-`where` trick, so gradients are finite everywhere,
    including at $\Psi_1 = 0$.

    Also a safety filter: $u = u_{nom} + $ `pwmnc(a @ u_nom - b, a)` is the closest input to
    $u_{nom}$ satisfying one row $a^Tu \le b$.

    Args:
        psi0: $\Psi_0$, scalar.
        psi1: $\Psi_1$, scalar or vector (one entry per input).
        tol: Threshold on $\Psi_1^T\Psi_1$ below which $m = 0$.

    Returns:
        $m$, with the shape of `psi1`.

    References:
        Freeman and Kokotović, "Inverse optimality in robust stabilization", SIAM J. Control
        Optim., 1996 (the PWMNC formula; Remark 1 of the thesis relates it to the QP (2.23)).
    """
    psi0 = as_inexact(psi0)
    psi1 = as_inexact(psi1)
    if psi0.ndim != 0:
        raise ValueError(f"`psi0` must be a scalar, got shape {psi0.shape}.")
    sq = jnp.sum(psi1 * psi1)
    degenerate = sq < tol
    # Double where: the unused branch never sees a zero denominator, so its gradient is finite.
    safe_sq = jnp.where(degenerate, jnp.ones_like(sq), sq)
    active = jnp.logical_and(psi0 > 0, jnp.logical_not(degenerate))
    return jnp.where(active, -psi0 * psi1 / safe_sq, jnp.zeros_like(psi1))
