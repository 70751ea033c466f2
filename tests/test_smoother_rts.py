r"""The fixed-point smoother of `KinematicKalmanFilter` against an independent NumPy Rauch–Tung–Striebel smoother.

Spec Ch.3 §3.2 (and Ch.2 §4.4): the fixed-point smoothed estimate $\hat s_{j\mid j+L}$ equals the RTS smoothed estimate at
$j$ computed over the data $y_0, \dots, y_{j+L}$. The reference below writes the textbook filter (standard covariance
update, not the library's Joseph form) and the RTS backward pass from scratch, with the library's model and prior: the
state before the first sample is $[q_0, \dot q_0, 0]$ with covariance $\mathrm{diag}(\sigma_1^2, \sigma_2^2, 1)$, and every
sample (the first included) is a prediction followed by a measurement update of $[q, \dot q]$.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qpclbf_jax.estimators import KinematicKalmanFilter

DT = 1e-3
JERK, POS_STD, VEL_STD = 50.0, 2e-3, 5e-3


def _model():
    A = np.array([[1.0, DT, DT**2 / 2], [0.0, 1.0, DT], [0.0, 0.0, 1.0]])
    Q = JERK * np.array([[DT**5 / 20, DT**4 / 8, DT**3 / 6], [DT**4 / 8, DT**3 / 3, DT**2 / 2], [DT**3 / 6, DT**2 / 2, DT]])
    H = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    R = np.diag([POS_STD**2, VEL_STD**2])
    return A, Q, H, R


def _rts_numpy(y, m_prior, P_prior):
    """Filter y[0..N] then smooth backwards; returns filtered, smoothed means and smoothed covariances (one coordinate)."""
    A, Q, H, R = _model()
    N = y.shape[0]
    m_pred, P_pred, m_filt, P_filt = [], [], [], []
    m, P = m_prior, P_prior
    for k in range(N):
        mp, Pp = A @ m, A @ P @ A.T + Q
        K = Pp @ H.T @ np.linalg.inv(H @ Pp @ H.T + R)
        m = mp + K @ (y[k] - H @ mp)
        P = (np.eye(3) - K @ H) @ Pp
        m_pred.append(mp), P_pred.append(Pp), m_filt.append(m), P_filt.append(P)
    m_s, P_s = [None] * N, [None] * N
    m_s[-1], P_s[-1] = m_filt[-1], P_filt[-1]
    for k in range(N - 2, -1, -1):
        C = P_filt[k] @ A.T @ np.linalg.inv(P_pred[k + 1])
        m_s[k] = m_filt[k] + C @ (m_s[k + 1] - m_pred[k + 1])
        P_s[k] = P_filt[k] + C @ (P_s[k + 1] - P_pred[k + 1]) @ C.T
    return np.array(m_filt), np.array(m_s), np.array(P_s)


def _data(num, seed=0):
    """Two coordinates of a smooth motion plus white measurement noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(num) * DT
    q = np.stack([0.3 * np.sin(3 * t) + 0.1 * t**2, 0.05 * np.cos(7 * t)], axis=-1)
    qd = np.stack([0.9 * np.cos(3 * t) + 0.2 * t, -0.35 * np.sin(7 * t)], axis=-1)
    return q + POS_STD * rng.standard_normal(q.shape), qd + VEL_STD * rng.standard_normal(qd.shape)


@pytest.mark.parametrize("fixed_point, lag", [(0, 1), (7, 5), (40, 25)])
def test_fixed_point_smoother_equals_rts(fixed_point, lag):
    """At the sample where the fixed point is done, mean and covariance equal the RTS smoother over [0, j + L]."""
    kf = KinematicKalmanFilter(DT, jerk_intensity=JERK, position_std=POS_STD, velocity_std=VEL_STD, lag=lag)
    num = fixed_point + lag + 1
    q, qd = _data(num)
    step = eqx.filter_jit(kf.smoother_update)
    state = kf.smoother_init(jnp.asarray(q[0]), jnp.asarray(qd[0]))
    filtered_lib, done_at = [], []
    for k in range(num):
        state, done, smoothed, filtered = step(state, jnp.asarray(q[k]), jnp.asarray(qd[k]), jnp.asarray(k == fixed_point))
        filtered_lib.append(np.asarray(filtered))
        if bool(done):
            done_at.append(k)
            smoothed_lib, cov_lib = np.asarray(smoothed), np.asarray(state.cov[:, 3:, 3:])
    assert done_at == [fixed_point + lag]
    filtered_lib = np.array(filtered_lib)  # (num, n, 3)

    P0 = np.diag([POS_STD**2, VEL_STD**2, 1.0])
    for c in range(2):
        y = np.stack([q[:, c], qd[:, c]], axis=-1)
        m_filt, m_s, P_s = _rts_numpy(y, np.array([q[0, c], qd[0, c], 0.0]), P0)
        # The causal block is the plain Kalman filter at every sample.
        np.testing.assert_allclose(filtered_lib[:, c], m_filt, rtol=1e-9, atol=1e-9)
        # The frozen copy is the RTS estimate at the fixed point: position, velocity, acceleration.
        scale = np.array([1.0, 1.0, max(1.0, np.abs(m_s[fixed_point][2]))])
        np.testing.assert_allclose(smoothed_lib[c] / scale, m_s[fixed_point] / scale, rtol=0, atol=1e-11)  # measured 1.6e-14
        # Σ_{j|j+L} (relative to its own diagonal: the entries span 1e-6 .. 1e2).
        d = np.sqrt(np.diag(P_s[fixed_point]))
        np.testing.assert_allclose(cov_lib[c] / np.outer(d, d), P_s[fixed_point] / np.outer(d, d), rtol=0, atol=1e-10)  # 3.7e-14
        # Non-trivial: smoothing moved the acceleration away from the filtered value at j.
        assert abs(m_s[fixed_point][2] - m_filt[fixed_point][2]) > 1e-3


def test_consecutive_fixed_points_each_equal_rts():
    """Start requests while one is pending are ignored; each finished point equals RTS over the data up to its end."""
    lag = 10
    kf = KinematicKalmanFilter(DT, jerk_intensity=JERK, position_std=POS_STD, velocity_std=VEL_STD, lag=lag)
    num = 60
    q, qd = _data(num, seed=3)

    def body(s, inp):
        qk, qdk, k = inp
        s, done, smoothed, _ = kf.smoother_update(s, qk, qdk, k % 4 == 0)  # a request every 4 samples
        return s, (done, smoothed)

    _, (done, smoothed) = jax.lax.scan(body, kf.smoother_init(jnp.asarray(q[0]), jnp.asarray(qd[0])),
                                       (jnp.asarray(q), jnp.asarray(qd), jnp.arange(num)))
    done = np.nonzero(np.asarray(done))[0]
    # Fixed points at 0, then the first request after each finish: 12, 24, 36, 48 (requests at multiples of 4).
    np.testing.assert_array_equal(done, [10, 22, 34, 46, 58])
    P0 = np.diag([POS_STD**2, VEL_STD**2, 1.0])
    for end in done:
        j = end - lag
        for c in range(2):
            y = np.stack([q[: end + 1, c], qd[: end + 1, c]], axis=-1)
            _, m_s, _ = _rts_numpy(y, np.array([q[0, c], qd[0, c], 0.0]), P0)
            got = np.asarray(smoothed[end, c])
            np.testing.assert_allclose(got, m_s[j], rtol=1e-9, atol=1e-9 * max(1.0, abs(m_s[j][2])))
