"""Differentiable closed-loop costs: weighted sums of smooth metrics of a `Trajectory`."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._misc import as_float
from ..sim import Trajectory

COST_TERMS = ("rmse", "rms_u", "peak_u", "barrier", "estimation", "diverged")


def _safe_root(value, order):
    # x^(1/p) has an infinite derivative at 0; a zero term then gets a zero gradient.
    positive = value > 0
    return jnp.where(positive, jnp.where(positive, value, 1.0) ** (1.0 / order), 0.0)


def smooth_peak(values: Float[Array, "s m"], order: int = 8) -> Float[Array, ""]:
    r"""Smooth surrogate of $\max_k \|v_k\|$: the $L_p$ mean $(\frac1S\sum_k\sum_j v_{kj}^p)^{1/p}$, $p$ even.

    It is below the peak by at most a factor $S^{-1/p}$ and equal to it for a constant signal;
    unlike the maximum, every sample contributes to the gradient.
    """
    return _safe_root(jnp.mean(jnp.sum(values**order, axis=-1)), order)


def smooth_violation(barrier: Float[Array, "s k"], softness: float | Float[Array, ""] = 0.01) -> Float[Array, ""]:
    r"""Smooth barrier penalty: the time average of $\sum_i \tau\,\mathrm{softplus}(-h_i/\tau)$ over the samples.

    $\tau\,\mathrm{softplus}(-h/\tau) \to \max(0, -h)$ as $\tau \to 0$; with $\tau > 0$ it is smooth, and a
    constraint that nearly binds already costs a little (it pushes the state back before it leaves).
    """
    if barrier.shape[-1] == 0:
        return jnp.zeros((), barrier.dtype)
    return jnp.mean(jnp.sum(softness * jax.nn.softplus(-barrier / softness), axis=-1))


def estimation_error(traj: Trajectory, plant) -> Float[Array, ""]:
    r"""$\sqrt{\frac1S\sum_k\|\hat\theta_k - \theta\|^2}$ over the saved samples (Fig. 2.6's weight RMSE).

    Needs a controller whose continuous state is the estimate $\hat\theta$ (shape `(s, p)`) and a plant
    with a `theta` of shape `(p,)` (QP-ARCLF, QP-IRCLF, ...).

    Raises:
        ValueError: When the controller state or the plant has no such estimate.
    """
    estimate = traj.controller_states
    theta = getattr(plant, "theta", None)
    if not isinstance(estimate, jax.Array) or theta is None or estimate.shape[1:] != jnp.shape(theta):
        raise ValueError("ClosedLoopCost.estimation: needs a controller whose continuous state is θ̂ with the shape of "
                         f"plant.theta; got controller state {jax.tree_util.tree_structure(estimate)} and "
                         f"plant.theta {None if theta is None else jnp.shape(theta)}.")
    return jnp.sqrt(jnp.mean(jnp.sum((estimate - theta) ** 2, axis=-1)))


class ClosedLoopCost(eqx.Module):
    r"""A weighted closed-loop cost $J = \sum_j w_j J_j$ of one run, differentiable in every gain.

    Terms (each a scalar):

    - `rmse`: $\sum_i \mathrm{RMSE}(e_i)$ over every control sample in the metric window (exact, from `Metrics`).
    - `rms_u`: $\sum_j \mathrm{RMS}(u_j)$ likewise.
    - `peak_u`: `smooth_peak` of $u$ over the saved samples (surrogate of the peak torque).
    - `barrier`: `smooth_violation` of the barrier values over the saved samples.
    - `estimation`: `estimation_error` ($\hat\theta$ against the true plant's $\theta$).
    - `diverged`: 1 if the run diverged (a constant penalty, no gradient).

    The saved-sample terms see one sample in `save_every`: choose `save_every` fine enough to resolve
    the transients they measure (a push lasting 0.2 s needs more than 10 samples a second).

    Attributes:
        weights: One non-negative weight per term of `COST_TERMS` (array leaves: changing a weight does not recompile).
        peak_order: The even power $p$ of `smooth_peak` (static).
        barrier_softness: $\tau$ of `smooth_violation`.
    """

    rmse: Float[Array, ""] = eqx.field(converter=as_float, default=1.0)
    rms_u: Float[Array, ""] = eqx.field(converter=as_float, default=0.0)
    peak_u: Float[Array, ""] = eqx.field(converter=as_float, default=0.0)
    barrier: Float[Array, ""] = eqx.field(converter=as_float, default=0.0)
    estimation: Float[Array, ""] = eqx.field(converter=as_float, default=0.0)
    diverged: Float[Array, ""] = eqx.field(converter=as_float, default=10.0)
    barrier_softness: Float[Array, ""] = eqx.field(converter=as_float, default=0.01)
    peak_order: int = eqx.field(static=True, default=8)

    def __check_init__(self):
        for name in (*COST_TERMS, "barrier_softness"):
            value = getattr(self, name)
            if value.shape != ():
                raise ValueError(f"ClosedLoopCost.{name}: expected a scalar weight, got shape {value.shape}.")
            if not isinstance(value, jax.core.Tracer) and not bool(np.asarray(value) >= 0):
                raise ValueError(f"ClosedLoopCost.{name}: expected a weight >= 0, got {float(value)}.")
        if not isinstance(self.barrier_softness, jax.core.Tracer) and not bool(np.asarray(self.barrier_softness) > 0):
            raise ValueError(f"ClosedLoopCost.barrier_softness: expected > 0, got {float(self.barrier_softness)}.")
        if not isinstance(self.peak_order, int) or self.peak_order < 2 or self.peak_order % 2:
            raise ValueError(f"ClosedLoopCost.peak_order: expected an even int >= 2, got {self.peak_order!r}.")

    def _uses_estimation(self) -> bool:
        # Checked on the concrete value (numpy): inside a trace even a jnp comparison of constants is staged.
        return isinstance(self.estimation, jax.core.Tracer) or bool(np.asarray(self.estimation) != 0)

    def terms(self, traj: Trajectory, plant) -> dict[str, Float[Array, ""]]:
        """Every unweighted term of one run (`estimation` only when its weight is not zero)."""
        m = traj.metrics
        # A diverged run's metrics are NaN (see `Metrics`); its cost is the `diverged` penalty alone, so one
        # diverged member does not turn a batch objective (or its gradient) into NaN.
        finite = lambda v: jnp.where(m.diverged, 0.0, v)
        out = {
            "rmse": finite(jnp.sum(m.rmse)),
            "rms_u": finite(jnp.sum(m.rms_u)),
            "peak_u": smooth_peak(traj.us, self.peak_order),
            "barrier": smooth_violation(traj.diagnostics.barrier, self.barrier_softness),
            "estimation": estimation_error(traj, plant) if self._uses_estimation() else jnp.zeros((), m.rmse.dtype),
            "diverged": m.diverged.astype(m.rmse.dtype),
        }
        return out

    def __call__(self, traj: Trajectory, plant) -> Float[Array, ""]:
        """$J$ of one run."""
        terms = self.terms(traj, plant)
        return sum(getattr(self, name) * terms[name] for name in COST_TERMS)


def aggregate(costs: Float[Array, " b"], how: str = "mean", temperature: float = 0.05) -> Float[Array, ""]:
    r"""Combine the costs of a batch of uncertain plants into one objective.

    Args:
        costs: One cost per batch member.
        how: `"mean"` (robust tuning: the average case), `"max"` (worst case; its gradient is the
            worst member's), or `"softmax"`: $\tau\log\frac1B\sum_b e^{J_b/\tau}$, a smooth upper-tail
            average between the two (→ max as $\tau \to 0$, → mean as $\tau \to \infty$).
        temperature: $\tau$ of `"softmax"`, in the units of the cost.

    Raises:
        ValueError: For another `how` or a non-positive temperature.
    """
    if how == "mean":
        return jnp.mean(costs)
    if how == "max":
        return jnp.max(costs)
    if how == "softmax":
        if not temperature > 0:
            raise ValueError(f"aggregate: `temperature` must be > 0, got {temperature!r}.")
        return temperature * (jax.nn.logsumexp(costs / temperature) - jnp.log(costs.shape[0]))
    raise ValueError(f"aggregate: `how` must be 'mean', 'max' or 'softmax', got {how!r}.")
