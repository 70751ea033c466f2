r"""Euler–Lagrange underactuated plants with a passive/active partition (Chapter 3, (3.1)–(3.12)).

$$M(q)\ddot q + C(q,\dot q)\dot q + \Phi(q,\dot q) = \tau + d,\qquad \tau = [0_l;\ u],\quad q = [q_u;\ q_a]$$

A concrete plant supplies only the inertia matrix $M(q)$, the potential energy $\mathcal V(q)$, an
optional non-conservative force (dissipation) and the linear parametrisation $Y(q,\dot q,\ddot q)\vartheta$
of its active rows. Everything else is derived here, by construction consistent with the Lagrangian:

- $C$ from the Christoffel symbols of $M$ (`jax.jacfwd`), so $\dot M - 2C$ is skew-symmetric (Property 2);
- $\Phi = \nabla\mathcal V - F_{nc}(q,\dot q)$ (gravity, springs, minus dissipation);
- the row-wise active-space form (3.5)–(3.6) $\ddot q_a = f(q,\dot q,\ddot q) + B(u + d_a)$ with
  $B = \mathrm{diag}(1/M_{aa,ii})$, and the augmented form (3.11)–(3.12) $\Psi = [Y,\ \mathrm{diag}(u)]$,
  $\Upsilon = [\vartheta;\ \Delta B]$, $\Delta B = B - B_0$.

The coordinates are ordered "lower actuated" (3.2): the first `num_passive` entries of $q$ are passive.
The state is $x = [q;\ \dot q]$ and the disturbance $d$ is a generalised force on all $n$ coordinates.

References:
    Spong, "Underactuated mechanical systems", 1998 (collocated partial feedback linearisation);
    Siciliano et al., *Robotics*, Springer 2009, §7.2 (Christoffel symbols, skew-symmetry).
"""

import abc
from typing import ClassVar

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._linalg import solve_spd
from ._base import AbstractPlant


class AbstractUnderactuatedPlant(AbstractPlant):
    r"""An underactuated Euler–Lagrange plant (3.1)–(3.2).

    Class variables (static): `num_dof` ($n$), `num_passive` ($l$); then `input_dim` $= n - l$,
    `state_dim` $= 2n$, `disturbance_dim` $= n$.
    """

    num_dof: ClassVar[int]
    num_passive: ClassVar[int]

    # ------------------------------------------------------------------ supplied by each plant
    @abc.abstractmethod
    def mass_matrix(self, q: Float[Array, " n"]) -> Float[Array, "n n"]:
        """Inertia matrix $M(q)$ (Property 1)."""

    @abc.abstractmethod
    def potential_energy(self, q: Float[Array, " n"]) -> Float[Array, ""]:
        r"""Potential energy $\mathcal V(q)$ (gravity and elastic)."""

    def nonconservative_force(self, q: Float[Array, " n"], qdot: Float[Array, " n"]) -> Float[Array, " n"]:
        r"""Generalised non-conservative force other than $\tau + d$ (dissipation); zero by default."""
        del qdot
        return jnp.zeros_like(q)

    @abc.abstractmethod
    def regressor(self, q: Float[Array, " n"], qdot: Float[Array, " n"], qddot: Float[Array, " n"]) -> Float[Array, "na r"]:
        r"""$Y(q,\dot q,\ddot q)$ of (3.8): $\bar f = Y\vartheta$."""

    @abc.abstractmethod
    def parameters(self) -> Float[Array, " r"]:
        r"""The physical parameter vector $\vartheta$ of (3.8) at this plant's values."""

    # ------------------------------------------------------------------ derived
    @property
    def num_active(self) -> int:
        """$n_a = n - l$."""
        return self.num_dof - self.num_passive

    def split(self, x: Float[Array, " 2n"]) -> tuple[Float[Array, " n"], Float[Array, " n"]]:
        r"""$(q, \dot q)$ from the state."""
        n = self.num_dof
        return x[:n], x[n:]

    def coriolis_matrix(self, q: Float[Array, " n"], qdot: Float[Array, " n"]) -> Float[Array, "n n"]:
        r"""Christoffel-symbol $C$: $C_{ij} = \tfrac12\sum_k(\partial_k M_{ij} + \partial_j M_{ik} - \partial_i M_{jk})\dot q_k$."""
        dM = jax.jacfwd(self.mass_matrix)(q)  # dM[i, j, k] = ∂M_ij/∂q_k
        gamma = 0.5 * (dM + jnp.swapaxes(dM, 1, 2) - jnp.transpose(dM, (2, 0, 1)))
        return jnp.einsum("ijk,k->ij", gamma, qdot)

    def mass_matrix_rate(self, q: Float[Array, " n"], qdot: Float[Array, " n"]) -> Float[Array, "n n"]:
        r"""$\dot M = \sum_k \partial_k M\,\dot q_k$."""
        return jax.jvp(self.mass_matrix, (q,), (qdot,))[1]

    def generalized_forces(self, q: Float[Array, " n"], qdot: Float[Array, " n"]) -> Float[Array, " n"]:
        r"""$\Phi(q,\dot q) = \nabla\mathcal V(q) - F_{nc}(q,\dot q)$ (3.1)."""
        return jax.grad(self.potential_energy)(q) - self.nonconservative_force(q, qdot)

    def input_matrix(self, dtype=float) -> Float[Array, "n na"]:
        r"""$S$ with $\tau = Su = [0; u]$ (3.2)."""
        return jnp.zeros((self.num_dof, self.num_active), dtype).at[self.num_passive :].set(jnp.eye(self.num_active, dtype=dtype))

    def accelerations(self, q, qdot, u, d) -> Float[Array, " n"]:
        r"""$\ddot q = M^{-1}(Su + d - C\dot q - \Phi)$."""
        tau = self.input_matrix(q.dtype) @ u + d
        rhs = tau - self.coriolis_matrix(q, qdot) @ qdot - self.generalized_forces(q, qdot)
        return solve_spd(self.mass_matrix(q), rhs)  # M is symmetric positive definite (Property 1)

    def vector_field(self, t, x, u, d):
        r"""$\dot x = [\dot q;\ \ddot q]$."""
        del t
        q, qdot = self.split(x)
        return jnp.concatenate([qdot, self.accelerations(q, qdot, u, d).astype(x.dtype)])

    def kinetic_energy(self, q, qdot) -> Float[Array, ""]:
        r"""$T = \tfrac12\dot q^TM\dot q$."""
        return 0.5 * qdot @ self.mass_matrix(q) @ qdot

    def energy(self, x: Float[Array, " 2n"]) -> Float[Array, ""]:
        r"""Total energy $T + \mathcal V$ (conserved with $\tau = 0$, $d = 0$, no dissipation)."""
        q, qdot = self.split(x)
        return self.kinetic_energy(q, qdot) + self.potential_energy(q)

    # ------------------------------------------------------------------ active-space form
    def control_map(self, q: Float[Array, " n"]) -> Float[Array, " na"]:
        r"""Diagonal of $B = \mathrm{diag}(1/M_{aa,ii})$ (3.6)."""
        l = self.num_passive
        return 1.0 / jnp.diagonal(self.mass_matrix(q))[l:]

    def active_drift(self, q, qdot, qddot) -> Float[Array, " na"]:
        r"""$f(q,\dot q,\ddot q)$ of (3.6): the active rows solved for $\ddot q_{a,i}$ (with $K_i$ removing only $\ddot q_{a,i}$)."""
        l = self.num_passive
        M = self.mass_matrix(q)
        Ma = M[l:]
        diag = jnp.diagonal(M)[l:]
        rows = Ma @ qddot - diag * qddot[l:] + (self.coriolis_matrix(q, qdot) @ qdot)[l:] + self.generalized_forces(q, qdot)[l:]
        return -rows / diag

    def augmented_regressor(self, q, qdot, qddot, u) -> Float[Array, "na p"]:
        r"""$\Psi = [Y(q,\dot q,\ddot q),\ \mathrm{diag}(u)]$ (3.12)."""
        return jnp.concatenate([self.regressor(q, qdot, qddot), jnp.diag(jnp.reshape(u, (self.num_active,)))], axis=1)

    def augmented_parameters(self, b0: Float[Array, " na"], q=None) -> Float[Array, " p"]:
        r"""$\Upsilon = [\vartheta;\ \Delta B]$ with $\Delta B = B(q) - B_0$ (3.11)–(3.12).

        Both plants of the chapter have a constant $M_{aa}$, so $q$ is only needed in general.
        """
        q = jnp.zeros((self.num_dof,)) if q is None else q
        return jnp.concatenate([self.parameters(), self.control_map(q) - b0])

    def loop_gain(self, q: Float[Array, " n"]) -> Float[Array, "na na"]:
        r"""$\mathcal L \approx M_{aa}S^{-1} - I$, $S = M_{aa} - M_{au}M_{uu}^{-1}M_{ua}$ (spec §4.1).

        The gain of the algebraic loop $u \to \hat{\ddot q}_u \to Y \to u$; large values make every
        controller that feeds back estimated passive accelerations chatter (spec §4.1, §10 item 23).
        """
        l = self.num_passive
        M = self.mass_matrix(q)
        Muu, Mua, Mau, Maa = M[:l, :l], M[:l, l:], M[l:, :l], M[l:, l:]
        S = Maa - Mau @ jnp.linalg.solve(Muu, Mua)
        return Maa @ jnp.linalg.inv(S) - jnp.eye(self.num_active, dtype=M.dtype)
