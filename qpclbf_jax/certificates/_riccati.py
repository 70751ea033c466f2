r"""Continuous algebraic Riccati equation (CARE) and the rapid-exponential scaling $D_\gamma$.

The CARE $A^TP + PA - PBR^{-1}B^TP + Q = 0$ gives the CLF matrix of every chapter: (2.27) in
Chapter 2, (3.23) in Chapter 3 and the CARE after (5.14) in Chapter 5.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._misc import as_inexact
from ._checks import check_positive, check_shape, check_square, check_symmetric


def _sym(M: Float[Array, "n n"]) -> Float[Array, "n n"]:
    return 0.5 * (M + M.T)


def care_residual(
    A: Float[ArrayLike, "n n"],
    B: Float[ArrayLike, "n m"],
    Q: Float[ArrayLike, "n n"],
    R: Float[ArrayLike, "m m"],
    P: Float[ArrayLike, "n n"],
) -> Float[Array, "n n"]:
    r"""Residual $A^TP + PA - PBR^{-1}B^TP + Q$ of the CARE.

    Args:
        A: Drift matrix.
        B: Input matrix.
        Q: State weight.
        R: Input weight (invertible).
        P: Candidate solution.

    Returns:
        The residual matrix; it is zero at a solution.
    """
    A, B, Q, R, P = (as_inexact(a) for a in (A, B, Q, R, P))
    K = jnp.linalg.solve(R, B.T @ P)
    return A.T @ P + P @ A - P @ B @ K + Q


def _solve_lyapunov(Ac: Float[Array, "n n"], C: Float[Array, "n n"]) -> Float[Array, "n n"]:
    r"""Solve $A_c^TX + XA_c + C = 0$ by Kronecker vectorisation (fine for $n \lesssim 15$).

    With row-major `reshape`, $\mathrm{vec}(MXN) = (M\otimes N^T)\,\mathrm{vec}(X)$, so the operator is
    $A_c^T\otimes I + I\otimes A_c^T$. It is invertible when $A_c$ is Hurwitz.
    """
    n = Ac.shape[0]
    eye = jnp.eye(n, dtype=Ac.dtype)
    L = jnp.kron(Ac.T, eye) + jnp.kron(eye, Ac.T)
    return jnp.linalg.solve(L, -C.reshape(n * n)).reshape(n, n)


# Jitted so that eager calls (and finite-difference checks) reuse one compiled kernel per shape.
@functools.partial(jax.jit, static_argnums=(4, 5))
def _care_sign(A, B, Q, R, num_sign_iterations: int, num_newton_steps: int):
    """Primal CARE solve: matrix-sign Newton iteration, then Newton-Kleinman refinement."""
    n = A.shape[0]
    dtype = A.dtype
    S = B @ jnp.linalg.solve(R, B.T)
    # Hamiltonian matrix; its stable invariant subspace is range([I; P]) (Laub 1979).
    H = jnp.block([[A, -S], [-Q, -A.T]])

    def sign_step(_, Z):
        # Determinant scaling c = |det Z|^{1/(2n)} (Byers 1987) makes convergence fast from the
        # first step; once Z = sign(H), det Z = ±1, c = 1 and the iteration is a fixed point.
        _, logabsdet = jnp.linalg.slogdet(Z)
        c = jnp.exp(logabsdet / (2 * n))
        return 0.5 * (Z / c + c * jnp.linalg.inv(Z))

    W = jax.lax.fori_loop(0, num_sign_iterations, sign_step, H)
    # (W + I)[I; P] = 0  =>  [W12; W22 + I] P = -[W11 + I; W21]   (overdetermined, least squares).
    eye = jnp.eye(n, dtype=dtype)
    lhs = jnp.concatenate([W[:n, n:], W[n:, n:] + eye], axis=0)
    rhs = -jnp.concatenate([W[:n, :n] + eye, W[n:, :n]], axis=0)
    P = _sym(jnp.linalg.lstsq(lhs, rhs)[0])

    def newton_step(_, P):
        # Newton-Kleinman in residual form: (A - SP)^T X + X (A - SP) + Res(P) = 0, P <- P + X.
        # The residual form keeps the correction small, so the final residual is near round-off.
        res = A.T @ P + P @ A - P @ S @ P + Q
        return _sym(P + _solve_lyapunov(A - S @ P, _sym(res)))

    return jax.lax.fori_loop(0, num_newton_steps, newton_step, P)


@functools.partial(jax.custom_jvp, nondiff_argnums=(4, 5))
def _care(A, B, Q, R, num_sign_iterations, num_newton_steps):
    return _care_sign(A, B, _sym(Q), _sym(R), num_sign_iterations, num_newton_steps)


@_care.defjvp
@functools.partial(jax.jit, static_argnums=(0, 1))
def _care_jvp(num_sign_iterations, num_newton_steps, primals, tangents):
    # Implicit differentiation of the CARE. With K = R^{-1} B^T P and A_c = A - BK, differentiating
    # A^T P + P A - P B R^{-1} B^T P + Q = 0 (d(R^{-1}) = -R^{-1} dR R^{-1}, R = R^T) gives
    #   A_c^T dP + dP A_c + [dA^T P + P dA - P dB K - K^T dB^T P + K^T dR K + dQ] = 0.
    # The tangent map is linear in (dA, dB, dQ, dR), so reverse mode transposes it.
    A, B, Q, R = primals
    dA, dB, dQ, dR = tangents
    P = _care(A, B, Q, R, num_sign_iterations, num_newton_steps)
    dQ, dR, R = _sym(dQ), _sym(dR), _sym(R)
    K = jnp.linalg.solve(R, B.T @ P)
    C = dA.T @ P + P @ dA - P @ dB @ K - K.T @ dB.T @ P + K.T @ dR @ K + dQ
    dP = _sym(_solve_lyapunov(A - B @ K, _sym(C)))
    return P, dP


def solve_care(
    A: Float[ArrayLike, "n n"],
    B: Float[ArrayLike, "n m"],
    Q: Float[ArrayLike, "n n"],
    R: Float[ArrayLike, "m m"] | None = None,
    *,
    num_sign_iterations: int = 40,
    num_newton_steps: int = 2,
) -> Float[Array, "n n"]:
    r"""Stabilising solution of the CARE $A^TP + PA - PBR^{-1}B^TP + Q = 0$.

    Method: Newton iteration for the matrix sign function of the Hamiltonian
    $H = \begin{bmatrix}A & -BR^{-1}B^T\\ -Q & -A^T\end{bmatrix}$ with determinant scaling,
    $Z_{k+1} = \tfrac12(Z_k/c_k + c_kZ_k^{-1})$, $c_k = \lvert\det Z_k\rvert^{1/(2n)}$, run for a fixed
    number of steps (`lax.fori_loop`). $P$ spans the stable invariant subspace
    $\ker(\mathrm{sign}(H) + I) = \mathrm{range}[I;\,P]$ and is read off by least squares. Then
    `num_newton_steps` Newton-Kleinman steps (Lyapunov solves by Kronecker vectorisation) bring the
    residual to round-off. Derivatives are **not** taken through the iterations: a `jax.custom_jvp`
    solves the Lyapunov equation of the differentiated CARE,

    $$A_c^T\,dP + dP\,A_c + dA^TP + P\,dA - P\,dB\,K - K^TdB^TP + K^TdR\,K + dQ = 0,$$

    with $K = R^{-1}B^TP$ and $A_c = A - BK$, so `jax.jvp`, `jax.grad` and `jax.vmap` all work.

    `Q` and `R` are symmetrised, $(Q + Q^T)/2$, before use, so derivatives w.r.t. them are symmetric.
    Cost is $O(n^6)$ in the Lyapunov solves; intended for $n \lesssim 15$.

    Args:
        A: Drift matrix.
        B: Input matrix. $(A, B)$ must be stabilisable and $(Q^{1/2}, A)$ detectable, so that the
            Hamiltonian has no imaginary-axis eigenvalues (not checked).
        Q: State weight, symmetric positive semidefinite.
        R: Input weight, symmetric positive definite; `None` means $I_m$.
        num_sign_iterations: Static number of sign-function steps (40 is ample for well-posed
            problems; extra steps are harmless once converged).
        num_newton_steps: Static number of Newton-Kleinman refinement steps.

    Returns:
        The symmetric stabilising solution `P`; $A - BR^{-1}B^TP$ is Hurwitz.

    Raises:
        ValueError: On mismatched shapes, or (for concrete inputs) `Q` not symmetric PSD or `R` not
            symmetric PD.

    References:
        Roberts, "Linear model reduction and solution of the algebraic Riccati equation by use of the
        sign function", Int. J. Control, 1980. Byers, "Solving the algebraic Riccati equation with the
        matrix sign function", Linear Algebra Appl., 1987. Kleinman, "On an iterative technique for
        Riccati equation computations", IEEE TAC, 1968.
    """
    n = check_square(A, "A")
    if np.ndim(B) != 2 or np.shape(B)[0] != n:
        raise ValueError(f"`B` must have shape ({n}, m), got {tuple(np.shape(B))}.")
    m = np.shape(B)[1]
    check_shape(Q, (n, n), "Q")
    if R is None:
        R = np.eye(m)
    check_shape(R, (m, m), "R")
    check_symmetric(Q, "Q", definite=False)
    check_symmetric(R, "R", definite=True)
    A, B, Q, R = (as_inexact(a) for a in (A, B, Q, R))
    return _care(A, B, Q, R, int(num_sign_iterations), int(num_newton_steps))


def care_integrator_chain(q_diag: Float[ArrayLike, " r"]) -> Float[Array, "r r"]:
    r"""Closed-form CARE solution for the integrator chain of length $r \in \{1, 2\}$, $R = 1$.

    For $r = 2$, $F = \begin{bmatrix}0&1\\0&0\end{bmatrix}$, $G = [0,\ 1]^T$ and
    $Q = \mathrm{diag}(q_1, q_2)$, the CARE $F^TP + PF - PGG^TP + Q = 0$ gives
    $p_{12} = \sqrt{q_1}$, $p_{22} = \sqrt{q_2 + 2\sqrt{q_1}}$, $p_{11} = p_{12}p_{22}$
    (Chapter 2 §2.3.2 A, Chapter 5 after (5.14)); $Q = I$ gives
    $P = \begin{bmatrix}\sqrt3&1\\1&\sqrt3\end{bmatrix}$. For $r = 1$ ($F = 0$, $G = 1$),
    $P = \sqrt{q_1}$. Longer chains have no comparably simple closed form (the closed-loop
    polynomial comes from a spectral factorisation); use `solve_care`. For a vector chain with
    block weights $\mathrm{diag}(q_1I_m, q_2I_m)$ the solution is `kron(P, eye(m))`.

    Args:
        q_diag: Diagonal of $Q$, positive, shape `(1,)` or `(2,)`.

    Returns:
        `P`, shape `(r, r)`.

    Raises:
        ValueError: If `q_diag` has another length, or (when concrete) a non-positive entry.
    """
    if np.ndim(q_diag) != 1 or np.shape(q_diag)[0] not in (1, 2):
        raise ValueError(f"`q_diag` must have shape (1,) or (2,), got {tuple(np.shape(q_diag))}.")
    check_positive(q_diag, "q_diag")
    q = as_inexact(q_diag)
    if q.shape[0] == 1:
        return jnp.sqrt(q).reshape(1, 1)
    p12 = jnp.sqrt(q[0])
    p22 = jnp.sqrt(q[1] + 2.0 * p12)
    return jnp.stack([jnp.stack([p12 * p22, p12]), jnp.stack([p12, p22])])


def integrator_chain(
    relative_degree: int, block_size: int = 1
) -> tuple[Float[Array, "n n"], Float[Array, "n m"]]:
    r"""Block Brunovsky form $(F, G)$ of an error state with `relative_degree` blocks of size $m$.

    $F$ has identity blocks on the block superdiagonal and $G = [0;\ \dots;\ 0;\ I_m]$, so
    $n = r\,m$. For $r = 2$, $m = 1$ this is (2.26); for general $m$ it is (3.21); for $m = 1$ it is
    (5.11).

    Args:
        relative_degree: Number of blocks $r \ge 1$ (static).
        block_size: Block size $m \ge 1$ (static).

    Returns:
        `(F, G)`, shapes `(r m, r m)` and `(r m, m)`.
    """
    r, m = int(relative_degree), int(block_size)
    if r < 1 or m < 1:
        raise ValueError(f"`relative_degree` and `block_size` must be >= 1, got {r} and {m}.")
    F = np.kron(np.eye(r, k=1), np.eye(m))
    G = np.kron(np.eye(r)[:, -1:], np.eye(m))
    return as_inexact(F), as_inexact(G)


def rapid_exponential_scaling(
    gamma: Float[ArrayLike, ""], relative_degree: int, block_size: int = 1
) -> Float[Array, " n"]:
    r"""Diagonal of $D_\gamma = \mathrm{diag}(I_m/\gamma^{r-1},\ \dots,\ I_m/\gamma,\ I_m)$.

    For $r = 2$ this is the $D_\gamma = \mathrm{diag}(1/\gamma, 1)$ of (2.27); for general $r$ it is the
    $\varepsilon$-scaling of the Ames et al. RES-CLF with $\varepsilon = \gamma$. It satisfies
    $D_\gamma F D_\gamma^{-1} = F/\gamma$ and $D_\gamma G = G$ for the chain of `integrator_chain`,
    which is what makes (2.27) hold.

    Args:
        gamma: Scaling $\gamma > 0$ (traced).
        relative_degree: Number of blocks $r$ (static).
        block_size: Block size $m$ (static).

    Returns:
        The diagonal of $D_\gamma$, shape `(r m,)`.
    """
    gamma = as_inexact(gamma)
    powers = np.repeat(np.arange(relative_degree - 1, -1, -1, dtype=float), block_size)
    return gamma ** (-jnp.asarray(powers, dtype=gamma.dtype))
