r"""The overhead crane (3.68)–(3.70), Fig. 3.5 (spec §7.2), reordered into the lower-actuated form (3.2).

$q = [\theta, x]$: payload swing angle from the downward vertical (passive) and cart position (active).
$m$ is the payload mass and $M$ the cart mass (spec §10 item 9); the rope of length $l$ is massless.

$$M(q) = \begin{bmatrix}ml^2 & ml\cos\theta\\ ml\cos\theta & m+M\end{bmatrix},\qquad \mathcal V = -mgl\cos\theta,$$

so the cart row reads $(m+M)\ddot x + ml\cos\theta\,\ddot\theta - ml\sin\theta\,\dot\theta^2 = u + d_x$ and
$\ddot x = \vartheta(\dot\theta^2\sin\theta - \ddot\theta\cos\theta) + u/(m+M)$ with $\vartheta = ml/(m+M)$ (3.70).
"""

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from .._misc import as_float, as_inexact
from .._validation import check_greater_than, scale_message
from ._underactuated import AbstractUnderactuatedPlant

_PARAMETERS = ("cart_mass", "payload_mass", "length")


class OverheadCrane(AbstractUnderactuatedPlant):
    r"""Overhead crane (3.68), $q = [\theta, x]$, input: force on the cart.

    Defaults are the spec §9 #9 proposals (a round-number tabletop rig).

    Attributes:
        cart_mass: $M$ (kg).
        payload_mass: $m$ (kg).
        length: Rope length $l$ (m).
        g: Gravity (m/s²).
    """

    num_dof: ClassVar[int] = 2
    num_passive: ClassVar[int] = 1
    state_dim: ClassVar[int] = 4
    input_dim: ClassVar[int] = 1
    disturbance_dim: ClassVar[int] = 2
    # `lost`: the cart is more than 2 m off the reference (2.5x the Ch.3 reference amplitude 0.8 m).
    lost_bound: ClassVar[float] = 2.0

    cart_mass: Float[Array, ""] = eqx.field(converter=as_float, default=10.0)
    payload_mass: Float[Array, ""] = eqx.field(converter=as_float, default=2.0)
    length: Float[Array, ""] = eqx.field(converter=as_float, default=1.0)
    g: Float[Array, ""] = eqx.field(converter=as_float, default=9.81)

    def __check_init__(self):
        for name in (*_PARAMETERS, "g"):
            value = getattr(self, name)
            if jnp.shape(value) != ():
                raise ValueError(f"OverheadCrane.{name} must be a scalar, got shape {jnp.shape(value)}.")
            if not isinstance(value, jax.core.Tracer) and not float(value) > 0:
                raise ValueError(f"OverheadCrane.{name} must be > 0, got {float(value)}.")

    def mass_matrix(self, q):
        r"""(3.68) in the order $[\theta, x]$."""
        m, l = self.payload_mass, self.length
        c = m * l * jnp.cos(q[0])
        return jnp.stack([jnp.stack([m * l**2 + 0 * c, c]), jnp.stack([c, m + self.cart_mass + 0 * c])])

    def potential_energy(self, q):
        r"""$-mgl\cos\theta$ (the cart moves horizontally)."""
        return -self.payload_mass * self.g * self.length * jnp.cos(q[0])

    def regressor(self, q, qdot, qddot):
        r"""(3.70): $Y = \dot\theta^2\sin\theta - \ddot\theta\cos\theta$."""
        return jnp.reshape(qdot[0] ** 2 * jnp.sin(q[0]) - qddot[0] * jnp.cos(q[0]), (1, 1))

    def parameters(self):
        r"""$\vartheta = ml/(m + M)$ (3.70)."""
        return jnp.reshape(self.payload_mass * self.length / (self.payload_mass + self.cart_mass), (1,))

    def scaled(self, factor: Float[ArrayLike, ""]) -> "OverheadCrane":
        """Masses and length multiplied by `factor` (Condition 3's nominal model: `scaled(0.5)`, spec §7.2)."""
        f = check_greater_than("OverheadCrane.scaled", "factor", as_inexact(factor), 0.0, scale_message)
        return eqx.tree_at(lambda p: tuple(getattr(p, n) for n in _PARAMETERS), self,
                           tuple(f * getattr(self, n) for n in _PARAMETERS))
