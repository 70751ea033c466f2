"""Chapter 3 laws and estimator: projection-adapted K_r (3.34)–(3.36), CL on Υ (3.39)–(3.40), KF accelerations (3.9)."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings, strategies as st

from qpclbf_jax.estimators import KinematicKalmanFilter
from qpclbf_jax.laws import (
    AdaptiveRobustGain,
    ConcurrentLearning,
    HistoryStack,
    projection,
)
from qpclbf_jax.plants import FootLeg

GAIN = AdaptiveRobustGain(rate=1.0, initial=1.0, bound=3.0, tolerance=0.1)


@jax.jit
def _gain_path(gain, updates):
    return jax.lax.scan(lambda k, y: (gain.step(k, y, 1e-3),) * 2, gain.initial, updates)[1]


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**30), scale=st.floats(0.1, 1.0))
def test_robust_gain_never_exceeds_its_bound(seed, scale):
    """(3.36): K_r(t) <= Kr_max sqrt(1 + ν), and K_r is non-decreasing (y >= 0), for updates within the step limit."""
    limit = float(GAIN.max_update(1e-3))
    updates = scale * limit * jax.random.uniform(jax.random.PRNGKey(seed), (20000,))
    path = np.asarray(_gain_path(GAIN, updates))
    bound = float(GAIN.ultimate_bound)
    assert np.all(path <= bound + 1e-12) and np.all(np.diff(path) >= 0)
    assert path[-1] > 0.99 * bound  # it does saturate there (the test can fail)
    np.testing.assert_allclose(bound, 3.0 * np.sqrt(1.1), rtol=1e-12)


def test_robust_gain_rate_is_the_shared_projection():
    for k, y in [(1.0, 0.5), (3.1, 0.5), (3.2, 0.5), (3.1, 0.0)]:
        np.testing.assert_allclose(float(GAIN.derivative(k, y)), float(projection(k, y, 3.0, 0.1)), rtol=1e-14)
    g = (3.1**2 - 9.0) / 0.9
    np.testing.assert_allclose(float(GAIN.derivative(3.1, 0.5)), 0.5 * (1 - g), rtol=1e-12)  # scalar case y(1 − g)


def _foot_leg_stack(key, plant, b0, num=31):
    """Noise-free recorded points of the true foot-leg: targets T = q̈_a − B0 u from the plant's own accelerations."""
    k1, k2, k3 = jax.random.split(key, 3)
    q = 0.2 * jax.random.normal(k1, (num, 3))
    qd = jax.random.normal(k2, (num, 3))
    u = 50 * jax.random.normal(k3, (num, 1))

    def point(q, qd, u):
        qdd = plant.accelerations(q, qd, u, jnp.zeros(3))
        return plant.augmented_regressor(q, qd, qdd, u), qdd[2:] - b0 * u

    psi, targets = jax.vmap(point)(q, qd, u)
    return HistoryStack(regressors=psi, targets=targets, mask=jnp.ones((num,), bool), last=psi[-1], has_last=jnp.asarray(True))


@jax.jit
def _cl_run(key):
    plant, model = FootLeg(), FootLeg().scaled(1 / 1.4)
    b0 = model.control_map(jnp.zeros(3))
    stack = _foot_leg_stack(key, plant, b0)
    law = ConcurrentLearning(jnp.array([1.0, 1.0, 0.01]), jnp.array([1.0, 1.0, 0.01]))
    est0 = jnp.concatenate([model.parameters(), jnp.zeros(1)])
    est = jax.lax.scan(lambda e, _: (law.semi_implicit_step(e, jnp.zeros(3), stack, 1e-3), None), est0, None, length=5000)[0]
    explicit = law.derivative(est0, jnp.zeros(3), stack)
    return est, plant.augmented_parameters(b0), est0, explicit, stack.rank()


def test_cl_estimate_of_upsilon_converges_noiseless(getkey):
    """(3.39)–(3.40) with exact (noise-free) recorded data: Υ̂ → [ϑ; ΔB] once rank H = r + n_a."""
    est, upsilon, est0, explicit, rank = _cl_run(getkey())
    assert int(rank) == 3
    np.testing.assert_allclose(np.asarray(upsilon), [1.0, 1.5, 1 / 12 - 1 / 5.4227], atol=1e-4)
    np.testing.assert_allclose(np.asarray(est), np.asarray(upsilon), atol=1e-8)
    assert float(jnp.linalg.norm(est0 - upsilon)) > 0.1
    # The explicit rate points from Υ̂(0) towards Υ (descent on Σ‖ε̂_i‖²).
    assert float(explicit @ (upsilon - est0)) > 0


@jax.jit
def _kf_errors(stds, key):
    dt, t = 1e-3, jnp.arange(4000) * 1e-3
    q = jnp.stack([0.3 * jnp.sin(2.0 * t), 0.1 * jnp.cos(5.0 * t)], -1)
    qd = jnp.stack([0.6 * jnp.cos(2.0 * t), -0.5 * jnp.sin(5.0 * t)], -1)
    qdd = jnp.stack([-1.2 * jnp.sin(2.0 * t), -2.5 * jnp.cos(5.0 * t)], -1)

    def run(std):
        kf = KinematicKalmanFilter(dt, 100.0, std, 10 * std)
        noise = jax.random.normal(key, (4000, 2, 2)) * jnp.stack([std, 10 * std])[None, None, :]
        state = kf.init(q[0] + noise[0, :, 0], qd[0] + noise[0, :, 1])

        def step(s, k):
            s = kf.update(s, q[k] + noise[k, :, 0], qd[k] + noise[k, :, 1])
            return s, s.mean[:, 2]

        est = jax.lax.scan(step, state, jnp.arange(1, 4000))[1]
        err = est - qdd[1:]
        return jnp.max(jnp.abs(err[1000:])), jnp.sqrt(jnp.mean(err[1000:] ** 2))

    return jax.vmap(run)(stds)


def test_kf_acceleration_error_is_bounded_and_shrinks_with_noise(getkey):
    """(3.9), Property 5: the filtered q̈ error stays bounded, and smaller measurement noise gives a smaller error."""
    peak, rms = (np.asarray(a) for a in _kf_errors(jnp.array([1e-3, 1e-4, 1e-5]), getkey()))
    assert np.all(np.isfinite(peak)) and np.all(peak < 2.0)  # bounded (amplitudes 1.2 and 2.5 rad/s²)
    assert peak[0] > peak[1] > peak[2]
    assert rms[0] > rms[1] > rms[2]
