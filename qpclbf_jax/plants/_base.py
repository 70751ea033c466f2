"""Abstract plant interface."""

import abc
import math
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float


class AbstractPlant(eqx.Module):
    r"""A continuous-time plant $\dot x = F(t, x, u, d)$.

    Every physical parameter is a traced array leaf, so a batch of uncertain plants is one
    `jax.vmap` over a plant PyTree, and gradients with respect to parameters exist.

    `d` is the generalised disturbance (a push, a sinusoid, noise) entering the plant; its
    dimension is `disturbance_dim`.

    `lost_bound` and `lost_barrier_tolerance` are the plant's defaults for `simulate`'s `lost` flag:
    a run is lost when its peak tracking error $\max_k\|e_k\|_\infty$ exceeds `lost_bound` (in the
    tracked output's units) or its barrier is breached by more than `lost_barrier_tolerance` (in the
    barrier's units); `inf` turns a test off.
    """

    state_dim: ClassVar[int]
    input_dim: ClassVar[int]
    disturbance_dim: ClassVar[int]
    lost_bound: ClassVar[float] = math.inf
    lost_barrier_tolerance: ClassVar[float] = math.inf

    @abc.abstractmethod
    def vector_field(
        self,
        t: Float[Array, ""],
        x: Float[Array, " n"],
        u: Float[Array, " m"],
        d: Float[Array, " d"],
    ) -> Float[Array, " n"]:
        """Time derivative of the state."""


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
