"""Monte Carlo over sampled plants, initial states, pushes and noise: seeded, chunked, optionally sharded."""

import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import ClassVar

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray, PyTree

from .._misc import as_float
from ..sim._signals import AbstractDisturbance
from ._sharding import batch_mesh, chunked_run


class MonteCarloResult(eqx.Module):
    """Result of `monte_carlo`.

    Attributes:
        outputs: The member function's outputs, leading axis `num_members`.
        keys: The member keys (`jax.random.split(key, num_members)`): member `i` can be rerun alone.
        num_members: Number of members.
    """

    outputs: PyTree
    keys: Array
    num_members: int = eqx.field(static=True)


def monte_carlo(member: Callable[[PRNGKeyArray], PyTree], key: PRNGKeyArray, num_members: int, *,
                chunk_size: int | None = None, shard: bool = False, devices: Sequence | None = None,
                progress: Callable[[int, int], None] | None = None) -> MonteCarloResult:
    """Run `member(key_i)` for `num_members` independent keys, in chunks, on one or all devices.

    The member function samples everything it needs from its key (uncertain parameters, initial
    state, pushes, noise seeds) and returns a PyTree of arrays (typically metrics and the samples).
    Member keys are split from `key` before any chunking or sharding, so the results do not depend
    on `chunk_size` or on the number of devices.

    Args:
        member: Pure function of one PRNG key.
        key: The root key.
        num_members: Number of members (>= 1).
        chunk_size: Members vmapped together (per device when sharded), one call of one compiled program per
            chunk (bounded memory); default: all at once.
        shard: Split the members over `devices` with `sharded_map` (see its module for several hosts).
        devices: Devices to shard over (default: all of `jax.devices()`).
        progress: Optional `progress(chunks_done, num_chunks)`, called on the host after each chunk
            (e.g. `qpclbf_jax.experiments.Progress().chunks("Monte Carlo")`).

    Returns:
        A `MonteCarloResult`.

    Raises:
        ValueError: For `num_members < 1` or `chunk_size < 1`, or a run that would not fit in memory
            (checked before it starts; the message names the `chunk_size` to use).
    """
    if not isinstance(num_members, int) or num_members < 1:
        raise ValueError(f"monte_carlo: `num_members` must be an int >= 1, got {num_members!r}.")
    if chunk_size is not None and (not isinstance(chunk_size, int) or chunk_size < 1):
        raise ValueError(f"monte_carlo: `chunk_size` must be an int >= 1 or None, got {chunk_size!r}.")
    keys = jax.random.split(key, num_members)
    outputs = chunked_run(member, keys, chunk_size=chunk_size, mesh=batch_mesh(devices) if shard else None,
                          progress=progress, what="monte_carlo")
    return MonteCarloResult(outputs=outputs, keys=keys, num_members=num_members)


def sample_uniform(key: PRNGKeyArray, box: Mapping[str, tuple[float, float]]) -> dict[str, Float[Array, ""]]:
    """One uniform sample of every named interval of `box` (independent, from `key`).

    Raises:
        ValueError: For a bound pair with upper < lower.
    """
    out = {}
    for i, (name, (lo, hi)) in enumerate(box.items()):
        if not float(hi) >= float(lo):
            raise ValueError(f"sample_uniform: box[{name!r}] must be (lower, upper) with upper >= lower, got {(lo, hi)!r}.")
        out[name] = jax.random.uniform(jax.random.fold_in(key, i), (), minval=lo, maxval=hi, dtype=as_float(lo).dtype)
    return out


PERCENTILES = (1.0, 5.0, 25.0, 50.0, 75.0, 95.0, 99.0)


def summarise(outputs: Mapping[str, Array], percentiles: Sequence[float] = PERCENTILES) -> dict[str, dict[str, float]]:
    """Mean, standard deviation, extremes and percentiles of every scalar-per-member output (NumPy float64).

    Non-finite members (e.g. the NaN metrics of a diverged run) are left out of the statistics and
    counted in `non_finite`. A boolean output (`diverged`, `lost`, `fell`) also gets `count`, the number
    of members flagged, next to its `mean` (the fraction flagged).
    """
    summary = {}
    for name, value in outputs.items():
        flags = np.asarray(value)
        is_flag = flags.dtype == np.bool_
        value = np.asarray(value, dtype=np.float64)
        if value.ndim != 1:
            value = value.reshape(value.shape[0], -1)
            if value.shape[1] != 1:
                continue  # only scalar-per-member outputs are summarised
            value = value[:, 0]
        finite = value[np.isfinite(value)]
        stat = lambda fn, v=finite: float(fn(v)) if v.size else math.nan
        stats = {"mean": stat(np.mean), "std": stat(np.std), "min": stat(np.min), "max": stat(np.max),
                 "non_finite": int(value.size - finite.size)}
        for p in percentiles:
            stats[f"p{p:g}"] = float(np.percentile(finite, p)) if finite.size else math.nan
        if is_flag:
            stats["count"] = int(np.sum(value))
        summary[name] = stats
    return summary


def plot_histograms(outputs: Mapping[str, Array], path: str | Path, *, names: Sequence[str] | None = None,
                    bins: int = 50, title: str = "Monte Carlo") -> Path:
    """Histograms of scalar-per-member outputs, with the 5th/50th/95th percentiles marked (PNG)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    names = [n for n in (names or outputs) if np.asarray(outputs[n]).reshape(np.shape(outputs[n])[0], -1).shape[1] == 1]
    cols = min(3, len(names))
    rows = math.ceil(len(names) / cols)
    fig, axs = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False)
    for ax, name in zip(axs.ravel(), names, strict=False):
        value = np.asarray(outputs[name], np.float64).ravel()
        value = value[np.isfinite(value)]
        ax.hist(value, bins=bins, color="tab:blue", alpha=0.8)
        for p, style in ((5, ":"), (50, "-"), (95, ":")):
            ax.axvline(np.percentile(value, p), color="k", ls=style, lw=1)
        ax.set_title(name, fontsize=9)
    for ax in axs.ravel()[len(names):]:
        ax.axis("off")
    fig.suptitle(f"{title} ({len(np.asarray(outputs[names[0]]))} members; lines: 5th, 50th, 95th percentiles)", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


class BrownianDisturbance(AbstractDisturbance):
    r"""Additive white noise from one Brownian path: the SDE $dx = f\,dt + g_d\,\sigma\,dW$ in a sampled loop.

    On each period $[t_k, t_k + h)$ the disturbance is the path's increment rate
    $\sigma\,(W(t_k + h) - W(t_k))/h$, so the state's increment over the period is $\sigma\,\Delta W_k$:
    the piecewise-constant (Wong–Zakai) approximation that converges to the SDE (additive noise:
    Itô = Stratonovich) as $h \to 0$. The path is a `diffrax.VirtualBrownianTree`: the same key
    gives the same Brownian path at every step size, so a run can be refined without resampling.
    Periods follow `GaussianNoise`'s hold convention.

    Attributes:
        brownian: The `VirtualBrownianTree` on $[t_0, t_1]$ (shape `(d,)`).
        std: $\sigma$ per channel.
        period: $h$, usually the control period.
    """

    brownian: diffrax.VirtualBrownianTree
    std: Float[Array, " d"] = eqx.field(converter=lambda a: jnp.atleast_1d(as_float(a)))
    period: Float[Array, ""] = eqx.field(converter=as_float)
    held_per_sample: ClassVar[bool] = True  # drawn at the sample, held over the solver stages (`AbstractDisturbance`)

    @classmethod
    def build(cls, key: PRNGKeyArray, std, *, t0: float, t1: float, period: float) -> "BrownianDisturbance":
        """A disturbance on $[t_0, t_1]$ (the tree's tolerance is a tenth of the period).

        Raises:
            ValueError: For `t1 <= t0` or a non-positive `period`.
        """
        if not t1 > t0:
            raise ValueError(f"BrownianDisturbance.build: `t1` must be > t0 = {t0}, got {t1}.")
        if not period > 0:
            raise ValueError(f"BrownianDisturbance.build: `period` must be > 0, got {period}.")
        std = jnp.atleast_1d(as_float(std))
        # The final period's right end is t1 + period: the tree must cover it.
        tree = diffrax.VirtualBrownianTree(t0, t1 + period, tol=period / 10, shape=std.shape, key=key)
        return cls(brownian=tree, std=std, period=period)

    def __call__(self, t):
        r"""$\sigma\,\Delta W_k / h$ for the period containing `t`."""
        start = jnp.floor(t / self.period + 1e-9) * self.period
        increment = self.brownian.evaluate(start, start + self.period)
        return self.std * increment / self.period
