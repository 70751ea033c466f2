import jax
import jax.numpy as jnp
import numpy as np

from qpclbf_jax.estimators import KinematicKalmanFilter
from qpclbf_jax.laws import projection

DT = 1e-3
T = jnp.arange(4000) * DT


def _measurements(std, key):
    q, qd = jnp.sin(2 * T), 2 * jnp.cos(2 * T)
    k1, k2 = jax.random.split(key)
    return q + std * jax.random.normal(k1, T.shape), qd + std * jax.random.normal(k2, T.shape)


def _filter_and_smooth(std, key):
    kf = KinematicKalmanFilter(DT, jerk_intensity=10.0, position_std=max(std, 1e-6), velocity_std=max(std, 1e-6), lag=20)
    q, qd = _measurements(std, key)
    state = kf.smoother_init(q[:1], qd[:1])

    def body(s, inp):
        qk, qdk, k = inp
        s, done, smoothed, filtered = kf.smoother_update(s, qk[None], qdk[None], k % 50 == 0)
        return s, (done, smoothed[0, 2], filtered[0, 2])

    _, (done, smoothed, filtered) = jax.lax.scan(body, state, (q, qd, jnp.arange(T.shape[0])))
    return np.asarray(done), np.asarray(smoothed), np.asarray(filtered)


def test_filtered_acceleration_error_bounded_and_shrinks_with_noise():
    true = -4 * np.sin(2 * np.asarray(T))
    errors = []
    for std in (1e-2, 1e-3, 1e-4):
        _, _, filtered = _filter_and_smooth(std, jax.random.PRNGKey(1))
        errors.append(np.sqrt(np.mean((filtered[500:] - true[500:]) ** 2)))
    assert errors[0] > errors[1] > errors[2]
    assert errors[1] < 0.5


def test_fixed_point_smoother_beats_the_filter_at_the_fixed_point():
    true = -4 * np.sin(2 * np.asarray(T))
    done, smoothed, filtered = _filter_and_smooth(1e-3, jax.random.PRNGKey(2))
    idx = np.nonzero(done)[0]
    assert len(idx) > 50
    fixed_points = idx - 20  # L = 20 samples after the fixed point
    smooth_err = np.sqrt(np.mean((smoothed[idx] - true[fixed_points]) ** 2))
    filt_err = np.sqrt(np.mean((filtered[fixed_points] - true[fixed_points]) ** 2))
    assert smooth_err < 0.8 * filt_err


def test_projection_keeps_the_bound_and_property_ii():
    bound, nu = 2.0, 0.1
    # Integrate k̇ = Proj(k, y) with a persistently outward y: k must stay below bound·sqrt(1+nu).
    def body(k, _):
        return k + 1e-2 * projection(k, jnp.array([1.0, 0.5]), bound, nu), k

    _, ks = jax.lax.scan(body, jnp.array([0.5, 0.0]), None, length=5000)
    norms = np.linalg.norm(np.asarray(ks), axis=-1)
    assert norms.max() <= bound * np.sqrt(1 + nu) + 1e-6
    assert norms.max() > bound  # it does enter the boundary layer
    key = jax.random.PRNGKey(0)
    x = jax.random.normal(key, (200, 3)) * 1.5
    y = jax.random.normal(jax.random.PRNGKey(1), (200, 3))
    x_true = jax.random.normal(jax.random.PRNGKey(2), (200, 3)) * 0.5  # inside the bound
    proj = jax.vmap(lambda a, b: projection(a, b, bound, nu))(x, y)
    inner = jnp.sum(-(x - x_true) * (y - proj), axis=-1)
    assert float(jnp.max(inner)) <= 1e-12
    assert bool(jnp.all(jnp.isfinite(jax.grad(lambda a: projection(a, 1.0, bound, nu))(0.0))))
