r"""Kalman filter and optimal fixed-point smoother on the kinematic chain $s = [q, \dot q, \ddot q]$.

Chapter 2 (§2.3.2 B, "fixed-point smoother" [29, 30]) and Chapter 3 (Remarks 13 and 17, (3.9))
estimate accelerations from measured positions and velocities with the same tool: a
constant-acceleration model per coordinate (spec Ch.2 §4.4):

$$s_{k+1} = A_d s_k + w_k,\quad A_d = \begin{bmatrix}1&\Delta t&\Delta t^2/2\\0&1&\Delta t\\0&0&1\end{bmatrix},\quad
Q_d = q_j\begin{bmatrix}\Delta t^5/20&\Delta t^4/8&\Delta t^3/6\\\Delta t^4/8&\Delta t^3/3&\Delta t^2/2\\\Delta t^3/6&\Delta t^2/2&\Delta t\end{bmatrix},$$

measurements $y_k = [q_k, \dot q_k] + v_k$, $R = \mathrm{diag}(\sigma_1^2, \sigma_2^2)$ (continuous white-jerk
noise of intensity $q_j$). Coordinates are independent, so every matrix is per coordinate and the
filter batches over them.

The *filtered* estimate $\hat s_{k|k}$ is causal: controllers use it for current accelerations
(Remark 17). The *fixed-point smoothed* estimate $\hat s_{j|j+L}$ of a recorded instant $t_j$ is
obtained by augmenting the state with a frozen copy $s' = s_j$ (identity dynamics, no process
noise) and filtering $L$ more samples; it is the target of recorded CL points (Remark 13).
"""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from .._linalg import solve_spd
from .._misc import as_float


def _discrete_model(dt, q_jerk, dtype):
    A = jnp.array([[1.0, dt, dt**2 / 2], [0.0, 1.0, dt], [0.0, 0.0, 1.0]], dtype=dtype)
    Q = q_jerk * jnp.array(
        [[dt**5 / 20, dt**4 / 8, dt**3 / 6], [dt**4 / 8, dt**3 / 3, dt**2 / 2], [dt**3 / 6, dt**2 / 2, dt]], dtype=dtype
    )
    return A, Q


class KalmanState(eqx.Module):
    r"""Per-coordinate mean `(n, 3)` and covariance `(n, 3, 3)` of $[q, \dot q, \ddot q]$."""

    mean: Float[Array, "n 3"]
    cov: Float[Array, "n 3 3"]


class SmootherState(eqx.Module):
    """Filter on the augmented state $[s; s']$ plus the pending fixed point.

    Attributes:
        mean: `(n, 6)`: filtered $s$ then the smoothed frozen copy $s'$.
        cov: `(n, 6, 6)`.
        active: A fixed point is being smoothed.
        age: Samples filtered since the fixed point was set.
    """

    mean: Float[Array, "n 6"]
    cov: Float[Array, "n 6 6"]
    active: Bool[Array, ""]
    age: Int[Array, ""]


class KinematicKalmanFilter(eqx.Module):
    r"""Constant-acceleration Kalman filter and fixed-point smoother (spec Ch.2 §4.4, Ch.3 (3.9)).

    Attributes:
        dt: Sample period.
        jerk_intensity: $q_j$ (default 10).
        position_std: $\sigma_1$ (default 1e-3).
        velocity_std: $\sigma_2$ (default 1e-3).
        lag: $L$, the samples of look-ahead of the fixed-point smoother (static, default 20).
    """

    dt: Float[Array, ""] = eqx.field(converter=as_float)
    jerk_intensity: Float[Array, ""] = eqx.field(converter=as_float, default=10.0)
    position_std: Float[Array, ""] = eqx.field(converter=as_float, default=1e-3)
    velocity_std: Float[Array, ""] = eqx.field(converter=as_float, default=1e-3)
    lag: int = eqx.field(static=True, default=20)

    def __check_init__(self):
        for name in ("dt", "jerk_intensity", "position_std", "velocity_std"):
            try:
                if not float(getattr(self, name)) > 0:
                    raise ValueError(f"KinematicKalmanFilter.{name} must be > 0, got {float(getattr(self, name))}.")
            except TypeError:
                pass
        if not isinstance(self.lag, int) or self.lag < 1:
            raise ValueError(f"KinematicKalmanFilter.lag must be an int >= 1, got {self.lag!r}.")

    def _model(self, dtype):
        return _discrete_model(self.dt, self.jerk_intensity, dtype)

    def _R(self, dtype):
        return jnp.diag(jnp.stack([self.position_std**2, self.velocity_std**2]).astype(dtype))

    def init(self, q0: Float[Array, " n"], qdot0: Float[Array, " n"]) -> KalmanState:
        """Start at the first measurement, zero acceleration, with a broad acceleration prior."""
        n, dtype = q0.shape[0], q0.dtype
        mean = jnp.stack([q0, qdot0, jnp.zeros_like(q0)], axis=-1)
        P0 = jnp.diag(jnp.stack([self.position_std**2, self.velocity_std**2, jnp.asarray(1.0, dtype)]).astype(dtype))
        return KalmanState(mean, jnp.broadcast_to(P0, (n, 3, 3)))

    def _predict_update(self, mean, cov, A, Q, H, y):
        mean = jnp.einsum("ij,nj->ni", A, mean)
        cov = jnp.einsum("ij,njk,lk->nil", A, cov, A) + Q[None]
        return _measurement_update(mean, cov, H, self._R(mean.dtype), y)

    def update(self, state: KalmanState, q: Float[Array, " n"], qdot: Float[Array, " n"]) -> KalmanState:
        r"""Predict one sample and update with the measurement $[q, \dot q]$."""
        A, Q = self._model(state.mean.dtype)
        H = jnp.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=state.mean.dtype)
        y = jnp.stack([q, qdot], axis=-1)
        return KalmanState(*self._predict_update(state.mean, state.cov, A, Q, H, y))

    # --- fixed-point smoother -------------------------------------------------------------
    def smoother_init(self, q0, qdot0) -> SmootherState:
        """Augmented filter, no fixed point pending."""
        base = self.init(q0, qdot0)
        n, dtype = q0.shape[0], q0.dtype
        mean = jnp.concatenate([base.mean, base.mean], axis=-1)
        cov = jnp.zeros((n, 6, 6), dtype).at[:, :3, :3].set(base.cov).at[:, 3:, 3:].set(base.cov)
        return SmootherState(mean, cov, jnp.asarray(False), jnp.asarray(0, jnp.int32))

    def smoother_update(
        self, state: SmootherState, q: Float[Array, " n"], qdot: Float[Array, " n"], start: Bool[Array, ""]
    ) -> tuple[SmootherState, Bool[Array, ""], Float[Array, "n 3"], Float[Array, "n 3"]]:
        r"""One sample of the augmented filter.

        Args:
            state: Current state.
            q: The measured positions at this sample.
            qdot: The measured velocities at this sample.
            start: Make this sample the fixed point (ignored while one is pending).

        Returns:
            `(state, done, smoothed, filtered)`: `done` is True at the sample where the fixed point
            has been smoothed over `lag` samples; `smoothed` is then $\hat s_{j|j+L}$ (per
            coordinate $[q, \dot q, \ddot q]$); `filtered` is always the causal $\hat s_{k|k}$.
        """
        dtype = state.mean.dtype
        A3, Q3 = self._model(dtype)
        H3 = jnp.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=dtype)
        return _fixed_point_step(state, A3, Q3, H3, self._R(dtype), jnp.stack([q, qdot], axis=-1), start, self.lag)


def _fixed_point_step(state: SmootherState, A3, Q3, H3, R, y, start, lag):
    r"""One sample of the augmented fixed-point smoother (spec Ch.3 §4.4), for any linear measurement $y = H_3 s + v$.

    The state is $[s_k, s_j]$ per coordinate (the running filter and the frozen copy of the fixed point $j$);
    the copy has an identity model and no process noise, so after `lag` samples its mean is the smoothed
    $\hat s_{j|j+L}$. One implementation for `KinematicKalmanFilter.smoother_update` (position and velocity
    measured) and `SignalSmoother` (one signal measured).

    Returns:
        `(state, done, smoothed, filtered)` as `KinematicKalmanFilter.smoother_update`.
    """
    dtype = state.mean.dtype
    A = jnp.zeros((6, 6), dtype).at[:3, :3].set(A3).at[3:, 3:].set(jnp.eye(3, dtype=dtype))
    Q = jnp.zeros((6, 6), dtype).at[:3, :3].set(Q3)
    H = jnp.zeros((H3.shape[0], 6), dtype).at[:, :3].set(H3)
    # Prior of this sample, then (when starting) the frozen copy := the prior (spec §4.4).
    mean = jnp.einsum("ij,nj->ni", A, state.mean)
    cov = jnp.einsum("ij,njk,lk->nil", A, state.cov, A) + Q[None]
    begin = start & ~state.active
    prior_s, prior_P = mean[:, :3], cov[:, :3, :3]
    tiled = jnp.concatenate([jnp.concatenate([prior_P, prior_P], -1), jnp.concatenate([prior_P, prior_P], -1)], -2)
    mean = jnp.where(begin, jnp.concatenate([prior_s, prior_s], -1), mean)
    cov = jnp.where(begin, tiled, cov)
    mean, cov = _measurement_update(mean, cov, H, R, y)
    active = state.active | begin
    age = jnp.where(begin, 0, jnp.where(active, state.age + 1, 0))
    done = active & (age >= lag)
    new = SmootherState(mean, cov, active & ~done, jnp.where(done, 0, age).astype(jnp.int32))
    return new, done, mean[:, 3:], mean[:, :3]


def _measurement_update(mean, cov, H, R, y):
    """Kalman measurement update of a batch `(n, s)` of states with one `H`, `R` (Joseph form for the covariance)."""
    S = jnp.einsum("ij,njk,lk->nil", H, cov, H) + R[None]
    PHt = jnp.einsum("nij,kj->nik", cov, H)
    K = jnp.swapaxes(solve_spd(S, jnp.swapaxes(PHt, -1, -2)), -1, -2)  # P Hᵀ S⁻¹ (S = H P Hᵀ + R, R ≻ 0)
    mean = mean + jnp.einsum("nij,nj->ni", K, y - jnp.einsum("ij,nj->ni", H, mean))
    # Joseph form: stays symmetric positive semidefinite over long runs.
    I_KH = jnp.eye(mean.shape[-1], dtype=mean.dtype)[None] - jnp.einsum("nij,jk->nik", K, H)
    cov = jnp.einsum("nij,njk,nlk->nil", I_KH, cov, I_KH) + jnp.einsum("nij,jk,nlk->nil", K, R, K)
    return mean, cov


class SignalSmoother(eqx.Module):
    r"""Fixed-point smoother of scalar signals measured alone (position only): the OFPS of (4.53).

    Chapter 4 identifies $\hat{\dot e}_{s,l}$, the derivative of a recorded error signal $e_s(t)$, by an optimal
    fixed-point smoother (spec Ch.4 §6 [P]): the constant-acceleration model of `KinematicKalmanFilter` per signal,
    $[e, \dot e, \ddot e]$, with the measurement $y_k = e_k + v_k$ only ($H = [1, 0, 0]$, $R = \sigma_e^2$), and the
    frozen-copy augmentation of `KinematicKalmanFilter.smoother_update`. Each signal has its own fixed point, so a
    batch of signals is `jax.vmap` over `update` (one state per signal).

    Attributes:
        dt: Sample period.
        jerk_intensity: $q_j$ of the white-jerk model.
        measurement_std: $\sigma_e$.
        lag: $N_s$, the samples of look-ahead (static).
    """

    dt: Float[Array, ""] = eqx.field(converter=as_float)
    jerk_intensity: Float[Array, ""] = eqx.field(converter=as_float, default=100.0)
    measurement_std: Float[Array, ""] = eqx.field(converter=as_float, default=1e-4)
    lag: int = eqx.field(static=True, default=50)

    def __check_init__(self):
        for name in ("dt", "jerk_intensity", "measurement_std"):
            try:
                if not float(getattr(self, name)) > 0:
                    raise ValueError(f"SignalSmoother.{name} must be > 0, got {float(getattr(self, name))}.")
            except TypeError:
                pass
        if not isinstance(self.lag, int) or self.lag < 1:
            raise ValueError(f"SignalSmoother.lag must be an int >= 1, got {self.lag!r}.")

    def init(self, y0: Float[Array, ""], position_std=None, rate_std=1.0) -> SmootherState:
        r"""One signal at $y_0$ (std `position_std`, default $\sigma_e$), zero rate and acceleration with std `rate_std`."""
        dtype = jnp.result_type(y0, float)
        mean = jnp.stack([jnp.asarray(y0, dtype), jnp.zeros((), dtype), jnp.zeros((), dtype)])
        p_std = self.measurement_std if position_std is None else jnp.asarray(position_std, dtype)
        r_var = jnp.asarray(rate_std, dtype) ** 2
        P0 = jnp.diag(jnp.stack([jnp.asarray(p_std, dtype) ** 2, r_var, r_var]))
        P0 = P0.astype(dtype)
        cov = jnp.zeros((1, 6, 6), dtype).at[0, :3, :3].set(P0).at[0, 3:, 3:].set(P0)
        return SmootherState(jnp.concatenate([mean, mean])[None], cov, jnp.asarray(False), jnp.asarray(0, jnp.int32))

    def update(
        self, state: SmootherState, y: Float[Array, ""], start: Bool[Array, ""]
    ) -> tuple[SmootherState, Bool[Array, ""], Float[Array, " 3"], Float[Array, " 3"]]:
        r"""One sample: predict, (when `start` and none pending) freeze a copy of the prior, update with $y$.

        Returns:
            `(state, done, smoothed, filtered)`: `done` is True at the sample where the fixed point has been smoothed
            over `lag` samples; `smoothed` is then $[\hat e, \hat{\dot e}, \hat{\ddot e}]_{l|l+N_s}$; `filtered` is the
            causal $\hat s_{k|k}$.
        """
        dtype = state.mean.dtype
        A3, Q3 = _discrete_model(self.dt, self.jerk_intensity, dtype)
        H3 = jnp.array([[1.0, 0.0, 0.0]], dtype=dtype)
        R = jnp.reshape(self.measurement_std**2, (1, 1)).astype(dtype)
        new, done, smoothed, filtered = _fixed_point_step(state, A3, Q3, H3, R, jnp.reshape(y, (1, 1)).astype(dtype), start, self.lag)
        return new, done, smoothed[0], filtered[0]
