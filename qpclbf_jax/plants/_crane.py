r"""The overhead crane (3.68)–(3.70), Fig. 3.5 (spec §7.2), reordered into the lower-actuated form (3.2).

$q = [\theta, x]$: payload swing angle from the downward vertical (passive) and cart position (active).
$m$ is the payload mass and $M$ the cart mass (spec §10 item 9); the rope of length $l$ is massless.

$$M(q) = \begin{bmatrix}ml^2 & ml\cos\theta\\ ml\cos\theta & m+M\end{bmatrix},\qquad \mathcal V = -mgl\cos\theta,$$

so the cart row reads $(m+M)\ddot x + ml\cos\theta\,\ddot\theta - ml\sin\theta\,\dot\theta^2 = u + d_x$ and
$\ddot x = \vartheta(\dot\theta^2\sin\theta - \ddot\theta\cos\theta) + u/(m+M)$ with $\vartheta = ml/(m+M)$ (3.70).
"""

import abc
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from .._misc import as_float, as_inexact
from .._validation import check_greater_than, scale_message
from ._underactuated import AbstractUnderactuatedPlant

class AbstractCrane(AbstractUnderactuatedPlant):
    r"""What every crane here shares: a cart on a rail, a payload on a rope, one passive swing angle $q_0 = \theta$.

    The cart and payload masses are fields here (so they come first in every crane's field order); a
    subclass adds its own parameters and `g`, and names in `scaled_fields` those `scaled` multiplies. Every
    one of those and `g` must be a scalar $> 0$ (`__check_init__`). The potential energy
    $-mg\ell\cos\theta$ takes the rope length from `rope_length(q)`, a parameter or a coordinate.
    """

    num_passive: ClassVar[int] = 1
    # `lost`: the cart (or any active coordinate) more than 2 m off its reference (2.5x the Ch.3 reference
    # amplitude 0.8 m).
    lost_bound: ClassVar[float] = 2.0
    scaled_fields: ClassVar[tuple[str, ...]]

    cart_mass: Float[Array, ""] = eqx.field(converter=as_float, default=10.0)
    payload_mass: Float[Array, ""] = eqx.field(converter=as_float, default=2.0)
    g: eqx.AbstractVar[Float[Array, ""]]

    def __check_init__(self):
        name = type(self).__name__
        for field in (*self.scaled_fields, "g"):
            value = getattr(self, field)
            if jnp.shape(value) != ():
                raise ValueError(f"{name}.{field} must be a scalar, got shape {jnp.shape(value)}.")
            if not isinstance(value, jax.core.Tracer) and not float(value) > 0:
                raise ValueError(f"{name}.{field} must be > 0, got {float(value)}.")

    @abc.abstractmethod
    def rope_length(self, q: Float[Array, " n"]) -> Float[Array, ""]:
        r"""The rope length $\ell$ at configuration $q$."""

    def potential_energy(self, q):
        r"""$-mg\ell\cos\theta$ (the cart moves horizontally)."""
        return -self.payload_mass * self.g * self.rope_length(q) * jnp.cos(q[0])

    def _scaled(self, factor):
        f = check_greater_than(f"{type(self).__name__}.scaled", "factor", as_inexact(factor), 0.0, scale_message)
        return eqx.tree_at(lambda p: tuple(getattr(p, n) for n in self.scaled_fields), self,
                           tuple(f * getattr(self, n) for n in self.scaled_fields))


class OverheadCrane(AbstractCrane):
    r"""Overhead crane (3.68), $q = [\theta, x]$, input: force on the cart.

    Defaults are the spec §9 #9 proposals (a round-number tabletop rig).

    Attributes:
        cart_mass: $M$ (kg).
        payload_mass: $m$ (kg).
        length: Rope length $l$ (m).
        g: Gravity (m/s²).
    """

    num_dof: ClassVar[int] = 2
    state_dim: ClassVar[int] = 4
    input_dim: ClassVar[int] = 1
    disturbance_dim: ClassVar[int] = 2
    scaled_fields: ClassVar[tuple[str, ...]] = ("cart_mass", "payload_mass", "length")

    length: Float[Array, ""] = eqx.field(converter=as_float, default=1.0)
    g: Float[Array, ""] = eqx.field(converter=as_float, default=9.81)

    def rope_length(self, q):
        """The fixed rope length $l$."""
        return self.length

    def mass_matrix(self, q):
        r"""(3.68) in the order $[\theta, x]$."""
        m, l = self.payload_mass, self.length
        c = m * l * jnp.cos(q[0])
        return jnp.stack([jnp.stack([m * l**2 + 0 * c, c]), jnp.stack([c, m + self.cart_mass + 0 * c])])

    def regressor(self, q, qdot, qddot):
        r"""(3.70): $Y = \dot\theta^2\sin\theta - \ddot\theta\cos\theta$."""
        return jnp.reshape(qdot[0] ** 2 * jnp.sin(q[0]) - qddot[0] * jnp.cos(q[0]), (1, 1))

    def parameters(self):
        r"""$\vartheta = ml/(m + M)$ (3.70)."""
        return jnp.reshape(self.payload_mass * self.length / (self.payload_mass + self.cart_mass), (1,))

    def scaled(self, factor: Float[ArrayLike, ""]) -> "OverheadCrane":
        """Masses and length multiplied by `factor` (Condition 3's nominal model: `scaled(0.5)`, spec §7.2)."""
        return self._scaled(factor)


class HoistingCrane(AbstractCrane):
    r"""Overhead crane with a hoist: $q = [\theta, x, \ell]$, one passive swing angle and two inputs ($n_a = 2$).

    Not in the thesis: the Chapter 3 example with more than one actuated coordinate (the cart force and the
    hoist force that winds the rope). The payload hangs at $(x + \ell\sin\theta,\ -\ell\cos\theta)$ on a massless
    rope of variable length $\ell$; the hoist's drum is lumped into an equivalent mass $m_h$ moving with $\ell$.

    $$M(q) = \begin{bmatrix}m\ell^2 & m\ell\cos\theta & 0\\ m\ell\cos\theta & M+m & m\sin\theta\\ 0 & m\sin\theta & m+m_h\end{bmatrix},
    \qquad \mathcal V = -mg\ell\cos\theta.$$

    The active rows, solved row-wise as (3.5)–(3.6) ($M_{aa}$ has a constant diagonal):

    $$\ddot x = \vartheta_1\big[-\ddot\ell\sin\theta - 2\dot\ell\dot\theta\cos\theta - \ell(\ddot\theta\cos\theta - \dot\theta^2\sin\theta)\big] + \frac{u_x}{M+m},$$
    $$\ddot\ell = \vartheta_2\big[\ell\dot\theta^2 + g\cos\theta - \ddot x\sin\theta\big] + \frac{u_\ell}{m+m_h},
    \qquad \vartheta = \Big[\frac{m}{M+m},\ \frac{m}{m+m_h}\Big].$$

    A positive $u_\ell$ lengthens the rope, so holding the payload takes $u_\ell \approx -mg$.

    Attributes:
        cart_mass: $M$ (kg).
        payload_mass: $m$ (kg).
        hoist_mass: $m_h$ (kg), the drum's inertia over its radius squared.
        g: Gravity (m/s²).
    """

    num_dof: ClassVar[int] = 3
    state_dim: ClassVar[int] = 6
    input_dim: ClassVar[int] = 2
    disturbance_dim: ClassVar[int] = 3
    scaled_fields: ClassVar[tuple[str, ...]] = ("cart_mass", "payload_mass", "hoist_mass")

    hoist_mass: Float[Array, ""] = eqx.field(converter=as_float, default=1.0)
    g: Float[Array, ""] = eqx.field(converter=as_float, default=9.81)

    def rope_length(self, q):
        r"""The coordinate $\ell = q_2$."""
        return q[2]

    def mass_matrix(self, q):
        r"""$M(q)$ in the order $[\theta, x, \ell]$."""
        m = self.payload_mass
        s, c, l = jnp.sin(q[0]), jnp.cos(q[0]), q[2]
        zero = 0 * s
        return jnp.stack([m * l**2, m * l * c, zero, m * l * c, m + self.cart_mass + zero, m * s,
                          zero, m * s, m + self.hoist_mass + zero]).reshape(3, 3)

    def regressor(self, q, qdot, qddot):
        r"""$Y = \mathrm{diag}(Y_x, Y_\ell)$ of the two active rows (class docstring)."""
        s, c, l = jnp.sin(q[0]), jnp.cos(q[0]), q[2]
        th_d, l_d = qdot[0], qdot[2]
        y_x = -qddot[2] * s - 2 * l_d * th_d * c - l * (qddot[0] * c - th_d**2 * s)
        y_l = l * th_d**2 + self.g * c - qddot[1] * s
        zero = 0 * y_x
        return jnp.stack([y_x, zero, zero, y_l]).reshape(2, 2)

    def parameters(self):
        r"""$\vartheta = [m/(M+m),\ m/(m+m_h)]$."""
        m = self.payload_mass
        return jnp.stack([m / (m + self.cart_mass), m / (m + self.hoist_mass)])

    def with_payload(self, payload_mass: Float[ArrayLike, ""]) -> "HoistingCrane":
        """The same crane carrying another payload (the natural uncertainty of a crane: the load it lifts)."""
        m = check_greater_than("HoistingCrane.with_payload", "payload_mass", as_inexact(payload_mass), 0.0,
                               lambda lower, got: f"must be a mass > {lower:g} kg, got {got}.")
        return eqx.tree_at(lambda p: p.payload_mass, self, m)

    def scaled(self, factor: Float[ArrayLike, ""]) -> "HoistingCrane":
        """Every mass multiplied by `factor` (ϑ is a mass ratio: only the input gains B change)."""
        return self._scaled(factor)
