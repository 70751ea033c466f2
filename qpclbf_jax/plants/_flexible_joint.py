r"""Series-elastic chains with a diagonal inertia matrix: the class (4.1) of Chapter 4, and its example (4.117).

$n$ rotors on one axis, coupled by torsional springs: rotor 1 is the link (gravity acts on it), rotor $n$ is
the motor (the only actuated coordinate), and rotors $2..n-1$ are intermediate elastic stages.

$$M = \mathrm{diag}(I_1,\dots,I_n),\qquad \mathcal V(q) = MgL(1-\cos q_1) + \sum_{i=1}^{n-1}\tfrac12K_i(q_i-q_{i+1})^2,\qquad C
\equiv 0,$$

so $G(q) = \nabla\mathcal V$ and the rows of (4.1) read $I_i\ddot q_i + g_i(q) = \delta_{in}u + d_i$. For $n = 2$ this is the
single-link flexible-joint robot (4.117) of Spong, with $I_1 = I$ (link), $I_2 = J$ (motor) and the spring $K$.

The coordinates are ordered "lower actuated" as every underactuated plant of the library: the first $n-1$
are passive. The plant state is the library's $x = [q;\ \dot q]$; Chapter 4's $z = [q_1,\dot q_1,\dots,q_n,\dot q_n]$
is `to_strict_feedback_state(x)`.

References:
    Spong, "Modeling and control of elastic joint robots", ASME J. Dyn. Syst. Meas. Control 109, 1987.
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


def _vector(a):
    return jnp.atleast_1d(as_float(a))


class AbstractSeriesElasticChain(AbstractUnderactuatedPlant):
    r"""An $n$-rotor series-elastic chain (module docstring); `num_dof` is fixed by the subclass.

    Attributes:
        inertias: $I_1..I_n$ (kg m²), link first, motor last.
        stiffness: $K_1..K_{n-1}$ (N m/rad), $K_i$ couples rotors $i$ and $i+1$.
        gravity_torque: $MgL$ (N m), the gravity torque amplitude on the link.
    """

    num_passive: ClassVar[int]
    input_dim: ClassVar[int] = 1
    # `lost`: the link angle is more than a quarter turn off the reference, or the |z_n| <= 2pi/5 barrier
    # (Ch.4) is breached by more than 0.1 rad.
    lost_bound: ClassVar[float] = math.pi / 2
    lost_barrier_tolerance: ClassVar[float] = 0.1

    inertias: Float[Array, " n"] = eqx.field(converter=_vector)
    stiffness: Float[Array, " n1"] = eqx.field(converter=_vector)
    gravity_torque: Float[Array, ""] = eqx.field(converter=as_float)

    def __check_init__(self):
        name = type(self).__name__
        n = self.num_dof
        if self.inertias.shape != (n,):
            raise ValueError(f"{name}.inertias must have shape ({n},) (one per rotor), got {self.inertias.shape}.")
        if self.stiffness.shape != (n - 1,):
            raise ValueError(f"{name}.stiffness must have shape ({n - 1},) (one per spring), got {self.stiffness.shape}.")
        if jnp.shape(self.gravity_torque) != ():
            raise ValueError(f"{name}.gravity_torque must be a scalar, got shape {jnp.shape(self.gravity_torque)}.")
        for field in ("inertias", "stiffness"):
            value = getattr(self, field)
            if not isinstance(value, jax.core.Tracer) and not bool(jnp.all(value > 0)):
                raise ValueError(f"{name}.{field} must be > 0 elementwise, got {value}.")
        if not isinstance(self.gravity_torque, jax.core.Tracer) and not float(self.gravity_torque) >= 0:
            raise ValueError(f"{name}.gravity_torque must be >= 0, got {float(self.gravity_torque)}.")

    def mass_matrix(self, q):
        r"""$\mathrm{diag}(I_1..I_n)$ (class (4.1): diagonal inertia)."""
        return jnp.diag(self.inertias).astype(jnp.result_type(q, self.inertias))

    def potential_energy(self, q):
        r"""$MgL(1-\cos q_1) + \sum_i \tfrac12K_i(q_i-q_{i+1})^2$."""
        return self.gravity_torque * (1.0 - jnp.cos(q[0])) + 0.5 * jnp.sum(self.stiffness * (q[:-1] - q[1:]) ** 2)

    def accelerations(self, q, qdot, u, d):
        r"""$\ddot q = M^{-1}(Su + d - G(q))$: $M$ is diagonal and $C = 0$ (cheaper than the generic solve)."""
        del qdot
        tau = d.at[-1].add(u[0])
        return (tau - jax.grad(self.potential_energy)(q)) / self.inertias

    def regressor(self, q, qdot, qddot):
        r"""Motor row $I_n\ddot q_n - K_{n-1}(q_{n-1}-q_n) = u + d_n$: $Y = [\ddot q_n,\ -(q_{n-1}-q_n)]$."""
        del qdot
        return jnp.reshape(jnp.stack([qddot[-1], -(q[-2] - q[-1])]), (1, 2))

    def parameters(self):
        r"""$\vartheta = [I_n, K_{n-1}]$."""
        return jnp.stack([self.inertias[-1], self.stiffness[-1]])

    def scaled(self, factor: Float[ArrayLike, ""]) -> "AbstractSeriesElasticChain":
        """Every parameter multiplied by `factor` (a nominal model true/1.4 is `scaled(1/1.4)`, spec §15 #4)."""
        f = check_greater_than("AbstractSeriesElasticChain.scaled", "factor", as_inexact(factor), 0.0, scale_message)
        return eqx.tree_at(
            lambda p: (p.inertias, p.stiffness, p.gravity_torque),
            self,
            (f * self.inertias, f * self.stiffness, f * self.gravity_torque),
        )

    # ------------------------------------------------------------------ Chapter 4 state ordering
    def to_strict_feedback_state(self, x: Float[Array, " 2n"]) -> Float[Array, " 2n"]:
        r"""$z = [q_1,\dot q_1,\dots,q_n,\dot q_n]$ from $x = [q;\dot q]$ (4.2)."""
        n = self.num_dof
        return jnp.stack([x[:n], x[n:]], axis=-1).reshape(x.shape[:-1] + (2 * n,))

    def from_strict_feedback_state(self, z: Float[Array, " 2n"]) -> Float[Array, " 2n"]:
        r"""$x = [q;\dot q]$ from $z$."""
        return jnp.concatenate([z[..., 0::2], z[..., 1::2]], axis=-1)


class FlexibleJoint(AbstractSeriesElasticChain):
    r"""The single-link flexible-joint robot (4.117): $q_1$ link (passive), $q_2$ motor (actuated).

    $$I\ddot q_1 + MgL\sin q_1 + K(q_1-q_2) = d_1,\qquad J\ddot q_2 - K(q_1-q_2) = u_2 + d_2.$$

    Defaults: the spec §15 #1–3 proposals ($I = J = 1$ kg m², $MgL = 9.81$ N m, $K = 15$ N m/rad); the thesis
    gives no values.
    """

    num_dof: ClassVar[int] = 2
    num_passive: ClassVar[int] = 1
    state_dim: ClassVar[int] = 4
    disturbance_dim: ClassVar[int] = 2

    inertias: Float[Array, " n"] = eqx.field(converter=_vector, default=(1.0, 1.0))
    stiffness: Float[Array, " n1"] = eqx.field(converter=_vector, default=(15.0,))
    gravity_torque: Float[Array, ""] = eqx.field(converter=as_float, default=9.81)


class DoubleFlexibleJoint(AbstractSeriesElasticChain):
    r"""A three-rotor chain (link, elastic intermediate stage, motor): the $n = 3$ member of the class (4.1).

    Used to test that the backstepping is generated for any $n$ (issue 6 acceptance); it is not a thesis plant.
    """

    num_dof: ClassVar[int] = 3
    num_passive: ClassVar[int] = 2
    state_dim: ClassVar[int] = 6
    disturbance_dim: ClassVar[int] = 3

    inertias: Float[Array, " n"] = eqx.field(converter=_vector, default=(1.0, 0.5, 1.0))
    stiffness: Float[Array, " n1"] = eqx.field(converter=_vector, default=(15.0, 15.0))
    gravity_torque: Float[Array, ""] = eqx.field(converter=as_float, default=9.81)
