r"""The baseline of Remark 33: concurrent learning with a fixed-point-smoother estimate of $x^{(n)}$.

The same QP-CLBF (5.39) and the same TEB term as `FCLQPCLBF`, but the prediction-error term of
(5.35) is replaced by $\sum_iY_i\varepsilon_i$ with $Y_i = [\hat x^{(n)}_s(t_i);\ -\varphi(X_i)]$ and
$\varepsilon_i = \hat\Theta^TY_i - \phi(X_i)u_i$ (ch5 spec §9 [P]). $\hat x^{(n)}_s(t_i)$ is the fixed-point
smoothed acceleration of the constant-acceleration Kalman filter (Chapter 2 §4.4): its error
leaves a residual ball, which FCL does not have. Implemented for $n = 2$ (the smoother measures
$[x, \dot x]$ and estimates $\ddot x$).
"""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._misc import as_float
from .._validation import check_controller_sizes
from ..certificates import QuadraticCLF
from ..estimators import KinematicKalmanFilter
from ..estimators._kalman import SmootherState
from ..laws._filtered_cl import FilteredConcurrentLearning
from ..laws._history_stack import HistoryStack
from ..plants._mass_damper import AbstractIsolatedPlant
from ..sim._signals import AbstractDisturbance, AbstractReference
from ._base import AbstractController
from ._fcl_qp_clbf import _IsolatedOuterLayer, _check_outer


class CLDiscreteState(eqx.Module):
    """Discrete state of the baseline CL: stack, smoother, and the data of the pending fixed point."""

    stack: HistoryStack
    smoother: SmootherState
    pending_basis: Float[Array, " r"]
    pending_phi_u: Float[Array, ""]


class SmootherCLQPCLBF(AbstractController):
    r"""Baseline CL-QP-CLBF of Remark 33 (not in the thesis's experiments; ch5 spec §9).

    Continuous state: $\hat\Theta$. Discrete state: `CLDiscreteState`. A fixed point is started
    whenever none is pending; after `smoother.lag` samples its smoothed $\ddot x$ and the stored
    $(\varphi(X_i), \phi(X_i)u_i)$ are offered to the stack (same novelty test and replacement as FCL).

    Attributes:
        reference, model, clf, theta0, u_max, slack_weight, barrier_lower, barrier_upper,
            barrier_gains, enforce_barriers, measurement_noise: as in `FCLQPCLBF`.
        law: Supplies $\Gamma$, $\mathrm{sgn}\,b$, the threshold and the capacity (its filter is unused).
        smoother: `KinematicKalmanFilter` (its `dt` must be the control period).
    """

    reference: AbstractReference
    model: AbstractIsolatedPlant
    clf: QuadraticCLF
    law: FilteredConcurrentLearning
    smoother: KinematicKalmanFilter
    theta0: Float[Array, " p"] = eqx.field(converter=as_float)
    u_max: Float[Array, ""] = eqx.field(converter=as_float, default=20.0)
    slack_weight: Float[Array, ""] = eqx.field(converter=as_float, default=float("inf"))
    barrier_lower: Float[Array, ""] = eqx.field(converter=as_float, default=-0.7)
    barrier_upper: Float[Array, ""] = eqx.field(converter=as_float, default=0.7)
    barrier_gains: Float[Array, " n"] = eqx.field(converter=as_float, default=(10.0, 25.0))
    enforce_barriers: bool = eqx.field(static=True, default=False)
    measurement_noise: AbstractDisturbance | None = None

    def __check_init__(self):
        if isinstance(self.model, AbstractIsolatedPlant) and self.model.order != 2:
            raise ValueError(f"SmootherCLQPCLBF.model must have order n = 2 (the smoother estimates x''), got n = {self.model.order}.")
        check_controller_sizes("SmootherCLQPCLBF", reference=self.reference, outputs=1)
        _check_outer("SmootherCLQPCLBF", self.model, self.clf, self.u_max, self.slack_weight, self.barrier_lower,
                     self.barrier_upper, self.barrier_gains, self.theta0, self.law.num_parameters)

    def _outer(self) -> _IsolatedOuterLayer:
        return _IsolatedOuterLayer(self.reference, self.model, self.clf, self.u_max, self.slack_weight, self.barrier_lower,
                                   self.barrier_upper, self.barrier_gains, self.enforce_barriers)

    def measure(self, t, x):
        """The state the controller reads."""
        return x if self.measurement_noise is None else x + self.measurement_noise(t).astype(x.dtype)

    def init(self, t0, x0):
        r"""$\hat\Theta(0)$; empty stack; smoother started at the first measurement."""
        X0 = self.measure(t0, x0)
        r = self.law.num_parameters - 1
        disc = CLDiscreteState(
            stack=self.law.empty_stack(X0.dtype), smoother=self.smoother.smoother_init(X0[:1], X0[1:2]),
            pending_basis=jnp.zeros((r,), X0.dtype), pending_phi_u=jnp.zeros((), X0.dtype),
        )
        return self.theta0.astype(X0.dtype), disc

    def sample(self, t, x, continuous, discrete):
        """QP-CLBF control, then the smoother step and (when a fixed point completes) recording."""
        X = self.measure(t, x)
        outer = self._outer()
        u, v, rho, status, V, h, xi, _, basis, gain = outer.solve(continuous, X, t)
        begin = ~discrete.smoother.active
        smoother, done, smoothed, _ = self.smoother.smoother_update(discrete.smoother, X[:1], X[1:2], jnp.asarray(True))
        Y = jnp.concatenate([smoothed[0, 2][None], -discrete.pending_basis])
        stack, _ = self.law.record(discrete.stack, Y, discrete.pending_phi_u, enabled=done)
        new = CLDiscreteState(
            stack=stack, smoother=smoother,
            pending_basis=jnp.where(begin, basis, discrete.pending_basis),
            pending_phi_u=jnp.where(begin, gain * u, discrete.pending_phi_u),
        )
        return jnp.reshape(u, (1,)), new, outer.diagnostics(xi, V, v, rho, status, h)

    def rate(self, t, x, u, continuous, discrete):
        r"""$\dot{\hat\Theta} = -\Gamma(\hat Y\xi^TPG\,\mathrm{sgn}\,b + \sum_iY_i\varepsilon_i)$."""
        X = self.measure(t, x)
        Y_hat, xi_PG, _, _ = self._outer().teb_terms(continuous, X, u, t)
        return self.law.rate(continuous, Y_hat, xi_PG, discrete.stack)
