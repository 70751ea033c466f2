"""The unrolled small solves of `qpclbf_jax._linalg` against LAPACK."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qpclbf_jax._linalg import solve_identity_plus_psd_product, solve_spd


@pytest.mark.parametrize("n", [1, 2, 3, 4, 6, 7])
def test_solve_spd_matches_lapack(n):
    rng = np.random.default_rng(n)
    for _ in range(50):
        F = rng.normal(size=(n, n))
        A = F @ F.T + 10.0 ** rng.uniform(-3, 1) * np.eye(n)  # condition numbers up to ~1e5
        b = rng.normal(size=n)
        np.testing.assert_allclose(solve_spd(jnp.asarray(A), jnp.asarray(b)), np.linalg.solve(A, b), rtol=1e-9, atol=1e-12)


def test_solve_spd_batched_matrix_right_hand_sides_and_vmap():
    rng = np.random.default_rng(0)
    F = rng.normal(size=(5, 3, 2, 2))
    A = F @ np.swapaxes(F, -1, -2) + 0.1 * np.eye(2)
    B = rng.normal(size=(5, 3, 2, 4))
    expected = np.linalg.solve(A, B)
    np.testing.assert_allclose(solve_spd(jnp.asarray(A), jnp.asarray(B)), expected, rtol=1e-10)
    np.testing.assert_allclose(jax.vmap(solve_spd)(jnp.asarray(A), jnp.asarray(B)), expected, rtol=1e-10)


@pytest.mark.parametrize("n", [1, 3, 5])
def test_identity_plus_psd_product_matches_lapack_and_its_gradient(n):
    rng = np.random.default_rng(10 + n)
    Z = rng.normal(size=(2 * n, n))
    H = Z.T @ Z  # an information matrix: PSD (rank-deficient when fewer points than n is fine too)
    eta = np.abs(rng.normal(size=n)) * 10.0
    eta[0] = 0.0  # a component with its concurrent-learning gain switched off
    A = np.eye(n) + 1e-2 * eta[:, None] * H
    b = rng.normal(size=n)
    np.testing.assert_allclose(solve_identity_plus_psd_product(jnp.asarray(A), jnp.asarray(b)), np.linalg.solve(A, b), rtol=1e-12)
    cost = lambda A, b, solve: jnp.sum(jnp.sin(solve(A, b)))
    for argnum in (0, 1):
        ours = jax.grad(cost, argnum)(jnp.asarray(A), jnp.asarray(b), solve_identity_plus_psd_product)
        lapack = jax.grad(cost, argnum)(jnp.asarray(A), jnp.asarray(b), jnp.linalg.solve)
        np.testing.assert_allclose(ours, lapack, rtol=1e-9, atol=1e-12)
