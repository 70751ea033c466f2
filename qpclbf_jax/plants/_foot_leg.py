r"""The foot-leg robot on deformable ground (3.61)–(3.67), Figs. 3.1–3.2 (spec §7.1).

$q = [y, \theta, \alpha]$: ankle height (0 at undeformed springs, up), foot angle, leg angle relative
to the foot ($\phi = \theta + \alpha$ absolute). Two vertical springs at the foot ends $y_{r,l} = y \mp \delta\sin\theta$
("unidirectional": a pulling force means the robot fell; modelled bilaterally, spec §10 item 7).
$n = 3$, $l = 2$ passive $(y, \theta)$, one actuated ankle $\alpha$.

$$T = \tfrac12(m_f+m_l)\dot y^2 - m_ll_{cm}\sin\phi\,\dot y\dot\phi + \tfrac12(m_ll_{cm}^2+I_l)\dot\phi^2 + \tfrac12I_f\dot\theta^2,\quad
\mathcal V = (m_f+m_l)gy + m_lgl_{cm}\cos\phi + \tfrac12k(y_r^2+y_l^2).$$

$I_l$ is about the leg's CoM and $I_f$ about the ankle (spec §10 item 3). Ground damping $c_g$ (spec §9 #7, [P])
adds $F_s = -k[y_r, y_l] - c_gJ\dot q$ with $J$ of (3.62); $c_g = 0$ is the literal model.
"""

import math
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from .._misc import as_float, as_inexact
from .._validation import check_greater_than, scale_message
from ._underactuated import AbstractUnderactuatedPlant

_PARAMETERS = ("m_f", "m_l", "l_cm", "delta", "k", "I_l", "I_f", "c_g")


class FootLeg(AbstractUnderactuatedPlant):
    r"""Foot-leg robot (3.61)–(3.63) with the Christoffel $C$ (spec §10 item 5) and optional ground damping.

    Defaults are the spec §9 proposals (#1–#8): they put the quasi-static stabilisation range at
    $\alpha\in[-0.27, 0.27]$ rad (3.64)–(3.65).

    Attributes:
        m_f, m_l: Foot and leg masses (kg).
        l_cm: Ankle to leg CoM (m).
        delta: Ankle to foot tip, spring lever (m).
        k: Stiffness of each spring (N/m).
        I_l: Leg inertia about its CoM (kg m²).
        I_f: Foot inertia about the ankle (kg m²).
        c_g: Ground damping of each spring (N s/m), 0 = literal model.
        g: Gravity (m/s²).
    """

    num_dof: ClassVar[int] = 3
    num_passive: ClassVar[int] = 2
    state_dim: ClassVar[int] = 6
    input_dim: ClassVar[int] = 1
    disturbance_dim: ClassVar[int] = 3
    # `lost`: the active (leg) angle is more than a quarter turn off the reference; the Ch.3 runners also
    # count a fall (a negative spring force) as lost.
    lost_bound: ClassVar[float] = math.pi / 2

    m_f: Float[Array, ""] = eqx.field(converter=as_float, default=2.0)
    m_l: Float[Array, ""] = eqx.field(converter=as_float, default=36.0)
    l_cm: Float[Array, ""] = eqx.field(converter=as_float, default=0.5)
    delta: Float[Array, ""] = eqx.field(converter=as_float, default=0.2)
    k: Float[Array, ""] = eqx.field(converter=as_float, default=5850.0)
    I_l: Float[Array, ""] = eqx.field(converter=as_float, default=3.0)
    I_f: Float[Array, ""] = eqx.field(converter=as_float, default=3.0)
    c_g: Float[Array, ""] = eqx.field(converter=as_float, default=400.0)
    g: Float[Array, ""] = eqx.field(converter=as_float, default=9.81)

    def __check_init__(self):
        for name in (*_PARAMETERS, "g"):
            value = getattr(self, name)
            if jnp.shape(value) != ():
                raise ValueError(f"FootLeg.{name} must be a scalar, got shape {jnp.shape(value)}.")
            if not isinstance(value, jax.core.Tracer):
                v = float(value)
                if not (v >= 0 if name == "c_g" else v > 0):
                    raise ValueError(f"FootLeg.{name} must be {'>= 0' if name == 'c_g' else '> 0'}, got {v}.")

    def mass_matrix(self, q):
        """(3.63), $I_l$ about the leg CoM."""
        s = -self.m_l * self.l_cm * jnp.sin(q[1] + q[2])
        a = self.m_l * self.l_cm**2 + self.I_l
        m = self.m_f + self.m_l + 0 * s
        a = a + 0 * s
        # One stack of the nine entries: nested stacks are four concatenations (kernels) per call.
        return jnp.stack([m, s, s, s, a + self.I_f, a, s, a, a]).reshape(3, 3)

    def spring_deflections(self, q: Float[Array, " 3"]) -> Float[Array, " 2"]:
        r"""$[y_r, y_l] = [y - \delta\sin\theta,\ y + \delta\sin\theta]$."""
        return jnp.stack([q[0] - self.delta * jnp.sin(q[1]), q[0] + self.delta * jnp.sin(q[1])])

    def contact_jacobian(self, q: Float[Array, " 3"]) -> Float[Array, "2 3"]:
        r"""$J$ of (3.62): $[\dot y_r, \dot y_l] = J\dot q$."""
        c = self.delta * jnp.cos(q[1])
        one, zero = jnp.ones_like(c), jnp.zeros_like(c)
        return jnp.stack([jnp.stack([one, -c, zero]), jnp.stack([one, c, zero])])

    def spring_forces(self, q: Float[Array, " 3"], qdot: Float[Array, " 3"]) -> Float[Array, " 2"]:
        r"""$[F_{sr}, F_{sl}] = -k[y_r, y_l] - c_gJ\dot q$ (positive = push; negative = the robot fell)."""
        return -self.k * self.spring_deflections(q) - self.c_g * self.contact_jacobian(q) @ qdot

    def potential_energy(self, q):
        """Gravity of foot and leg plus the two springs."""
        yr, yl = self.spring_deflections(q)
        return ((self.m_f + self.m_l) * self.g * q[0] + self.m_l * self.g * self.l_cm * jnp.cos(q[1] + q[2])
                + 0.5 * self.k * (yr**2 + yl**2))

    def nonconservative_force(self, q, qdot):
        r"""Ground damping $-c_gJ^TJ\dot q$ ([P], spec §9 #7)."""
        J = self.contact_jacobian(q)
        return -self.c_g * J.T @ (J @ qdot)

    def regressor(self, q, qdot, qddot):
        r"""(3.67): $Y = [-\ddot\theta,\ \sin(\theta+\alpha)(g + \ddot y)]$."""
        del qdot
        return jnp.stack([-qddot[1], jnp.sin(q[1] + q[2]) * (self.g + qddot[0])])[None, :]

    def parameters(self):
        r"""$\vartheta = [1,\ m_ll_{cm}/(I_l + m_ll_{cm}^2)]$ (3.67)."""
        a = self.I_l + self.m_l * self.l_cm**2
        return jnp.stack([jnp.ones_like(a), self.m_l * self.l_cm / a])

    def scaled(self, factor: Float[ArrayLike, ""]) -> "FootLeg":
        r"""Every physical parameter except $g$ multiplied by `factor` ("all parameters perturbed by Δ", spec §9 #10).

        The controller's nominal model under Condition 1 is `FootLeg().scaled(1 / 1.4)`.
        """
        f = check_greater_than("FootLeg.scaled", "factor", as_inexact(factor), 0.0, scale_message)
        return eqx.tree_at(lambda p: tuple(getattr(p, n) for n in _PARAMETERS), self,
                           tuple(f * getattr(self, n) for n in _PARAMETERS))

    # ---------------------------------------------------------------- quasi-static analysis
    def quasi_static_equilibrium(self, alpha0: Float[ArrayLike, "*b"], iterations: int = 30):
        r"""Solve (3.64) for $(y_e, \theta_e)$ on the stable branch through $\theta_e = 0$ and return (3.65).

        Newton iterations (a fixed number, vmappable) on $k\delta^2\sin2\theta - gl_{cm}m_l\sin(\theta+\alpha_0) = 0$
        from the small-angle guess $\theta_e \approx \beta\alpha_0/(2-\beta)$, $\beta = gl_{cm}m_l/(k\delta^2)$.

        Returns:
            `(y_e, theta_e, F_sre, F_sle)`.
        """
        alpha0 = as_inexact(alpha0)
        beta = self.g * self.l_cm * self.m_l / (self.k * self.delta**2)
        a, b = self.k * self.delta**2, self.g * self.l_cm * self.m_l

        def newton(theta, _):
            r = a * jnp.sin(2 * theta) - b * jnp.sin(theta + alpha0)
            dr = 2 * a * jnp.cos(2 * theta) - b * jnp.cos(theta + alpha0)
            return theta - r / dr, None

        theta, _ = jax.lax.scan(newton, beta * alpha0 / (2 - beta), None, length=iterations)
        y = -(self.m_f + self.m_l) * self.g / (2 * self.k) + 0 * theta
        half = 0.5 * (self.m_f + self.m_l) * self.g
        return y, theta, half + self.k * self.delta * jnp.sin(theta), half - self.k * self.delta * jnp.sin(theta)

    def stabilisation_range(self) -> Float[Array, ""]:
        r"""$\alpha^*$ of the closed form (spec §7.1): the QSE keeps both springs pushing for $|\alpha_0| \le \alpha^*$.

        $\theta^* = \arcsin\frac{(m_f+m_l)g}{2k\delta}$, $\alpha^* = \arcsin\frac{k\delta^2\sin2\theta^*}{gl_{cm}m_l} - \theta^*$.
        """
        theta = jnp.arcsin((self.m_f + self.m_l) * self.g / (2 * self.k * self.delta))
        return jnp.arcsin(self.k * self.delta**2 * jnp.sin(2 * theta) / (self.g * self.l_cm * self.m_l)) - theta
