"""The interfaces the closed loop sees: `AbstractPlant`, `AbstractController`, `Diagnostics`.

This module sits below both `qpclbf_jax.sim` and `qpclbf_jax.controllers` (and `plants`), so that
`sim` depends only on it and never imports a controller or plant module (the old upward import
`sim -> controllers._base`). The classes are re-exported from their old homes, unchanged.
"""

import abc
import math
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int, PyTree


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


class Diagnostics(eqx.Module):
    r"""What a controller reports at each sample instant.

    Attributes:
        tracking_error: $e = y_d - y$ (Chapter 2's sign, (2.9)).
        tracking_error_rate: $\dot e$.
        lyapunov: The CLF value $V$ at the sample.
        v_opt: The QP's virtual input.
        slack: The CLF slack $\rho$ (0 when the CLF row holds).
        qp_status: A `qpclbf_jax.qp.QPStatus` value, as an int.
        barrier: Barrier values $h_i(x)$ ($\ge 0$ is safe); shape (0,) without barriers.
        input_limit: $|u|$ at which the input counts as saturated (inf when unbounded).
    """

    tracking_error: Float[Array, " p"]
    tracking_error_rate: Float[Array, " p"]
    lyapunov: Float[Array, ""]
    v_opt: Float[Array, " q"]
    slack: Float[Array, ""]
    qp_status: Int[Array, ""]
    barrier: Float[Array, " nh"]
    input_limit: Float[Array, " m"]


class AbstractController(eqx.Module):
    """A sampled-data controller with continuous and discrete internal states.

    The closed loop (`qpclbf_jax.simulate`) calls, at each sample instant $t_k$:

    1. `sample(t_k, x_k, continuous, discrete)` → `(u_k, discrete', diagnostics)`: the control held
       on $[t_k, t_{k+1})$ (zero-order hold) and the updated discrete state (history stacks,
       filters, pending samples);
    2. then diffrax integrates the plant together with `rate(t, x, u_k, continuous, discrete')`,
       the time derivative of the continuous controller states (adaptive weights), over the
       interval with `u_k` and `discrete'` frozen.

    Controllers without internal state return empty tuples from `init`.
    """

    @abc.abstractmethod
    def init(self, t0: Float[Array, ""], x0: Float[Array, " n"]) -> tuple[PyTree, PyTree]:
        """Initial `(continuous, discrete)` controller states."""

    @abc.abstractmethod
    def sample(
        self,
        t: Float[Array, ""],
        x: Float[Array, " n"],
        continuous: PyTree,
        discrete: PyTree,
    ) -> tuple[Float[Array, " m"], PyTree, Diagnostics]:
        """Control at a sample instant."""

    def rate(
        self,
        t: Float[Array, ""],
        x: Float[Array, " n"],
        u: Float[Array, " m"],
        continuous: PyTree,
        discrete: PyTree,
    ) -> PyTree:
        """Time derivative of the continuous states; zero for a controller without them."""
        del t, x, u, discrete
        return jax_tree_zeros_like(continuous)


def jax_tree_zeros_like(tree: PyTree) -> PyTree:
    """`jnp.zeros_like` on every leaf."""
    return jax.tree_util.tree_map(jnp.zeros_like, tree)
