"""Abstract plant interface."""

import abc
import math
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._interfaces import AbstractPlant as AbstractPlant


class AbstractSecondOrderPlant(AbstractPlant):
    r"""SISO plants of the thesis's class (2.5): $\dot x_1 = x_2$, $\dot x_2 = f(x) + b u + d$.

    With a known basis $\Phi(x)$ the drift is linearly parametrised, $f(x) = \theta^{*T}\Phi(x)$ (2.7).
    """

    state_dim: ClassVar[int] = 2
    input_dim: ClassVar[int] = 1
    disturbance_dim: ClassVar[int] = 1

    @abc.abstractmethod
    def drift(self, x: Float[Array, " 2"]) -> Float[Array, ""]:
        """The drift $f(x)$ of (2.5)."""

    @abc.abstractmethod
    def input_gain(self, x: Float[Array, " 2"]) -> Float[Array, ""]:
        """The control coefficient $b$ of (2.5)."""

    @abc.abstractmethod
    def regressor(self, x: Float[Array, " 2"]) -> Float[Array, " r"]:
        r"""The known basis $\Phi(x)$ of (2.7)."""

    def vector_field(self, t, x, u, d):
        """(2.5) with the disturbance in the input channel."""
        del t
        accel = self.drift(x) + self.input_gain(x) * u[0] + d[0]
        return jnp.stack([x[1], accel.astype(x.dtype)])
