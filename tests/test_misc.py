"""The elementwise contraction helper used in the closed-loop hot paths."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qpclbf_jax._misc import small_einsum, unrolled_sum


@pytest.mark.parametrize(
    "subscripts, shapes",
    [
        ("mqr,mqs->rs", [(5, 1, 2), (5, 1, 2)]),
        ("mqr,r->mq", [(5, 3, 4), (4,)]),
        ("mqr,mq->r", [(7, 2, 3), (7, 2)]),
        ("i,ij,j->", [(3,), (3, 3), (3,)]),
        ("ij,j->i", [(4, 2), (2,)]),
        ("i,im->m", [(4,), (4, 2)]),
        ("r,r->", [(2,), (2,)]),
        ("ab->ba", [(3, 2)]),
        ("abc,cd->adb", [(2, 3, 20), (20, 2)]),  # a long contracted axis falls back to jnp.sum
    ],
)
def test_small_einsum_matches_einsum(subscripts, shapes, getkey):
    operands = [jax.random.normal(getkey(), s) for s in shapes]
    np.testing.assert_allclose(small_einsum(subscripts, *operands), jnp.einsum(subscripts, *operands), rtol=1e-13, atol=1e-13)


def test_small_einsum_vmaps_and_differentiates(getkey):
    A, x = jax.random.normal(getkey(), (8, 3, 3)), jax.random.normal(getkey(), (8, 3))
    fn = lambda A, x: small_einsum("i,ij,j->", x, A, x)
    np.testing.assert_allclose(jax.vmap(fn)(A, x), jnp.einsum("bi,bij,bj->b", x, A, x), rtol=1e-13)
    np.testing.assert_allclose(jax.grad(fn, argnums=1)(A[0], x[0]), (A[0] + A[0].T) @ x[0], rtol=1e-12)


def test_small_einsum_rejects_malformed_subscripts():
    with pytest.raises(ValueError, match="operands"):
        small_einsum("ij,j->i", jnp.ones((2, 2)))
    with pytest.raises(ValueError, match="does not match"):
        small_einsum("ij,j->i", jnp.ones((2, 2)), jnp.ones((2, 2)))


def test_unrolled_sum_matches_sum(getkey):
    x = jax.random.normal(getkey(), (3, 5, 2))
    for axis in range(3):
        np.testing.assert_allclose(unrolled_sum(x, axis), jnp.sum(x, axis=axis), rtol=1e-14)
    assert unrolled_sum(jnp.ones((0, 2)), 0).shape == (2,)
