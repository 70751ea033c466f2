r"""Straight-line products and solves for the few-by-few systems inside the closed loop.

Under `vmap` on CPU, `jnp.linalg.solve` of a 3 x 3 system is a batched LAPACK call (an LU
factorisation and two triangular solves, each a separate library call with its own overhead) at
every solver stage of every step. Unrolled at trace time, the same elimination is a few dozen
elementwise operations that XLA fuses with their neighbours. Larger systems keep LAPACK.

The same holds for products: under `vmap`, `theta @ phi(x)` or `xi @ P @ xi` with an unbatched
`theta`/`P` is an XLA `dot` over the batch. A dot is its own kernel (it fuses with nothing), wants its
batched operand laid out as `(n, batch)` (so the state is transposed into a fresh buffer first) and
is a full pass over the batch, once per solver stage. `dot`, `matvec`, `matmul` and `quadratic_form` write a
product of static length <= `UNROLL_MAX` as an unrolled sum of elementwise products instead, which
fuses with the code around it. Longer products keep `jnp`'s dot.

Unrolling is a measured choice per call site, not a rule: the inverted pendulum's drift $\theta^\top\Phi(x)$ stays an
XLA dot (`plants/_pendulum.py`), because unrolled it made the vmapped QP-ARCLF Monte Carlo member 1.8x slower while
the dot version also made the W1 surface faster (CPU time, pinned, interleaved rounds).
"""

import functools

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

UNROLL_MAX = 6  # beyond this the unrolled code grows as n^3 ops and compile time with it


def _unrolled_sum(terms):
    # Left to right, as a sequential dot accumulates.
    return functools.reduce(lambda a, b: a + b, terms)


def dot(a: Float[Array, " n"], b: Float[Array, " n"]) -> Float[Array, ""]:
    r"""$a^\top b$ of two vectors; unrolled into elementwise products when $n \le$ `UNROLL_MAX` (see the module)."""
    a, b = jnp.asarray(a), jnp.asarray(b)
    if a.ndim != 1 or b.shape != a.shape:
        raise ValueError(f"dot: `a` and `b` must be vectors of one length, got shapes {a.shape} and {b.shape}.")
    n = a.shape[0]
    if n == 0 or n > UNROLL_MAX:
        return jnp.dot(a, b)
    return _unrolled_sum(a[i] * b[i] for i in range(n))


def matvec(A: Float[Array, "n m"], x: Float[Array, " m"]) -> Float[Array, " n"]:
    r"""$Ax$; unrolled into elementwise products when $m \le$ `UNROLL_MAX` and $n \le$ `UNROLL_MAX` (see the module)."""
    A, x = jnp.asarray(A), jnp.asarray(x)
    if A.ndim != 2 or x.ndim != 1 or A.shape[1] != x.shape[0]:
        raise ValueError(f"matvec: `A` must be a matrix (n, m) and `x` a vector (m,), got shapes {A.shape} and {x.shape}.")
    n, m = A.shape
    if min(n, m) == 0 or max(n, m) > UNROLL_MAX:
        return A @ x
    return jnp.stack([_unrolled_sum(A[i, j] * x[j] for j in range(m)) for i in range(n)])


def matmul(A: Float[Array, "n k"], B: Float[Array, "k m"]) -> Float[Array, "n m"]:
    r"""$AB$; unrolled into elementwise products when $n, k, m \le$ `UNROLL_MAX` (see the module).

    A transposed operand (`A.T`) costs nothing: its entries are read in place at trace time.
    """
    A, B = jnp.asarray(A), jnp.asarray(B)
    if A.ndim != 2 or B.ndim != 2 or A.shape[1] != B.shape[0]:
        raise ValueError(f"matmul: `A` must be a matrix (n, k) and `B` a matrix (k, m), got shapes {A.shape} and {B.shape}.")
    (n, k), m = A.shape, B.shape[1]
    if min(n, k, m) == 0 or max(n, k, m) > UNROLL_MAX:
        return A @ B
    return jnp.stack([jnp.stack([_unrolled_sum(A[i, p] * B[p, j] for p in range(k)) for j in range(m)]) for i in range(n)])


def max_last(x: Float[Array, "*batch n"], initial: float | Array) -> Float[Array, "*batch"]:
    r"""`jnp.max(x, axis=-1, initial=initial)`, as a chain of elementwise maxima when $n \le$ `UNROLL_MAX`.

    Under `vmap` a reduction is a reduce kernel, and XLA's CPU reduce kernel recomputes whatever is
    fused into it once per reduced element, unvectorised; elementwise maxima fuse with their
    neighbours. NaN propagates as in `jnp.max`.
    """
    x = jnp.asarray(x)
    n = x.shape[-1]
    if n > UNROLL_MAX:
        return jnp.max(x, axis=-1, initial=initial)
    return functools.reduce(jnp.maximum, (x[..., i] for i in range(n)), jnp.full(x.shape[:-1], initial, x.dtype))


def min_last(x: Float[Array, "*batch n"], initial: float | Array) -> Float[Array, "*batch"]:
    """`jnp.min(x, axis=-1, initial=initial)`, as a chain of elementwise minima when short (see `max_last`)."""
    x = jnp.asarray(x)
    n = x.shape[-1]
    if n > UNROLL_MAX:
        return jnp.min(x, axis=-1, initial=initial)
    return functools.reduce(jnp.minimum, (x[..., i] for i in range(n)), jnp.full(x.shape[:-1], initial, x.dtype))


def any_last(x: Bool[Array, "*batch n"]) -> Bool[Array, "*batch"]:
    """`jnp.any(x, axis=-1)`, as a chain of elementwise ors when short (see `max_last`)."""
    x = jnp.asarray(x)
    n = x.shape[-1]
    if n > UNROLL_MAX:
        return jnp.any(x, axis=-1)
    return functools.reduce(jnp.logical_or, (x[..., i] for i in range(n)), jnp.zeros(x.shape[:-1], bool))


def quadratic_form(P: Float[Array, "n n"], x: Float[Array, " n"]) -> Float[Array, ""]:
    r"""$x^\top P x$ (no symmetry assumed), as `(x @ P) @ x`; unrolled when $n \le$ `UNROLL_MAX` (see the module)."""
    P, x = jnp.asarray(P), jnp.asarray(x)
    if P.ndim != 2 or x.ndim != 1 or P.shape != (x.shape[0], x.shape[0]):
        raise ValueError(f"quadratic_form: `P` must be a square matrix (n, n) and `x` a vector (n,), "
                         f"got shapes {P.shape} and {x.shape}.")
    n = x.shape[0]
    if n == 0 or n > UNROLL_MAX:
        return x @ P @ x
    return _unrolled_sum(_unrolled_sum(x[i] * P[i, j] for i in range(n)) * x[j] for j in range(n))


def cholesky_unrolled(H: Float[Array, "*batch n n"]) -> list[list[Array]]:
    r"""Lower Cholesky factor $L$ with $L L^\top = H$, as a nested list `L[i][j]` ($j \le i$).

    `H` must be positive definite (it is, by the problem form); no pivoting is needed then.
    """
    n = H.shape[-1]
    L: list[list[Array]] = [[None] * n for _ in range(n)]  # type: ignore[list-item]
    for j in range(n):
        d = H[..., j, j] - sum(
            (L[j][p] ** 2 for p in range(j)), start=jnp.zeros_like(H[..., 0, 0])
        )
        L[j][j] = jnp.sqrt(d)
        for i in range(j + 1, n):
            s = H[..., i, j] - sum(
                (L[i][p] * L[j][p] for p in range(j)),
                start=jnp.zeros_like(H[..., 0, 0]),
            )
            L[i][j] = s / L[j][j]
    return L


def forward_sub(
    L: list[list[Array]], B: Float[Array, "*batch n m"]
) -> Float[Array, "*batch n m"]:
    r"""$L^{-1} B$ for the unrolled lower factor `L` (rows of `B` along axis -2)."""
    n = len(L)
    rows = []
    for i in range(n):
        s = B[..., i, :]
        for p in range(i):
            s = s - L[i][p][..., None] * rows[p]
        rows.append(s / L[i][i][..., None])
    return jnp.stack(rows, axis=-2)


def backward_sub_t(
    L: list[list[Array]], B: Float[Array, "*batch n"]
) -> Float[Array, "*batch n"]:
    r"""$L^{-\top} B$ for the unrolled lower factor `L` and a vector `B`."""
    n = len(L)
    x: list[Array] = [None] * n  # type: ignore[list-item]
    for i in reversed(range(n)):
        s = B[..., i]
        for p in range(i + 1, n):
            s = s - L[p][i] * x[p]
        x[i] = s / L[i][i]
    return jnp.stack(x, axis=-1)


def solve_spd(A: Float[Array, "*batch n n"], b: Float[Array, "..."]) -> Float[Array, "..."]:
    r"""$A^{-1}b$ for symmetric positive definite $A$ (a mass matrix, an innovation covariance), by an unrolled Cholesky factorisation.

    `b` is a vector `(..., n)` or a matrix `(..., n, m)` of right-hand sides; leading axes of `A` and `b` broadcast.
    """
    n = A.shape[-1]
    vector = b.ndim == A.ndim - 1
    if n > UNROLL_MAX:
        return jnp.linalg.solve(A, b[..., None])[..., 0] if vector else jnp.linalg.solve(A, b)
    L = cholesky_unrolled(A)
    Y = forward_sub(L, b[..., None] if vector else b)  # L Y = B
    # L^T X = Y, column by column (the right-hand sides are few).
    X = jnp.stack([backward_sub_t(L, Y[..., j]) for j in range(Y.shape[-1])], axis=-1)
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
