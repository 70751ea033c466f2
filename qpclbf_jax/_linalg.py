"""Straight-line solves for the few-by-few systems inside the closed loop.

Under `vmap` on CPU, `jnp.linalg.solve` of a 3 x 3 system is a batched LAPACK call (an LU
factorisation and two triangular solves, each a separate library call with its own overhead) at
every solver stage of every step. Unrolled at trace time, the same elimination is a few dozen
elementwise operations that XLA fuses with their neighbours. Larger systems keep LAPACK.
"""

import jax.numpy as jnp
from jaxtyping import Array, Float

UNROLL_MAX = 6  # beyond this the unrolled code grows as n^3 ops and compile time with it


def solve_spd(A: Float[Array, "*batch n n"], b: Float[Array, "..."]) -> Float[Array, "..."]:
    r"""$A^{-1}b$ for symmetric positive definite $A$ (a mass matrix, an innovation covariance), by an unrolled Cholesky factorisation.

    `b` is a vector `(..., n)` or a matrix `(..., n, m)` of right-hand sides; leading axes of `A` and `b` broadcast.
    """
    n = A.shape[-1]
    if n > UNROLL_MAX:
        return jnp.linalg.solve(A, b) if b.ndim == A.ndim else jnp.linalg.solve(A, b[..., None])[..., 0]
    vector = b.ndim == A.ndim - 1
    B = b[..., None] if vector else b  # (..., n, m)
    zero = jnp.zeros_like(A[..., 0, 0])
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        L[j][j] = jnp.sqrt(A[..., j, j] - sum((L[j][p] ** 2 for p in range(j)), start=zero))
        for i in range(j + 1, n):
            L[i][j] = (A[..., i, j] - sum((L[i][p] * L[j][p] for p in range(j)), start=zero)) / L[j][j]
    y = [None] * n
    for i in range(n):  # L y = B
        y[i] = (B[..., i, :] - sum((L[i][p][..., None] * y[p] for p in range(i)), start=zero[..., None])) / L[i][i][..., None]
    x = [None] * n
    for i in reversed(range(n)):  # L^T x = y
        x[i] = (y[i] - sum((L[p][i][..., None] * x[p] for p in range(i + 1, n)), start=zero[..., None])) / L[i][i][..., None]
    X = jnp.stack(x, axis=-2)
    return X[..., 0] if vector else X


def solve_identity_plus_psd_product(A: Float[Array, "n n"], b: Float[Array, " n"]) -> Float[Array, " n"]:
    r"""$A^{-1}b$ for $A = I + D H$ with $D \succeq 0$ diagonal and $H \succeq 0$ (a linearly-implicit adaptation step).

    Gaussian elimination without pivoting: every leading block $I + D_kH_k$ has eigenvalues
    $\ge 1$ (it is similar to $I + D_k^{1/2}H_kD_k^{1/2}$), so no pivot vanishes.
    """
    n = A.shape[-1]
    if n > UNROLL_MAX:
        return jnp.linalg.solve(A, b)
    M = [[A[i, j] for j in range(n)] for i in range(n)]
    r = [b[i] for i in range(n)]
    for k in range(n):
        for i in range(k + 1, n):
            factor = M[i][k] / M[k][k]
            for j in range(k + 1, n):
                M[i][j] = M[i][j] - factor * M[k][j]
            r[i] = r[i] - factor * r[k]
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (r[i] - sum((M[i][j] * x[j] for j in range(i + 1, n)), start=jnp.zeros_like(b[0]))) / M[i][i]
    return jnp.stack(x)
