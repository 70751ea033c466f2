"""Closed-loop metrics (spec Ch.2 §7.6), accumulated exactly at every control sample."""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from .._linalg import any_last, max_last, min_last


class Metrics(eqx.Module):
    r"""Summary of one closed-loop run over the metric window.

    Every quantity uses the $N$ control samples $t_k$ in the window (spec §7.6):

    Attributes:
        rmse: $\sqrt{\frac1N\sum_k e_k^2}$ per output, with $e = y_d - y$.
        rmse_rate: the same for $\dot e$ (the thesis's "velocity RMSE").
        rms_u: $\sqrt{\frac1N\sum_k u_k^2}$ per input.
        peak_u: $\max_k |u_k|$ per input.
        barrier_violation: peak excursion out of the safe set, $\max_k \max(0, -\min_i h_i(x_k))$
            (for Ch.2's velocity ZCBF this is the thesis's $\Delta v$).
        barrier_violation_integral: $\sum_k \Delta t\,\max(0, -\min_i h_i(x_k))$.
        saturation_fraction: fraction of samples with $|u| \ge$ the controller's input limit.
        relaxed_fraction: fraction of samples whose QP needed its documented relaxation.
        peak_tracking_error: $\max_k \|e_k\|_\infty$ over the window.
        diverged: the state became non-finite or exceeded the divergence bound (the run was frozen).
            Every float metric of a diverged run is NaN (never 0, so sorting by a metric never ranks it best).
        lost: the run did not do its job: it diverged, or its tracking error left the bound
            (`peak_tracking_error > lost_bound`), or its barrier was breached by more than the tolerance
            (`barrier_violation > lost_barrier_tolerance`); see `simulate`. A diverged run is always lost.
        num_samples: $N$.
    """

    rmse: Float[Array, " p"]
    rmse_rate: Float[Array, " p"]
    rms_u: Float[Array, " m"]
    peak_u: Float[Array, " m"]
    barrier_violation: Float[Array, ""]
    barrier_violation_integral: Float[Array, ""]
    saturation_fraction: Float[Array, ""]
    relaxed_fraction: Float[Array, ""]
    peak_tracking_error: Float[Array, ""]
    diverged: Bool[Array, ""]
    lost: Bool[Array, ""]
    num_samples: Int[Array, ""]


class MetricsAccumulator(eqx.Module):
    """Running sums carried through the simulation loop."""

    sum_e2: Float[Array, " p"]
    sum_edot2: Float[Array, " p"]
    sum_u2: Float[Array, " m"]
    peak_u: Float[Array, " m"]
    peak_violation: Float[Array, ""]
    sum_violation: Float[Array, ""]
    count_saturated: Float[Array, ""]
    count_relaxed: Float[Array, ""]
    count: Float[Array, ""]
    peak_error: Float[Array, ""]

    @classmethod
    def zeros(cls, num_outputs: int, num_inputs: int, dtype) -> "MetricsAccumulator":
        """All sums zero."""
        z = lambda n: jnp.zeros((n,), dtype=dtype)
        s = jnp.zeros((), dtype=dtype)
        return cls(z(num_outputs), z(num_outputs), z(num_inputs), z(num_inputs), s, s, s, s, s, s)

    def update(self, diag, u, in_window, relaxed) -> "MetricsAccumulator":
        """Add one sample (weight 0 outside the window)."""
        w = in_window.astype(self.count.dtype)
        e, edot = diag.tracking_error, diag.tracking_error_rate
        # Unrolled reductions over the few outputs, inputs and barriers (`qpclbf_jax._linalg`): under vmap a
        # reduce kernel would recompute the step's whole controller once per reduced element.
        if diag.barrier.shape[0] > 0:
            violation = jnp.maximum(0.0, -min_last(diag.barrier, jnp.inf))
        else:
            violation = jnp.zeros_like(self.peak_violation)
        # A relative tolerance: the QP clips u exactly at the limit, which counts as saturated.
        saturated = any_last(jnp.abs(u) >= diag.input_limit * (1 - 1e-9))
        return MetricsAccumulator(
            sum_e2=self.sum_e2 + w * e**2,
            sum_edot2=self.sum_edot2 + w * edot**2,
            sum_u2=self.sum_u2 + w * u**2,
            peak_u=jnp.maximum(self.peak_u, w * jnp.abs(u)),
            peak_violation=jnp.maximum(self.peak_violation, w * violation),
            sum_violation=self.sum_violation + w * violation,
            count_saturated=self.count_saturated + w * saturated,
            count_relaxed=self.count_relaxed + w * relaxed,
            count=self.count + w,
            # One max per sample: the `lost` test of `finalise`.
            peak_error=jnp.maximum(self.peak_error, w * max_last(jnp.abs(e), 0.0)),
        )

    def finalise(self, dt, diverged, lost_bound=jnp.inf, lost_barrier_tolerance=jnp.inf) -> Metrics:
        """Turn sums into `Metrics`.

        A diverged run (or one with no sample in the window) gets NaN metrics: its sums stop where the
        state was frozen, and a NaN state (NaN `x0`, a NaN parameter) would otherwise read as 0.
        """
        n = jnp.maximum(self.count, 1.0)
        # sqrt has an infinite derivative at 0; a zero error in the window then gives a 0 gradient.
        safe_sqrt = lambda s: jnp.where(s > 0, jnp.sqrt(jnp.where(s > 0, s, 1.0)), 0.0)
        invalid = diverged | (self.count == 0)
        # `where` keeps gradients finite: the NaN branch is a constant.
        nan_if_invalid = lambda v: jnp.where(invalid, jnp.nan, v)
        peak_error = nan_if_invalid(self.peak_error)
        violation = nan_if_invalid(self.peak_violation)
        lost = invalid | (self.peak_error > lost_bound) | (self.peak_violation > lost_barrier_tolerance)
        return Metrics(
            rmse=nan_if_invalid(safe_sqrt(self.sum_e2 / n)),
            rmse_rate=nan_if_invalid(safe_sqrt(self.sum_edot2 / n)),
            rms_u=nan_if_invalid(safe_sqrt(self.sum_u2 / n)),
            peak_u=nan_if_invalid(self.peak_u),
            barrier_violation=violation,
            barrier_violation_integral=nan_if_invalid(self.sum_violation * dt),
            saturation_fraction=nan_if_invalid(self.count_saturated / n),
            relaxed_fraction=nan_if_invalid(self.count_relaxed / n),
            peak_tracking_error=peak_error,
            diverged=diverged,
            lost=lost,
            num_samples=self.count.astype(jnp.int32),
        )


def rmse(values: Float[Array, "t ..."], axis: int = 0) -> Float[Array, "..."]:
    """Root mean square along `axis` (for post-hoc metrics on saved trajectories)."""
    return jnp.sqrt(jnp.mean(jnp.square(values), axis=axis))
