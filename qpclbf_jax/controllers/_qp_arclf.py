r"""QP-ARCLF (§2.3.2): concurrent-learning inner layer + RES-RCLF QP outer layer, structured uncertainty.

$$u^* = \frac1{b_0}(\ddot y_d - v_{opt} - v_{ad}),\qquad v_{ad} = \hat\theta^T\Phi(x)\qquad (2.6),\ (2.8)$$

$$\dot{\hat\theta} = -\eta_a\Phi(x)\,\xi^TP_\gamma G - \eta_b\sum_i \Phi(x_i)\,\hat\varepsilon_{ei},\qquad
\hat\varepsilon_{ei} = \hat\theta^T\Phi(x_i) - \hat f(x_i),\quad \hat f(x_i) = \hat{\dot x}_2(t_i) - b_0u_i \qquad (2.41)-(2.42)$$

$v_{opt}$ solves (2.40) exactly (closed form of the QP core). Recorded points live on the shared
`HistoryStack` (Remark 5); $\hat\varepsilon_{ei}$ is recomputed with the current $\hat\theta$ at every
evaluation, as the proof requires. The acceleration at a recorded point comes from either

- `"difference"` (spec §8 #12 default): $(x_{2,k} - x_{2,k-1})/(t_k - t_{k-1})$, committed one sample
  later. Under the zero-order hold ($u$ constant on $[t_{k-1}, t_k]$) this is *exactly* the interval mean
  $\frac1{\Delta t}\int_{t_{k-1}}^{t_k}\dot x_2\,dt = \theta^T\bar\Phi + b\,u_{k-1}$ with
  $\bar\Phi = \frac1{\Delta t}\int\Phi(x(t))\,dt$, so the regressor it is stored with decides the error
  (`pairing`, the thesis is silent, spec §8 #12):

  - `"interval"` (default): $\bar\Phi \approx \tfrac12(\Phi(x_{k-1}) + \Phi(x_k))$ (trapezoid), $O(\Delta t^2)$, and
    exact whenever $\theta^T\Phi(x(t))$ is linear in $t$ over the interval (constant jerk);
  - `"midpoint"`: $\Phi(\tfrac12(x_{k-1} + x_k))$, also $O(\Delta t^2)$;
  - `"backward"`: $\Phi(x_{k-1})$, the literal one-sample pairing, off by $\tfrac{\Delta t}2\,\theta^T\dot\Phi$ ($O(\Delta t)$).

  All three are causal (both ends are known at $t_k$). At the nominal E2.2 cell the final stack's
  least-squares RMS residual is 8.7e-6 with `"backward"`, 8.7e-9 with `"midpoint"` and 1.6e-9 with
  `"interval"` (θ_ls = [1.00038, −0.99899], [1.0000001, −0.9999999], [1.0000002, −0.9999998]); or
- `"smoother"`: the optimal fixed-point Kalman smoother of `estimators` ($L$ samples of delay;
  one pending point at a time), the thesis's "fixed-point smoother".
"""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from .._linalg import dot
from .._misc import as_float
from .._validation import check_controller_sizes, regressor_size
from ..certificates import RESCLF
from ..estimators import KinematicKalmanFilter, SmootherState
from ..laws import HistoryStack
from ..plants._base import AbstractSecondOrderPlant
from ..sim._signals import AbstractReference
from ._base import AbstractController
from ._siso_clf_baselines import _check_positive
from ._siso_outer_layer import make_diagnostics, outer_layer, tracking_error_state


PAIRINGS = ("interval", "midpoint", "backward")


def difference_point(regressor_fn, pairing: str, previous_state, previous_regressor, state):
    r"""The regressor stored with the backward-difference target over $[t_{k-1}, t_k]$ (see `pairing`).

    Args:
        regressor_fn: $x \mapsto \Phi(x)$.
        pairing: `"interval"`, `"midpoint"` or `"backward"`.
        previous_state: $x_{k-1}$.
        previous_regressor: $\Phi(x_{k-1})$ (already evaluated at $t_{k-1}$).
        state: $x_k$.
    """
    if pairing == "interval":
        return 0.5 * (previous_regressor + regressor_fn(state))
    if pairing == "midpoint":
        return regressor_fn(0.5 * (previous_state + state))
    return previous_regressor


class PendingSample(eqx.Module):
    """The last sample, committed to the stack once its acceleration is known."""

    regressor: Float[Array, " r"]
    state: Float[Array, " n"]
    control: Float[Array, ""]
    time: Float[Array, ""]
    valid: Bool[Array, ""]


class CLDiscreteState(eqx.Module):
    r"""Discrete state of the CL inner layer.

    Attributes:
        stack: The history stack $(\Phi_i, \hat f_i)$.
        pending: The previous sample (difference mode).
        smoother: The fixed-point smoother (smoother mode; `None` in difference mode).
        smoothing_regressor: $\Phi$ at the fixed point being smoothed (`None` in difference mode).
        smoothing_control: $u$ applied at that fixed point (`None` in difference mode).
    """

    stack: HistoryStack
    pending: PendingSample
    smoother: SmootherState | None
    smoothing_regressor: Float[Array, " r"] | None
    smoothing_control: Float[Array, ""] | None


class QPARCLF(AbstractController):
    r"""The proposed QP-ARCLF of §2.3.2 (spec Ch.2 §4).

    Attributes:
        reference: Desired output $y_d(t)$.
        model: Supplies the known basis $\Phi(x)$ (`regressor`); its parameters are not used.
        clf: RES-CLF (2.27)–(2.33).
        robust_gain: $K_r \ge 0$ (2.38).
        slack_weight: $l > 0$ (2.40).
        u_max: Torque bound.
        b0: Nominal control coefficient.
        eta_a: $\eta_a \ge 0$, instantaneous adaptation gain.
        eta_b: $\eta_b \ge 0$, concurrent-learning gain.
        theta0: $\hat\theta(0)$.
        record_threshold: $\varepsilon_{rec}$ of the novelty test.
        capacity: History-stack size $m_{max}$ (static).
        derivative: `"difference"` or `"smoother"` (static).
        pairing: Regressor paired with a difference target: `"interval"` (default), `"midpoint"` or
            `"backward"` (the literal $\Phi(x_{k-1})$), see the module docstring (static).
        smoother: The Kalman fixed-point smoother used in smoother mode.
    """

    reference: AbstractReference
    model: AbstractSecondOrderPlant
    clf: RESCLF
    robust_gain: Float[Array, ""] = eqx.field(converter=as_float)
    slack_weight: Float[Array, ""] = eqx.field(converter=as_float)
    u_max: Float[Array, ""] = eqx.field(converter=as_float)
    eta_a: Float[Array, ""] = eqx.field(converter=as_float)
    eta_b: Float[Array, ""] = eqx.field(converter=as_float)
    theta0: Float[Array, " r"] = eqx.field(converter=as_float)
    b0: Float[Array, ""] = eqx.field(converter=as_float, default=1.0)
    record_threshold: Float[Array, ""] = eqx.field(converter=as_float, default=0.1)
    capacity: int = eqx.field(static=True, default=5)
    derivative: str = eqx.field(static=True, default="difference")
    pairing: str = eqx.field(static=True, default="interval")
    smoother: KinematicKalmanFilter | None = None

    def __check_init__(self):
        name = type(self).__name__
        for field, zero_ok in (("robust_gain", True), ("slack_weight", False), ("u_max", False), ("eta_a", True),
                               ("eta_b", True), ("record_threshold", True)):
            _check_positive(name, field, getattr(self, field), allow_zero=zero_ok)
        if self.derivative not in ("difference", "smoother"):
            raise ValueError(f"{name}.derivative must be 'difference' or 'smoother', got {self.derivative!r}.")
        if self.pairing not in PAIRINGS:
            raise ValueError(f"{name}.pairing must be one of {PAIRINGS}, got {self.pairing!r}.")
        if self.derivative == "smoother" and self.smoother is None:
            raise ValueError(f"{name}.smoother must be a KinematicKalmanFilter when derivative='smoother'.")
        if not isinstance(self.capacity, int) or self.capacity < 1:
            raise ValueError(f"{name}.capacity must be an int >= 1, got {self.capacity!r}.")
        r = regressor_size(self.model, 2) if isinstance(self.model, AbstractSecondOrderPlant) else None
        check_controller_sizes(name, reference=self.reference, outputs=1, clf=self.clf, clf_size=2, theta0=self.theta0,
                               theta_size=r, clf_why="the RES-CLF of the error state [e, e_dot]",
                               theta_why="one weight per entry of the model's regressor Phi(x)")

    def init(self, t0, x0):
        r"""$\hat\theta(0)$; an empty stack; no pending sample."""
        dtype = x0.dtype
        r = self.theta0.shape[0]
        theta0 = self.theta0.astype(dtype)
        zero = jnp.zeros((), dtype)
        pending = PendingSample(jnp.zeros((r,), dtype), jnp.zeros_like(x0), zero, zero, jnp.asarray(False))
        stack = HistoryStack.empty(self.capacity, (1, r), dtype)
        if self.derivative == "difference":
            # No smoother state at all: the closed loop's carry (and reverse mode's tape of it, one copy per
            # step under checkpoint="step") then holds only what this mode uses, half of it otherwise.
            return theta0, CLDiscreteState(stack, pending, None, None, None)
        smoother = self.smoother.smoother_init(x0[:1], x0[1:2])
        return theta0, CLDiscreteState(stack, pending, smoother, jnp.zeros((r,), dtype), zero)

    def _record(self, discrete: CLDiscreteState, t, x):
        """Commit the data point whose acceleration became available at this sample."""
        stack = discrete.stack
        if self.derivative == "difference":
            p = discrete.pending
            accel = (x[1] - p.state[1]) / jnp.where(p.valid, t - p.time, 1.0)
            regressor = difference_point(self.model.regressor, self.pairing, p.state, p.regressor, x)
            stack, _ = stack.record(regressor, accel - self.b0 * p.control, self.record_threshold, p.valid)
            return discrete, stack, None
        phi = self.model.regressor(x)
        start = stack.is_novel(phi, self.record_threshold)  # a pre-check before spending the smoother on a point
        smoother, done, smoothed, _ = self.smoother.smoother_update(discrete.smoother, x[:1], x[1:2], start)
        target = smoothed[0, 2] - self.b0 * discrete.smoothing_control
        stack, _ = stack.record(discrete.smoothing_regressor, target, self.record_threshold, done)
        began = start & ~discrete.smoother.active
        return eqx.tree_at(lambda d: d.smoother, discrete, smoother), stack, (began, phi)

    def sample(self, t, x, theta_hat, discrete):
        """Spec §4.5: commit the pending point, then (2.6) with $v_{opt}$ from (2.40)."""
        discrete, stack, smoothing = self._record(discrete, t, x)
        xi, y_d_ddot = tracking_error_state(self.reference, t, x)
        phi = self.model.regressor(x)
        v_ad = jnp.dot(theta_hat, phi)  # not `_linalg.dot`: measured slower here (see `HistoryStack.history_term`)
        u, v_opt, rho, status, V = outer_layer(
            self.clf, self.robust_gain, self.slack_weight, self.u_max, self.b0, xi, y_d_ddot, v_ad
        )
        new = self._keep_sample(discrete, stack, smoothing, t, x, phi, u)
        diag = make_diagnostics(xi, V, v_opt, rho, status, jnp.zeros((0,), xi.dtype), self.u_max)
        return jnp.reshape(u, (1,)), new, diag

    def _keep_sample(self, discrete: CLDiscreteState, stack, smoothing, t, x, phi, u) -> CLDiscreteState:
        """The discrete state after a sample: the pending point (difference mode) and the smoother's fixed point.

        One place for this bookkeeping: the generic path's `ARCLFLayer` calls it too.
        """
        pending = PendingSample(phi, x, u, t, jnp.asarray(True))
        new = CLDiscreteState(stack, pending, discrete.smoother, discrete.smoothing_regressor, discrete.smoothing_control)
        if smoothing is not None:
            began, phi_now = smoothing
            new = eqx.tree_at(lambda d: (d.smoothing_regressor, d.smoothing_control), new,
                              (jnp.where(began, phi_now, new.smoothing_regressor), jnp.where(began, u, new.smoothing_control)))
        return new

    def rate(self, t, x, u, theta_hat, discrete):
        """The CL law (2.41), with the stack frozen over the interval."""
        xi, _ = tracking_error_state(self.reference, t, x)
        phi = self.model.regressor(x)
        _, LGV = self.clf.lie_derivatives(xi)
        xi_PG = 0.5 * LGV  # ξᵀP_γG = ½ L_GV (spec §4.2)
        # Σ_i Φ_i ε̂_i with ε̂_i recomputed from the current θ̂ (2.42), as H θ̂ - b (the stack is held).
        cl_term = discrete.stack.history_term(theta_hat)
        return -self.eta_a * phi * xi_PG - self.eta_b * cl_term


def cl_lyapunov(controller: QPARCLF, xi, theta_tilde):
    r"""$V = \tfrac12\tilde\theta^T\eta^{-1}\tilde\theta + \tfrac12\xi^TP_\gamma\xi$ (2.43), with $\eta = \eta_a = \eta_b$."""
    return 0.5 * dot(theta_tilde, theta_tilde) / controller.eta_a + 0.5 * controller.clf.value(xi)



