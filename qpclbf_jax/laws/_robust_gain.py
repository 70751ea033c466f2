r"""Projection-based adaptation of the IRCLF robust gain (3.34)–(3.36), on the shared `projection` (4.7).

$$\dot K_r = K_{r0}\,\mathrm{Proj}\big(K_r,\ \lVert\zeta^TPE\rVert\big),\qquad
g(K_r) = \frac{K_r^2 - K_{r\max}^2}{\nu K_{r\max}^2}.$$

The update $y = \lVert\zeta^TPE\rVert \ge 0$, so $K_r$ never decreases; it saturates smoothly at
$K_{r\max}\sqrt{1+\nu}$ (3.36): there $g = 1$ and the projected rate $y(1-g)$ vanishes.

The controllers run the law at the sample instants with a forward-Euler step (spec §4.7 step 7).
Near the bound $\bar K = K_{r\max}\sqrt{1+\nu}$ the step is $K_{k+1}-K_k \approx h K_{r0} y\,g'(\bar K)(\bar K - K_k)$,
so it never jumps past $\bar K$ while $h K_{r0} y\,g'(\bar K) \le 1$, i.e.
$y \le \nu K_{r\max}^2/(2\bar K h K_{r0})$ (143 for the foot-leg at $h$ = 1 ms, against $y$ of order 1).
`max_update` returns that limit so that callers can check it.

References:
    Lavretsky & Wise, *Robust and Adaptive Control*, Springer 2013, §11.4.
"""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from .._misc import as_float, as_inexact
from ._projection import projection


class AdaptiveRobustGain(eqx.Module):
    r"""The adaptive robust gain of the IRCLF (3.34)–(3.35).

    Attributes:
        rate: $K_{r0} > 0$ (adaptation rate).
        initial: $K_r(0)$, with $|K_r(0)| \le K_{r\max}$ (3.36).
        bound: $K_{r\max} > 0$.
        tolerance: $\nu_{K_r} > 0$.
    """

    rate: Float[Array, ""] = eqx.field(converter=as_float, default=1.0)
    initial: Float[Array, ""] = eqx.field(converter=as_float, default=1.0)
    bound: Float[Array, ""] = eqx.field(converter=as_float, default=3.0)
    tolerance: Float[Array, ""] = eqx.field(converter=as_float, default=0.1)

    def __check_init__(self):
        for name in ("rate", "initial", "bound", "tolerance"):
            if jnp.shape(getattr(self, name)) != ():
                raise ValueError(f"AdaptiveRobustGain.{name} must be a scalar, got shape {jnp.shape(getattr(self, name))}.")
        try:
            for name in ("rate", "bound", "tolerance"):
                if not float(getattr(self, name)) > 0:
                    raise ValueError(f"AdaptiveRobustGain.{name} must be > 0, got {float(getattr(self, name))}.")
            if not abs(float(self.initial)) <= float(self.bound):
                raise ValueError(f"AdaptiveRobustGain.initial must satisfy |Kr(0)| <= bound = {float(self.bound)} (3.36), "
                                 f"got {float(self.initial)}.")
        except TypeError:  # traced (vmap/grad over gains): checked at the concrete call site
            pass

    @property
    def ultimate_bound(self) -> Float[Array, ""]:
        r"""$K_{r\max}\sqrt{1+\nu}$ (3.36)."""
        return self.bound * jnp.sqrt(1.0 + self.tolerance)

    def derivative(self, gain: Float[ArrayLike, ""], update: Float[ArrayLike, ""]) -> Float[Array, ""]:
        r"""$\dot K_r = K_{r0}\,\mathrm{Proj}(K_r, y)$ (3.34), with the shared operator (4.7)."""
        return self.rate * projection(as_inexact(gain), as_inexact(update), self.bound, self.tolerance)

    def step(self, gain: Float[ArrayLike, ""], update: Float[ArrayLike, ""], dt: Float[ArrayLike, ""]) -> Float[Array, ""]:
        """One forward-Euler sample of (3.34) (spec §4.7 step 7)."""
        gain = as_inexact(gain)
        return gain + dt * self.derivative(gain, update)

    def max_update(self, dt: Float[ArrayLike, ""]) -> Float[Array, ""]:
        r"""The largest $y$ for which `step` cannot pass $K_{r\max}\sqrt{1+\nu}$ (module docstring)."""
        return self.tolerance * self.bound**2 / (2.0 * self.ultimate_bound * dt * self.rate)
