r"""QP-ARCLBF (§2.3.3): neuro-adaptive inner layer + RES-RCLF and velocity-ZCBF QP, unstructured uncertainty.

Single-hidden-layer sigmoid network (2.60):
$v_{ad} = \hat G(x, u^*) = \hat W_2^T\sigma(\hat W_1^T z)$, $z = [b_{in}, x_1, x_2, u^*]$,
$\sigma(Z) = [b_\sigma, \sigma_1(Z_1), \ldots, \sigma_{n_h}(Z_{n_h})]$, $\sigma_j(Z_j) = 1/(1 + e^{-a Z_j})$.

NN concurrent-learning laws with e-modification (2.61), with $s = \xi^TP_\gamma B$:

$$\dot{\hat W}_1 = -\eta_{a1} s\,z(\hat W_2^T\dot\sigma) - \eta_{a1}\eta_e\lVert\xi\rVert\hat W_1 - \eta_{b1}\sum_i\hat\varepsilon_{ei}\,z_i(\hat W_2^T\dot\sigma_i)$$
$$\dot{\hat W}_2 = -\eta_{a2} s(\sigma - \dot\sigma\hat W_1^Tz) - \eta_{a2}\eta_e\lVert\xi\rVert\hat W_2 - \eta_{b2}\sum_i\hat\varepsilon_{ei}(\sigma_i - \dot\sigma_i\hat W_1^Tz_i)$$

$\hat\varepsilon_{ei} = \hat W_2^T\sigma(\hat W_1^Tz_i) - \hat M_i$, $\hat M = \hat{\dot x}_2 - b_0u^*$ (2.62), recomputed with the
current weights. The QP (2.63) adds the ZCBF rows (2.59) with $\hat\varepsilon_e = v_{ad,k} - \hat M_{k-1}$
(spec §5.7, causal, one sample late). Choices where the thesis is silent (spec §8): $z_k$ uses
$u^*_{k-1}$ at the sample (#19); inside the interval the network input uses the applied (held) $u^*_k$.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from .._misc import as_float
from .._validation import check_controller_sizes
from ..certificates import RESCLF
from ..laws import HistoryStack
from ..sim._signals import AbstractReference
from ._base import AbstractController
from ._siso_clf_baselines import _check_positive
from ._siso_outer_layer import make_diagnostics, outer_layer, tracking_error_state, velocity_zcbf_interval


def _safe_norm(v):
    sq = jnp.sum(v * v)
    return jnp.where(sq > 0, jnp.sqrt(jnp.where(sq > 0, sq, 1.0)), 0.0)


class NNDiscreteState(eqx.Module):
    r"""Discrete state of the NN-CL inner layer.

    Attributes:
        stack: History stack of $(z_i, \hat M_i)$.
        pending_input: $z_{k-1}$.
        pending_velocity, pending_control, pending_time: $x_{2,k-1}$, $u^*_{k-1}$, $t_{k-1}$.
        pending_valid: A previous sample exists.
        last_control: $u^*_{k-1}$ (for $z_k$), 0 at $t_0$.
        last_lumped: $\hat M_{k-1}$ (for $\hat\varepsilon_e$ in the ZCBF rows), 0 at $t_0$.
        applied_input: $z$ with the applied $u^*_k$, used by the law inside the interval.
    """

    stack: HistoryStack
    pending_input: Float[Array, " 4"]
    pending_velocity: Float[Array, ""]
    pending_control: Float[Array, ""]
    pending_time: Float[Array, ""]
    pending_valid: Bool[Array, ""]
    last_control: Float[Array, ""]
    last_lumped: Float[Array, ""]
    applied_control: Float[Array, ""]


class QPARCLBF(AbstractController):
    r"""The proposed QP-ARCLBF of §2.3.3 (spec Ch.2 §5).

    Attributes:
        reference, clf, robust_gain, slack_weight, u_max, b0: the outer layer, as in `QPCLBF`.
        barrier_gain: $\alpha_{41} = \alpha_{42} = \beta$; v_min, v_max: velocity bounds.
        W1_0: $\hat W_1(0)$, shape `(4, n_h)`; W2_0: $\hat W_2(0)$, shape `(n_h + 1,)`.
        eta_a1, eta_a2, eta_b1, eta_b2, eta_e: the gains of (2.61).
        bias_input: $b_{in}$; bias_hidden: $b_\sigma$; slope: $a_j$ (one for all units).
        record_threshold: $\varepsilon_{rec}$; capacity: stack size $m$ (static).
        exact_gradient: If True, use $\sigma_i$ instead of $\sigma_i - \dot\sigma_i\hat W_1^Tz_i$ in the
            CL term of $\dot{\hat W}_2$: NOT the thesis's law (spec §5.4 note), off by default.
    """

    reference: AbstractReference
    clf: RESCLF
    robust_gain: Float[Array, ""] = eqx.field(converter=as_float)
    slack_weight: Float[Array, ""] = eqx.field(converter=as_float)
    u_max: Float[Array, ""] = eqx.field(converter=as_float)
    barrier_gain: Float[Array, ""] = eqx.field(converter=as_float)
    W1_0: Float[Array, "4 h"] = eqx.field(converter=as_float)
    W2_0: Float[Array, " h1"] = eqx.field(converter=as_float)
    eta_a1: Float[Array, ""] = eqx.field(converter=as_float, default=1.0)
    eta_a2: Float[Array, ""] = eqx.field(converter=as_float, default=1.0)
    eta_b1: Float[Array, ""] = eqx.field(converter=as_float, default=1.0)
    eta_b2: Float[Array, ""] = eqx.field(converter=as_float, default=5.0)
    eta_e: Float[Array, ""] = eqx.field(converter=as_float, default=1.0)
    v_min: Float[Array, ""] = eqx.field(converter=as_float, default=-1.0)
    v_max: Float[Array, ""] = eqx.field(converter=as_float, default=1.0)
    b0: Float[Array, ""] = eqx.field(converter=as_float, default=1.0)
    bias_input: Float[Array, ""] = eqx.field(converter=as_float, default=1.0)
    bias_hidden: Float[Array, ""] = eqx.field(converter=as_float, default=1.0)
    slope: Float[Array, ""] = eqx.field(converter=as_float, default=1.0)
    record_threshold: Float[Array, ""] = eqx.field(converter=as_float, default=0.1)
    capacity: int = eqx.field(static=True, default=5)
    exact_gradient: bool = eqx.field(static=True, default=False)

    def __check_init__(self):
        name = type(self).__name__
        for field, zero_ok in (("robust_gain", True), ("slack_weight", False), ("u_max", False), ("barrier_gain", False),
                               ("eta_a1", True), ("eta_a2", True), ("eta_b1", True), ("eta_b2", True), ("eta_e", True),
                               ("slope", False), ("record_threshold", True)):
            _check_positive(name, field, getattr(self, field), allow_zero=zero_ok)
        if self.W1_0.ndim != 2 or self.W1_0.shape[0] != 4:
            raise ValueError(f"{name}.W1_0 must have shape (4, n_h) (z = [b_in, x1, x2, u*]), got {self.W1_0.shape}.")
        if self.W2_0.shape != (self.W1_0.shape[1] + 1,):
            raise ValueError(f"{name}.W2_0 must have shape (n_h + 1,) = ({self.W1_0.shape[1] + 1},), got {self.W2_0.shape}.")
        check_controller_sizes(name, reference=self.reference, outputs=1, clf=self.clf, clf_size=2,
                               clf_why="the RES-CLF of the error state [e, e_dot]")

    @staticmethod
    def initial_weights(key, hidden: int = 8, scale: float = 3.0, dtype=float):
        r"""$\hat W_1(0) \sim \mathcal U(-s, s)$ elementwise, $\hat W_2(0) = 0$ (spec §8 #18: units in their nonlinear range)."""
        W1 = jax.random.uniform(key, (4, hidden), dtype, -scale, scale)
        return W1, jnp.zeros((hidden + 1,), dtype)

    # --- network -------------------------------------------------------------------------
    def _hidden(self, W1, z):
        Z = W1.T @ z
        s = jax.nn.sigmoid(self.slope * Z)
        sigma = jnp.concatenate([jnp.reshape(self.bias_hidden, (1,)).astype(Z.dtype), s])
        # σ̇: (n_h + 1) × n_h, first row zero (the bias entry), spec §5.3.
        dsigma = jnp.concatenate([jnp.zeros((1, Z.shape[0]), Z.dtype), jnp.diag(self.slope * s * (1 - s))], axis=0)
        return Z, sigma, dsigma

    def network(self, W1, W2, z):
        r"""$\hat W_2^T\sigma(\hat W_1^Tz)$."""
        return jnp.dot(W2, self._hidden(W1, z)[1])

    def network_input(self, x, u_star):
        """$z = [b_{in}, x_1, x_2, u^*]$."""
        return jnp.stack([jnp.asarray(self.bias_input, x.dtype), x[0], x[1], jnp.asarray(u_star, x.dtype)])

    def init(self, t0, x0):
        r"""$\hat W(0)$; an empty stack; no pending sample."""
        dtype = x0.dtype
        zero = jnp.zeros((), dtype)
        discrete = NNDiscreteState(HistoryStack.empty(self.capacity, (1, 4), dtype), jnp.zeros((4,), dtype), zero, zero,
                                   zero, jnp.asarray(False), zero, zero, zero)
        return (self.W1_0.astype(dtype), self.W2_0.astype(dtype)), discrete

    def sample(self, t, x, weights, d):
        """Spec §5.8."""
        W1, W2 = weights
        # 2. M̂_{k-1} from the one-sample difference; commit (z_{k-1}, M̂_{k-1}).
        accel = (x[1] - d.pending_velocity) / jnp.where(d.pending_valid, t - d.pending_time, 1.0)
        lumped = jnp.where(d.pending_valid, accel - self.b0 * d.pending_control, 0.0)
        stack, _ = d.stack.record(d.pending_input, lumped, self.record_threshold, d.pending_valid)
        # 3. z_k with u*_{k-1} (breaks the algebraic loop, spec §8 #19).
        xi, y_d_ddot = tracking_error_state(self.reference, t, x)
        z = self.network_input(x, d.last_control)
        v_ad = self.network(W1, W2, z)
        # 4. ZCBF rows with ε̂_e = v_ad,k − M̂_{k-1} (spec §5.7).
        eps_hat = jnp.where(d.pending_valid, v_ad - lumped, 0.0)
        lower, upper, h = velocity_zcbf_interval(x, y_d_ddot, eps_hat, self.v_min, self.v_max, self.barrier_gain,
                                                 self.barrier_gain)
        u, v_opt, rho, status, V = outer_layer(
            self.clf, self.robust_gain, self.slack_weight, self.u_max, self.b0, xi, y_d_ddot, v_ad,
            zcbf_interval=(lower, upper),
        )
        new = NNDiscreteState(stack, z, x[1], u, t, jnp.asarray(True), u, lumped, u)
        diag = make_diagnostics(xi, V, v_opt, rho, status, h, self.u_max)
        return jnp.reshape(u, (1,)), new, diag

    def rate(self, t, x, u, weights, d):
        """The NN-CL laws (2.61) with the stack frozen over the interval."""
        W1, W2 = weights
        xi, _ = tracking_error_state(self.reference, t, x)
        _, LGV = self.clf.lie_derivatives(xi)
        s = 0.5 * LGV  # ξᵀP_γB
        z = self.network_input(x, d.applied_control)
        Z, sigma, dsigma = self._hidden(W1, z)
        xi_norm = _safe_norm(xi)
        # Stored points, with the current weights.
        stack = d.stack
        zs = stack.regressors[:, 0, :]  # (m, 4)
        Zs, sigmas, dsigmas = jax.vmap(lambda zi: self._hidden(W1, zi))(zs)
        eps = jnp.where(stack.mask, jnp.einsum("h,mh->m", W2, sigmas) - stack.targets[:, 0], 0.0)
        w2_dsigma = W2 @ dsigma  # (n_h,)
        w2_dsigmas = jnp.einsum("h,mhk->mk", W2, dsigmas)  # (m, n_h)
        dW1 = (-self.eta_a1 * s * jnp.outer(z, w2_dsigma) - self.eta_a1 * self.eta_e * xi_norm * W1
               - self.eta_b1 * jnp.einsum("m,mi,mk->ik", eps, zs, w2_dsigmas))
        regressor_now = sigma - dsigma @ Z
        regressors = sigmas if self.exact_gradient else sigmas - jnp.einsum("mhk,mk->mh", dsigmas, Zs)
        dW2 = (-self.eta_a2 * s * regressor_now - self.eta_a2 * self.eta_e * xi_norm * W2
               - self.eta_b2 * jnp.einsum("m,mh->h", eps, regressors))
        return dW1, dW2
