r"""The underwater vehicle (5.55)–(5.56) of Chapter 5."""

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._misc import as_float
from ._mass_damper import AbstractIsolatedPlant, _check_scalar_fields


class UnderwaterVehicle(AbstractIsolatedPlant):
    r"""Underwater vehicle (5.55)–(5.56): $m\ddot x + c\,\dot x|\dot x| = u$ (Table 5.1 defaults).

    $n = 2$, $X = [x, \dot x]$ (m, m/s), $\varphi = -\dot x^2\,\mathrm{sign}(\dot x) = -\dot x|\dot x|$,
    $\phi = 1$, $a = c/m$, $b = 1/m$, so $\Theta = [m, c]$.

    Attributes:
        mass: $m$ (kg).
        drag: Drag coefficient $c$ (N s²/m²).
    """

    state_dim: ClassVar[int] = 2
    order: ClassVar[int] = 2

    mass: Float[Array, ""] = eqx.field(converter=as_float, default=7.0)
    drag: Float[Array, ""] = eqx.field(converter=as_float, default=3.0)

    def __check_init__(self):
        _check_scalar_fields("UnderwaterVehicle", self, ("mass", "drag"))

    def regressor(self, X):
        r"""$\varphi = -\dot x|\dot x|$ (5.56)."""
        return -(X[1] * jnp.abs(X[1]))[None]

    def gain_function(self, X):
        r"""$\phi = 1$."""
        return jnp.ones_like(X[0])

    @property
    def theta(self):
        r"""$\Theta = [m, c]$."""
        return jnp.stack([self.mass, self.drag])
