r"""Quadratic CLFs and the (robust) CLF rows $\Psi_0 + \Psi_1^Tv \le 0$.

Chapter 2 uses the rapidly exponentially stabilising CLF (2.27)–(2.33) with the robust term (2.38);
Chapter 3 the CARE CLF (3.23) with the IRCLF robust term (3.28); Chapter 5 the CARE CLF (5.14)–(5.18).
All share one row builder, `rclf_row`, with the robust term passed in as a precomputed scalar.
"""

import abc

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._linalg import dot, matvec, quadratic_form
from .._misc import as_float, as_inexact
from ._checks import check_positive, check_shape, check_square, check_symmetric, is_concrete
from ._pwmnc import pwmnc
from ._riccati import integrator_chain, rapid_exponential_scaling, solve_care


def _safe_norm(x: Float[Array, " *m"]) -> Float[Array, ""]:
    # Euclidean norm with gradient 0 (a valid subgradient) at x = 0 instead of NaN.
    if x.ndim == 0:
        # The same value (sqrt(x*x) = |x| in floating point) without the square root; jnp.abs alone has gradient 1 at 0.
        return jnp.where(x != 0, jnp.abs(x), jnp.zeros_like(x))
    sq = jnp.sum(x * x)
    nonzero = sq > 0
    return jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, sq, jnp.ones_like(sq))), jnp.zeros_like(sq))


def robust_term_norm(LGV: Float[ArrayLike, " *m"], robust_gain: Float[ArrayLike, ""]) -> Float[Array, ""]:
    r"""Robust term $R(\xi) = K_r\lVert L_GV\rVert$ of (2.38) (Chapter 2 convention).

    Chapter 3's (3.28) writes $R = K_r\lVert\zeta^TPE\rVert = \tfrac{K_r}{2}\lVert L_EV\rVert$; pass
    `robust_gain = Kr / 2` for it. The norm is gradient-safe at $L_GV = 0$.

    Args:
        LGV: $L_GV$, scalar or vector.
        robust_gain: $K_r \ge 0$ (traced; for an adaptive $K_r$ of (3.34) pass its current value).

    Returns:
        $R$, scalar.
    """
    return as_inexact(robust_gain) * _safe_norm(as_inexact(LGV))


def rclf_row(
    LFV: Float[ArrayLike, ""],
    LGV: Float[ArrayLike, " *m"],
    V: Float[ArrayLike, ""],
    decay_rate: Float[ArrayLike, ""],
    robust_term: Float[ArrayLike, ""] = 0.0,
) -> tuple[Float[Array, ""], Float[Array, " *m"]]:
    r"""(R)CLF row $\Psi_0 + \Psi_1^Tv \le 0$ (2.36)–(2.38), (3.31), (5.17).

    $$\Psi_0 = L_FV + c\,V + R,\qquad \Psi_1 = L_GV,$$

    with decay rate $c$ ($\alpha_3/\gamma$ in (2.37), $\alpha_Q$ in (3.25), $\eta$ in (5.18)) and a
    precomputed robust term $R$ ($K_r\lVert L_GV\rVert$ of (2.38), see `robust_term_norm`; the IRCLF
    (3.28) term; or anything else). $R = 0$ is the plain CLF row.

    Args:
        LFV: $L_FV$.
        LGV: $L_GV$, scalar (one input) or vector.
        V: $V(\xi)$.
        decay_rate: $c > 0$.
        robust_term: $R(\xi) \ge 0$.

    Returns:
        `(psi0, psi1)`; `psi1` has the shape of `LGV`.
    """
    LFV, LGV, V, decay_rate, robust_term = (as_inexact(a) for a in (LFV, LGV, V, decay_rate, robust_term))
    for name, a in (("LFV", LFV), ("V", V), ("decay_rate", decay_rate), ("robust_term", robust_term)):
        if a.ndim != 0:
            raise ValueError(f"`{name}` must be a scalar, got shape {a.shape}.")
    if LGV.ndim > 1:
        raise ValueError(f"`LGV` must be a scalar or a vector, got shape {LGV.shape}.")
    return LFV + decay_rate * V + robust_term, LGV


def clf_row_standard(
    psi0: Float[ArrayLike, ""],
    psi1: Float[ArrayLike, " *m"],
    with_slack: bool = True,
    slack_first: bool = False,
) -> tuple[Float[Array, "1 k"], Float[Array, " 1"]]:
    r"""The CLF row as one row of $A\zeta \le b$ (table of spec §4.1, (3.41)).

    With a slack, $\Psi_0 + \Psi_1^Tv \le \rho$ becomes $[\Psi_1^T,\ -1]\,[v;\ \rho] \le -\Psi_0$
    (or $[-1,\ \Psi_1^T]\,[\rho;\ v]$ with `slack_first`, the ordering of (3.41)); without,
    $\Psi_1^Tv \le -\Psi_0$.

    Args:
        psi0: $\Psi_0$, scalar.
        psi1: $\Psi_1$, scalar or vector of length $m$.
        with_slack: Add the slack column $-1$ (static).
        slack_first: Put the slack column first instead of last (static).

    Returns:
        `(a_row, b)`, shapes `(1, m + 1)` (or `(1, m)`) and `(1,)`, ready to stack with other rows.
    """
    psi0, psi1 = as_inexact(psi0), as_inexact(psi1)
    if psi0.ndim != 0 or psi1.ndim > 1:
        raise ValueError(f"`psi0` must be a scalar and `psi1` a scalar or vector, got {psi0.shape}, {psi1.shape}.")
    row = jnp.reshape(psi1, (-1,))
    if with_slack:
        s = -jnp.ones((1,), dtype=row.dtype)
        row = jnp.concatenate([s, row] if slack_first else [row, s])
    return row[None, :], -psi0[None]


class AbstractCLF(eqx.Module):
    r"""A CLF $V(\xi)$ for $\dot\xi = F\xi + G v$, with its (robust) CLF row.

    Subclasses implement `value`, `lie_derivatives` and `decay_rate`; `rclf_row` and
    `min_norm_control` are shared.
    """

    @abc.abstractmethod
    def value(self, xi: Float[Array, " n"]) -> Float[Array, ""]:
        r"""$V(\xi)$."""

    @abc.abstractmethod
    def lie_derivatives(self, xi: Float[Array, " n"]) -> tuple[Float[Array, ""], Float[Array, " *m"]]:
        """`(LFV, LGV)`."""

    @property
    @abc.abstractmethod
    def decay_rate(self) -> Float[Array, ""]:
        r"""Rate $c$ in $\dot V \le -cV$."""

    def rclf_row(
        self,
        xi: Float[ArrayLike, " n"],
        robust_gain: Float[ArrayLike, ""] = 0.0,
        robust_term: Float[ArrayLike, ""] | None = None,
    ) -> tuple[Float[Array, ""], Float[Array, " *m"]]:
        r"""$(\Psi_0, \Psi_1)$ at `xi` with decay `decay_rate` and $R = K_r\lVert L_GV\rVert$ (2.37)–(2.38).

        Args:
            xi: Error state.
            robust_gain: $K_r \ge 0$; 0 gives the plain CLF row (2.33).
            robust_term: If given, used as $R$ instead of $K_r\lVert L_GV\rVert$ (e.g. (3.28)).

        Returns:
            `(psi0, psi1)` as in the module-level `rclf_row`.
        """
        xi = as_inexact(xi)
        LFV, LGV = self.lie_derivatives(xi)
        R = robust_term_norm(LGV, robust_gain) if robust_term is None else robust_term
        return rclf_row(LFV, LGV, self.value(xi), self.decay_rate, R)

    def min_norm_control(
        self, xi: Float[ArrayLike, " n"], robust_gain: Float[ArrayLike, ""] = 0.0
    ) -> Float[Array, " *m"]:
        """PWMNC (2.39) of the (R)CLF row at `xi`."""
        return pwmnc(*self.rclf_row(xi, robust_gain))


def _quadratic_lie_derivatives(P, F, G, xi):
    # Unrolled products (`qpclbf_jax._linalg`): under vmap a dot per product would not fuse.
    P_xi = matvec(P, xi)
    LGV = dot(P_xi, G) if G.ndim == 1 else matvec(G.T, P_xi)
    return 2.0 * dot(P_xi, matvec(F, xi)), 2.0 * LGV


def _block_sizes(G) -> tuple[int, int]:
    n = np.shape(G)[0]
    m = 1 if np.ndim(G) == 1 else np.shape(G)[1]
    return n, m


def _check_quadratic(owner: str, P, F, G, Q) -> tuple[int, int]:
    n = check_square(P, f"{owner}.P")
    check_shape(F, (n, n), f"{owner}.F")
    if np.ndim(G) not in (1, 2) or np.shape(G)[0] != n:
        raise ValueError(f"`{owner}.G` must have shape ({n},) or ({n}, m), got {tuple(np.shape(G))}.")
    check_shape(Q, (n, n), f"{owner}.Q")
    check_symmetric(Q, f"{owner}.Q", definite=True)
    return _block_sizes(G)


class RESCLF(AbstractCLF):
    r"""Rapidly exponentially stabilising CLF $V_\gamma = \xi^TP_\gamma\xi$ (2.27)–(2.33).

    For the block chain $\dot\xi = F\xi + Gv$ (2.25)–(2.26) with $r$ blocks of size $m$, $P$ solves
    the CARE $F^TP + PF - PGG^TP + Q = 0$, $D_\gamma = \mathrm{diag}(I/\gamma^{r-1}, \dots, I/\gamma, I)$
    and $P_\gamma = D_\gamma PD_\gamma$ solves (2.27),
    $F^TP_\gamma + P_\gamma F - \tfrac1\gamma P_\gamma GG^TP_\gamma + \tfrac1\gamma D_\gamma QD_\gamma = 0$.
    The guaranteed decay is $\alpha_3/\gamma$ with $\alpha_3 = \lambda_{\min}(Q)/\lambda_{\max}(P)$ (2.33),
    so $\gamma$ is an inverse rate (RES-CLF's $\varepsilon$; spec §9 item 2).

    Build with `rapid_exponential_clf`. `gamma` is a traced leaf (vmap/grad over it works); `P` is
    precomputed from `Q`, so replacing `Q` with `eqx.tree_at` does not update `P`: rebuild instead.

    Attributes:
        P: CARE solution (for $\gamma = 1$).
        Q: CARE weight, symmetric positive definite.
        gamma: $\gamma > 0$.
        F: Block chain drift.
        G: Input matrix, `(n,)` for a scalar input (then $L_GV$ and $\Psi_1$ are scalars) or `(n, m)`.
        relative_degree: Number of blocks $r$ (static).

    References:
        Ames, Galloway, Sreenath, Grizzle, "Rapidly exponentially stabilizing control Lyapunov
        functions and hybrid zero dynamics", IEEE TAC, 2014.
    """

    P: Float[Array, "n n"] = eqx.field(converter=as_float)
    Q: Float[Array, "n n"] = eqx.field(converter=as_float)
    gamma: Float[Array, ""] = eqx.field(converter=as_float)
    F: Float[Array, "n n"] = eqx.field(converter=as_float)
    G: Float[Array, " n *m"] = eqx.field(converter=as_float)
    relative_degree: int = eqx.field(static=True)

    def __check_init__(self):
        n, m = _check_quadratic("RESCLF", self.P, self.F, self.G, self.Q)
        if self.gamma.ndim != 0:
            raise ValueError(f"`RESCLF.gamma` must be a scalar, got shape {self.gamma.shape}.")
        check_positive(self.gamma, "RESCLF.gamma")
        if self.relative_degree * m != n:
            raise ValueError(
                f"`RESCLF.relative_degree` times the block size must equal n = {n}, "
                f"got {self.relative_degree} x {m}."
            )
        if is_concrete(self.F) and is_concrete(self.G):
            F0, G0 = integrator_chain(self.relative_degree, m)
            if not (np.allclose(self.F, F0) and np.allclose(np.reshape(self.G, (n, m)), G0)):
                raise ValueError(
                    "`RESCLF.F`, `RESCLF.G` must be the block integrator chain of `integrator_chain("
                    f"{self.relative_degree}, {m})`: (2.27) relies on D_gamma F D_gamma^-1 = F/gamma, D_gamma G = G."
                )

    @property
    def D_gamma(self) -> Float[Array, "n n"]:
        r"""$D_\gamma = \mathrm{diag}(I/\gamma^{r-1}, \dots, I/\gamma, I)$."""
        _, m = _block_sizes(self.G)
        return jnp.diag(rapid_exponential_scaling(self.gamma, self.relative_degree, m))

    @property
    def P_gamma(self) -> Float[Array, "n n"]:
        r"""$P_\gamma = D_\gamma PD_\gamma$ (2.27)."""
        _, m = _block_sizes(self.G)
        d = rapid_exponential_scaling(self.gamma, self.relative_degree, m)
        return d[:, None] * self.P * d[None, :]

    @property
    def alpha3(self) -> Float[Array, ""]:
        r"""$\alpha_3 = \lambda_{\min}(Q)/\lambda_{\max}(P)$ (2.33); eigenvalues of $Q$ and $P$, not $P_\gamma$."""
        return jnp.linalg.eigvalsh(self.Q)[0] / jnp.linalg.eigvalsh(self.P)[-1]

    @property
    def decay_rate(self) -> Float[Array, ""]:
        r"""$\alpha_3/\gamma$, the decay rate of (2.33) and (2.37)."""
        return self.alpha3 / self.gamma

    def value(self, xi: Float[ArrayLike, " n"]) -> Float[Array, ""]:
        r"""$V_\gamma = \xi^TP_\gamma\xi$ (2.28)."""
        xi = as_inexact(xi)
        return quadratic_form(self.P_gamma, xi)

    def lie_derivatives(self, xi: Float[ArrayLike, " n"]) -> tuple[Float[Array, ""], Float[Array, " *m"]]:
        r"""$L_FV_\gamma = \xi^T(P_\gamma F + F^TP_\gamma)\xi$ and $L_GV_\gamma = 2\xi^TP_\gamma G$ (2.32)."""
        xi = as_inexact(xi)
        return _quadratic_lie_derivatives(self.P_gamma, self.F, self.G, xi)


class QuadraticCLF(AbstractCLF):
    r"""Exponential CLF $V = \xi^TP\xi$ with a free decay rate (3.23)–(3.26), (5.14)–(5.18).

    $P$ solves $F^TP + PF - PGG^TP + Q = 0$; the row is $\Psi_0 = L_FV + cV + R$, $\Psi_1 = L_GV$
    with $c = \alpha_Q$ (Chapter 3) or $\eta$ (Chapter 5). $c \le \alpha_3 = \lambda_{\min}(Q)/\lambda_{\max}(P)$
    keeps the row feasible where $\Psi_1 = 0$ (ch5 spec §3). Build with `quadratic_clf`.

    Attributes:
        P: CARE solution.
        Q: CARE weight, symmetric positive definite.
        rate: Decay rate $c > 0$.
        F: Drift of the error state.
        G: Input matrix, `(n,)` for a scalar input or `(n, m)`.
    """

    P: Float[Array, "n n"] = eqx.field(converter=as_float)
    Q: Float[Array, "n n"] = eqx.field(converter=as_float)
    rate: Float[Array, ""] = eqx.field(converter=as_float)
    F: Float[Array, "n n"] = eqx.field(converter=as_float)
    G: Float[Array, " n *m"] = eqx.field(converter=as_float)

    def __check_init__(self):
        _check_quadratic("QuadraticCLF", self.P, self.F, self.G, self.Q)
        if self.rate.ndim != 0:
            raise ValueError(f"`QuadraticCLF.rate` must be a scalar, got shape {self.rate.shape}.")
        check_positive(self.rate, "QuadraticCLF.rate")

    @property
    def alpha3(self) -> Float[Array, ""]:
        r"""$\lambda_{\min}(Q)/\lambda_{\max}(P)$, a rate that is always feasible."""
        return jnp.linalg.eigvalsh(self.Q)[0] / jnp.linalg.eigvalsh(self.P)[-1]

    @property
    def decay_rate(self) -> Float[Array, ""]:
        """The decay rate `rate`."""
        return self.rate

    def value(self, xi: Float[ArrayLike, " n"]) -> Float[Array, ""]:
        r"""$V = \xi^TP\xi$ (3.23), (5.14)."""
        xi = as_inexact(xi)
        return quadratic_form(self.P, xi)

    def lie_derivatives(self, xi: Float[ArrayLike, " n"]) -> tuple[Float[Array, ""], Float[Array, " *m"]]:
        r"""$L_FV = \xi^T(PF + F^TP)\xi$, $L_GV = 2\xi^TPG$ (3.25), (5.16)."""
        xi = as_inexact(xi)
        return _quadratic_lie_derivatives(self.P, self.F, self.G, xi)


def _chain_defaults(Q, F, G) -> tuple[Array, Array, int]:
    n = check_square(Q, "Q")
    if G is None:
        m = 1
        if F is None:
            F = integrator_chain(n, 1)[0]
        G = integrator_chain(n, 1)[1][:, 0]  # scalar input: L_GV and Psi1 are scalars
    else:
        _, m = _block_sizes(G)
        if F is None:
            if n % m:
                raise ValueError(f"`G` has {m} columns, which does not divide n = {n}.")
            F = integrator_chain(n // m, m)[0]
    return as_inexact(F), as_inexact(G), m


def rapid_exponential_clf(
    Q: Float[ArrayLike, "n n"],
    gamma: Float[ArrayLike, ""],
    F: Float[ArrayLike, "n n"] | None = None,
    G: Float[ArrayLike, " n *m"] | None = None,
) -> RESCLF:
    r"""Build the RES-CLF (2.27)–(2.33) for a block integrator-chain error state.

    Defaults: $F$ the single-input chain of length $n$ ($n = 2$: the double integrator (2.26)) and
    $G = [0, \dots, 0, 1]$ as a vector, so $L_GV$ and $\Psi_1$ are scalars. For $m$ inputs pass
    `G` with shape `(n, m)` (then $r = n/m$ blocks). `F` and `G`, when given, must be the chain of
    `integrator_chain`. $P$ comes from `solve_care(F, G, Q, I)`.

    Args:
        Q: CARE weight, symmetric positive definite.
        gamma: $\gamma > 0$, the RES-CLF's $\varepsilon$ (traced).
        F: Optional drift (block chain).
        G: Optional input matrix, `(n,)` or `(n, m)`.

    Returns:
        The `RESCLF`.

    Raises:
        ValueError: `Q` not symmetric PD, `gamma <= 0`, or mismatched / non-chain `F`, `G`.
    """
    Fa, Ga, m = _chain_defaults(Q, F, G)
    n = Fa.shape[0]
    check_shape(Q, (n, n), "Q")
    check_symmetric(Q, "Q", definite=True)
    check_positive(gamma, "gamma")
    P = solve_care(Fa, jnp.reshape(Ga, (n, m)), Q, jnp.eye(m, dtype=Fa.dtype))
    return RESCLF(P=P, Q=Q, gamma=gamma, F=Fa, G=Ga, relative_degree=n // m)


def quadratic_clf(
    Q: Float[ArrayLike, "n n"],
    decay_rate: Float[ArrayLike, ""],
    F: Float[ArrayLike, "n n"] | None = None,
    G: Float[ArrayLike, " n *m"] | None = None,
) -> QuadraticCLF:
    r"""Build the CARE CLF of (3.23) / (5.14) with decay rate `decay_rate`.

    Defaults as in `rapid_exponential_clf`; here `F`, `G` may be any stabilisable pair.

    Args:
        Q: CARE weight, symmetric positive definite.
        decay_rate: $\alpha_Q$ (3.25) or $\eta$ (5.18), $> 0$.
        F: Optional drift.
        G: Optional input matrix, `(n,)` or `(n, m)`.

    Returns:
        The `QuadraticCLF`.
    """
    Fa, Ga, m = _chain_defaults(Q, F, G)
    n = Fa.shape[0]
    check_shape(Q, (n, n), "Q")
    check_symmetric(Q, "Q", definite=True)
    check_positive(decay_rate, "decay_rate")
    P = solve_care(Fa, jnp.reshape(Ga, (n, m)), Q, jnp.eye(m, dtype=Fa.dtype))
    return QuadraticCLF(P=P, Q=Q, rate=decay_rate, F=Fa, G=Ga)
