r"""Chapter 3 baselines (spec §5): the adaptive QP-RCLF of Remark 14 and the non-adaptive QP-RCLF.

Both share the law (3.17), the QP (3.41), the bounds, $Q$, $l_{rclf}$, $l_{cont}$ and the Kalman filter with
the proposed QP-IRCLF (`active_space_sample`); their robust gain $K_r$ is constant (spec §9 #22).

- `AdaptiveQPRCLF`: $v_{ad} = Y(q,\dot q,\hat{\ddot q})\hat\vartheta$ with CL (3.39) restricted to $\vartheta$; its targets
  $T_i = \tilde{\ddot q}_{a,i} - B_0u_i$ contain $\Delta B\,u_i$, so $\hat\vartheta$ is biased (3.37)–(3.38).
- `QPRCLF`: $v_{ad} = Y(q,\dot q,\hat{\ddot q})\vartheta_{nom}$, no adaptation (spec §9 #23).
"""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._misc import as_float
from .._validation import check_controller_sizes
from ..certificates import QuadraticCLF
from ..estimators import KinematicKalmanFilter
from ..laws._concurrent_learning import ConcurrentLearning
from ..plants._underactuated import AbstractUnderactuatedPlant
from ..sim._signals import AbstractReference
from ._base import AbstractController
from ._qp_irclf import active_space_sample, check_common, check_recording, initial_state


def _check_gain(owner, value):
    if jnp.shape(value) != ():
        raise ValueError(f"{owner}.robust_gain must be a scalar, got shape {jnp.shape(value)}.")
    try:
        if not float(value) >= 0:
            raise ValueError(f"{owner}.robust_gain must be >= 0, got {float(value)}.")
    except TypeError:
        pass


class AdaptiveQPRCLF(AbstractController):
    r"""Adaptive QP-RCLF of Remark 14 ([31]): CL on $\vartheta$ only, constant $K_r$.

    Attributes:
        reference, model, clf, estimator, u_min, u_max, slack_weight, bound_slack_weight, dt,
        record_threshold, record_outlier_factor, record_scale_rate, record_every, capacity, recording: as in `QPIRCLF`.
        robust_gain: Constant $K_r \ge 0$.
        learning: CL gains on $\vartheta$ (shape `()` or `(r,)`).
    """

    reference: AbstractReference
    model: AbstractUnderactuatedPlant
    clf: QuadraticCLF
    learning: ConcurrentLearning
    estimator: KinematicKalmanFilter
    u_min: Float[Array, " na"] = eqx.field(converter=lambda a: jnp.atleast_1d(as_float(a)))
    u_max: Float[Array, " na"] = eqx.field(converter=lambda a: jnp.atleast_1d(as_float(a)))
    robust_gain: Float[Array, ""] = eqx.field(converter=as_float, default=1.0)
    slack_weight: Float[Array, ""] = eqx.field(converter=as_float, default=10.0)
    bound_slack_weight: Float[Array, ""] = eqx.field(converter=as_float, default=1.0)
    dt: Float[Array, ""] = eqx.field(converter=as_float, default=1e-3)
    record_threshold: Float[Array, ""] = eqx.field(converter=as_float, default=0.1)
    record_outlier_factor: Float[Array, ""] = eqx.field(converter=as_float, default=4.0)
    record_scale_rate: Float[Array, ""] = eqx.field(converter=as_float, default=0.05)
    record_every: int = eqx.field(static=True, default=10)
    capacity: int = eqx.field(static=True, default=31)
    recording: str = eqx.field(static=True, default="novelty")

    def __check_init__(self):
        check_controller_sizes("AdaptiveQPRCLF", reference=self.reference, outputs=getattr(self.model, "num_active", None))
        check_common("AdaptiveQPRCLF", self.model, self.clf, self.reference, self.u_min, self.u_max,
                     self.slack_weight, self.bound_slack_weight, self.dt)
        check_recording("AdaptiveQPRCLF", self.recording, self.record_outlier_factor, self.record_scale_rate)
        _check_gain("AdaptiveQPRCLF", self.robust_gain)
        r = self.model.parameters().shape[0]
        for name in ("eta_instant", "eta_history"):
            if getattr(self.learning, name).shape not in ((), (r,)):
                raise ValueError(f"AdaptiveQPRCLF.learning.{name} must be a scalar or have shape ({r},), "
                                 f"got {getattr(self.learning, name).shape}.")

    def init(self, t0, x0):
        r"""$\hat\vartheta(0) = \vartheta_{nom}$, empty stack."""
        theta = self.model.parameters()
        return initial_state(self, t0, x0, theta, self.robust_gain, (self.model.num_active, theta.shape[0]))

    def sample(self, t, x, continuous, discrete):
        r"""Spec §4.7 with $\hat\Psi = Y$ and a constant $K_r$."""
        return active_space_sample(self, "physical", False, t, x, discrete)


class QPRCLF(AbstractController):
    r"""Non-adaptive QP-RCLF baseline: nominal-model compensation $Y\vartheta_{nom}$, constant $K_r$.

    Attributes:
        reference, model, clf, estimator, u_min, u_max, slack_weight, bound_slack_weight, dt: as in `QPIRCLF`.
        robust_gain: Constant $K_r \ge 0$.
    """

    reference: AbstractReference
    model: AbstractUnderactuatedPlant
    clf: QuadraticCLF
    estimator: KinematicKalmanFilter
    u_min: Float[Array, " na"] = eqx.field(converter=lambda a: jnp.atleast_1d(as_float(a)))
    u_max: Float[Array, " na"] = eqx.field(converter=lambda a: jnp.atleast_1d(as_float(a)))
    robust_gain: Float[Array, ""] = eqx.field(converter=as_float, default=1.0)
    slack_weight: Float[Array, ""] = eqx.field(converter=as_float, default=10.0)
    bound_slack_weight: Float[Array, ""] = eqx.field(converter=as_float, default=1.0)
    dt: Float[Array, ""] = eqx.field(converter=as_float, default=1e-3)
    record_every: int = eqx.field(static=True, default=10)
    capacity: int = eqx.field(static=True, default=1)

    def __check_init__(self):
        check_controller_sizes("QPRCLF", reference=self.reference, outputs=getattr(self.model, "num_active", None))
        check_common("QPRCLF", self.model, self.clf, self.reference, self.u_min, self.u_max, self.slack_weight,
                     self.bound_slack_weight, self.dt)
        _check_gain("QPRCLF", self.robust_gain)

    def init(self, t0, x0):
        r"""The frozen $\vartheta_{nom}$; the (unused) stack has one slot."""
        theta = self.model.parameters()
        return initial_state(self, t0, x0, theta, self.robust_gain, (self.model.num_active, theta.shape[0]))

    def sample(self, t, x, continuous, discrete):
        r"""Spec §4.7 with $v_{ad} = Y\vartheta_{nom}$, no adaptation."""
        return active_space_sample(self, "none", False, t, x, discrete)
