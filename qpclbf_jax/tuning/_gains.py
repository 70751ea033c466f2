"""Gains kept valid by reparameterisation: the optimiser works on unconstrained reals."""

import abc
import math
from collections.abc import Mapping

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float


class AbstractBijector(eqx.Module):
    """A smooth bijection from the reals onto a gain's valid range."""

    @abc.abstractmethod
    def forward(self, z: Float[Array, "..."]) -> Float[Array, "..."]:
        """Unconstrained `z` to the gain."""

    @abc.abstractmethod
    def inverse(self, value: Float[Array, "..."]) -> Float[Array, "..."]:
        """The gain to its unconstrained `z`."""

    @abc.abstractmethod
    def contains(self, value: float) -> bool:
        """Whether `value` is strictly inside the range (a concrete check, for validation)."""


class Positive(AbstractBijector):
    r"""$(\mathrm{lower}, \infty)$ through $g = \mathrm{lower} + s\,\mathrm{softplus}(z)$.

    Attributes:
        lower: The open lower bound.
        scale: $s$: the gain's typical size (so that a unit step in $z$ is a step of about $s$).
    """

    lower: float = 0.0
    scale: float = 1.0

    def __check_init__(self):
        if not self.scale > 0:
            raise ValueError(f"Positive.scale: expected > 0, got {self.scale!r}.")

    def forward(self, z):
        r"""$\mathrm{lower} + s\,\mathrm{softplus}(z)$."""
        return self.lower + self.scale * jax.nn.softplus(z)

    def inverse(self, value):
        r"""$\log(e^{(g - \mathrm{lower})/s} - 1)$, stable for large arguments."""
        y = (jnp.asarray(value, float) - self.lower) / self.scale
        return y + jnp.log(-jnp.expm1(-y))

    def contains(self, value):
        """`value > lower`."""
        return value > self.lower


class LogPositive(AbstractBijector):
    r"""$(\mathrm{lower}, \infty)$ through $g = \mathrm{lower} + e^z$: for gains searched over decades (β ∈ [1, 100])."""

    lower: float = 0.0

    def forward(self, z):
        r"""$\mathrm{lower} + e^z$."""
        return self.lower + jnp.exp(z)

    def inverse(self, value):
        r"""$\log(g - \mathrm{lower})$."""
        return jnp.log(jnp.asarray(value, float) - self.lower)

    def contains(self, value):
        """`value > lower`."""
        return value > self.lower


class Interval(AbstractBijector):
    r"""$(\mathrm{lower}, \mathrm{upper})$ through $g = \mathrm{lower} + (\mathrm{upper} - \mathrm{lower})\,\sigma(z)$."""

    lower: float
    upper: float

    def __check_init__(self):
        if not self.upper > self.lower:
            raise ValueError(f"Interval.upper: expected > lower = {self.lower!r}, got {self.upper!r}.")

    def forward(self, z):
        r"""$\mathrm{lower} + (\mathrm{upper} - \mathrm{lower})\,\sigma(z)$."""
        return self.lower + (self.upper - self.lower) * jax.nn.sigmoid(z)

    def inverse(self, value):
        """The logit of the gain's position in the interval."""
        p = (jnp.asarray(value, float) - self.lower) / (self.upper - self.lower)
        return jnp.log(p) - jnp.log1p(-p)

    def contains(self, value):
        """`lower < value < upper`."""
        return self.lower < value < self.upper


class Real(AbstractBijector):
    """No constraint (the identity)."""

    def forward(self, z):
        """`z`."""
        return z

    def inverse(self, value):
        """`value`."""
        return jnp.asarray(value, float)

    def contains(self, value):
        """Every finite value."""
        return math.isfinite(value)


class GainSpace(eqx.Module):
    """Named gains and the range of each: maps unconstrained parameters to gains and back.

    Attributes:
        bijectors: Gain name → `AbstractBijector`, in a fixed order.
    """

    bijectors: dict[str, AbstractBijector]

    def __check_init__(self):
        if not self.bijectors:
            raise ValueError("GainSpace.bijectors: expected at least one gain, got none.")
        for name, b in self.bijectors.items():
            if not isinstance(b, AbstractBijector):
                raise ValueError(f"GainSpace.bijectors[{name!r}]: expected an AbstractBijector, got {type(b).__name__}.")

    @property
    def names(self) -> tuple[str, ...]:
        """The gain names, in order."""
        return tuple(self.bijectors)

    def to_gains(self, params: Mapping[str, Array]) -> dict[str, Array]:
        """Unconstrained parameters → gains."""
        return {name: b.forward(params[name]) for name, b in self.bijectors.items()}

    def to_params(self, gains: Mapping[str, float]) -> dict[str, Array]:
        """Gains → unconstrained parameters (validated).

        Raises:
            ValueError: For a missing gain or a value outside its range.
        """
        out = {}
        for name, b in self.bijectors.items():
            if name not in gains:
                raise ValueError(f"GainSpace: initial gain {name!r} missing; expected the gains {list(self.bijectors)}.")
            value = float(gains[name])
            if not b.contains(value):
                raise ValueError(f"GainSpace: gain {name!r} = {value} is outside the range of {b}.")
            out[name] = b.inverse(value)
        return out
