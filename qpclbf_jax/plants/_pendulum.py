"""The inverted pendulum (2.86) of the thesis's Chapter 2 experiments."""

import math
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from .._misc import as_float, as_inexact
from .._validation import check_greater_than, uncertainty_message
from ._base import AbstractSecondOrderPlant

NOMINAL_THETA = (1.0, -1.0)
NOMINAL_B = 1.0


@jax.custom_jvp
def _pendulum_basis(x):
    return jnp.stack([jnp.sin(x[0]), x[1] * jnp.abs(x[1])])


@_pendulum_basis.defjvp
def _pendulum_basis_jvp(primals, tangents):
    # Component i of Φ depends on x_i only, so the Jacobian is diagonal: writing the tangent as one
    # elementwise product makes its transpose elementwise too. Autodiff of the stack of slices instead
    # transposes into pads and adds, once per solver stage, and dominated the reverse-mode step.
    (x,), (x_dot,) = primals, tangents
    slope = jnp.stack([jnp.cos(x[0]), 2.0 * jnp.abs(x[1])])
    return _pendulum_basis(x), slope * x_dot


class InvertedPendulum(AbstractSecondOrderPlant):
    r"""Inverted pendulum (2.86): $\dot x_1 = x_2$, $\dot x_2 = \theta_1\sin x_1 + \theta_2 x_2|x_2| + b u + d$.

    $x_1$ is the angle (rad), $x_2$ the angular velocity (rad/s), $u$ the joint torque (N·m).
    The nominal plant has $\theta^* = [1, -1]$ and $b = 1$; the basis is
    $\Phi(x) = [\sin x_1,\ x_2|x_2|]$.

    Attributes:
        theta: Coefficients of $\Phi(x)$ in the drift, shape (2,).
        b: Control coefficient.
    """

    theta: Float[Array, " 2"] = eqx.field(converter=as_float, default=NOMINAL_THETA)
    b: Float[Array, ""] = eqx.field(converter=as_float, default=NOMINAL_B)
    # `lost`: the angle is more than a quarter turn off the reference; or the velocity ZCBF (Ch.2) is
    # breached by more than 0.1 rad/s (a tenth of E2.3/E2.4's |v| <= 1 rad/s band).
    lost_bound: ClassVar[float] = math.pi / 2
    lost_barrier_tolerance: ClassVar[float] = 0.1

    def __check_init__(self):
        if jnp.shape(self.theta) != (2,):
            raise ValueError(f"InvertedPendulum.theta must have shape (2,), got {jnp.shape(self.theta)}.")
        if jnp.shape(self.b) != ():
            raise ValueError(f"InvertedPendulum.b must be a scalar, got shape {jnp.shape(self.b)}.")

    def regressor(self, x):
        r"""$\Phi(x) = [\sin x_1, x_2|x_2|]$."""
        return _pendulum_basis(x)

    def drift(self, x):
        r"""$f(x) = \theta^T\Phi(x)$."""
        # XLA's dot, not `_linalg.dot`: unrolled, this one product made the vmapped closed loop slower
        # (QP-ARCLF Monte Carlo member 1.8x, W1 QP-CLF surface 1.2-1.3x; CPU time, interleaved, pinned),
        # the opposite of the CLF's products. The scope names it for the step's no-dot test.
        with jax.named_scope("pendulum_drift_dot"):
            return jnp.dot(self.theta, self.regressor(x))

    def input_gain(self, x):
        """The constant control coefficient $b$."""
        del x
        return self.b

    def perturbed(self, delta_theta: ArrayLike, delta_b: ArrayLike) -> "InvertedPendulum":
        r"""Multiplicative uncertainty of E2.2: $\theta \to (1+\Delta\theta)\theta$, $b \to (1+\Delta b)b$.

        The same factor scales both components of $\theta$ (spec §8 #23: one scalar axis in Fig. 2.5).

        Raises:
            ValueError: For a concrete $\Delta \le -1$ (the sign of the plant would flip), with the sweep
                axes' sentence; a traced one stops the run through `equinox.error_if`.
        """
        owner = "InvertedPendulum.perturbed"
        delta_theta = check_greater_than(owner, "delta_theta", as_inexact(delta_theta), -1.0, uncertainty_message)
        delta_b = check_greater_than(owner, "delta_b", as_inexact(delta_b), -1.0, uncertainty_message)
        factor_theta = (1.0 + delta_theta).astype(self.theta.dtype)
        factor_b = (1.0 + delta_b).astype(self.b.dtype)
        return eqx.tree_at(lambda p: (p.theta, p.b), self, (factor_theta * self.theta, factor_b * self.b))
