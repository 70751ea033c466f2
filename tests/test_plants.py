import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qpclbf_jax.plants import InvertedPendulum


def test_pendulum_vector_field_is_2_86():
    plant = InvertedPendulum(theta=jnp.array([1.3, -0.7]), b=1.5)
    x, u, d = jnp.array([0.4, -1.2]), jnp.array([0.8]), jnp.array([0.25])
    dx = plant.vector_field(0.0, x, u, d)
    expected = 1.3 * np.sin(0.4) - 0.7 * (-1.2) * 1.2 + 1.5 * 0.8 + 0.25
    np.testing.assert_allclose(np.asarray(dx), [-1.2, expected], rtol=1e-14)
    np.testing.assert_allclose(plant.drift(x), jnp.dot(plant.theta, plant.regressor(x)), rtol=1e-14)


@pytest.mark.parametrize("x", [[0.4, -1.2], [-2.0, 0.7], [0.0, 0.0], [3.0, 1e-3]])
def test_pendulum_basis_derivatives_match_the_plain_expression(x):
    # The basis has a hand-written JVP (elementwise, for a cheap transpose); its first and second
    # derivatives, forward and reverse, must be those of the expression itself.
    x = jnp.asarray(x, jnp.float64)
    plain = lambda z: jnp.stack([jnp.sin(z[0]), z[1] * jnp.abs(z[1])])
    basis = InvertedPendulum().regressor
    np.testing.assert_allclose(basis(x), plain(x), rtol=0, atol=0)
    for transform in (jax.jacfwd, jax.jacrev):
        np.testing.assert_allclose(transform(basis)(x), transform(plain)(x), rtol=1e-15, atol=1e-15)
    np.testing.assert_allclose(jax.hessian(lambda z: jnp.sum(basis(z) * jnp.array([0.3, -1.1])))(x),
                               jax.hessian(lambda z: jnp.sum(plain(z) * jnp.array([0.3, -1.1])))(x), rtol=1e-14, atol=1e-15)
    # and against central differences, independently of JAX's own rules
    h = 1e-6
    fd = np.stack([(np.asarray(plain(x + h * e)) - np.asarray(plain(x - h * e))) / (2 * h) for e in np.eye(2)], axis=1)
    np.testing.assert_allclose(jax.jacrev(basis)(x), fd, atol=2e-6)  # O(h) at the kink of x|x|


def test_perturbation_is_multiplicative_on_both_components():
    plant = InvertedPendulum().perturbed(0.5, -0.25)
    np.testing.assert_allclose(np.asarray(plant.theta), [1.5, -1.5])
    np.testing.assert_allclose(float(plant.b), 0.75)


def test_perturbation_vmaps_over_a_grid():
    grid = jnp.linspace(-0.5, 0.5, 11)
    plants = jax.vmap(lambda a, b: InvertedPendulum().perturbed(a, b))(grid, grid)
    assert plants.theta.shape == (11, 2)


@pytest.mark.parametrize("kwargs, match", [(dict(theta=jnp.zeros(3)), "theta"), (dict(b=jnp.ones(2)), "b")])
def test_pendulum_rejects_bad_shapes(kwargs, match):
    with pytest.raises(ValueError, match=match):
        InvertedPendulum(**kwargs)
