r"""Chapter 5 plants in isolated form (5.1)–(5.4), and the mass-damper (5.52)–(5.53).

The class of Chapter 5 is the SISO chain $x^{(n)} = a^T\varphi(X) + b\,\phi(X)\,u$ (5.1)–(5.2) with
$X = [x, \dot x, \dots, x^{(n-1)}]$, known basis $\varphi(X) \in \mathbb R^r$ and known gain function
$\phi(X) \ne 0$. Its isolated form (5.3)–(5.4) is $\Theta^TY = \phi(X)u$ with
$\Theta = \tfrac1b[1;\ a]$ and $Y = [x^{(n)};\ -\varphi(X)]$. In both examples $\Theta$ is the vector of
physical parameters (ch5 spec §1), so the plants store $\Theta$'s entries as their fields.
"""

import abc
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._linalg import dot
from .._misc import as_float
from ._base import AbstractPlant


class AbstractIsolatedPlant(AbstractPlant):
    r"""A SISO plant $x^{(n)} = a^T\varphi(X) + b\,\phi(X)\,u + d$ of Chapter 5's class (5.1)–(5.2).

    Subclasses give the order $n$ (`order`), the basis $\varphi$ (`regressor`), the gain function
    $\phi$ (`gain_function`) and the true $\Theta = \tfrac1b[1; a]$ (`theta`). The disturbance `d`
    (dimension 1) enters the highest derivative.
    """

    order: ClassVar[int]
    input_dim: ClassVar[int] = 1
    disturbance_dim: ClassVar[int] = 1
    # `lost`: the position is more than 2 off the reference (twice the Ch.5 reference amplitude 1), or a
    # position barrier is breached by more than 0.1.
    lost_bound: ClassVar[float] = 2.0
    lost_barrier_tolerance: ClassVar[float] = 0.1

    @abc.abstractmethod
    def regressor(self, X: Float[Array, " n"]) -> Float[Array, " r"]:
        r"""The known basis $\varphi(X)$ of (5.2), with the thesis's sign ($f = a^T\varphi$)."""

    @abc.abstractmethod
    def gain_function(self, X: Float[Array, " n"]) -> Float[Array, ""]:
        r"""The known, nonzero $\phi(X)$ of (5.2)."""

    @property
    @abc.abstractmethod
    def theta(self) -> Float[Array, " p"]:
        r"""$\Theta = \tfrac1b[1;\ a] \in \mathbb R^{r+1}$ (5.4)."""

    @property
    def a(self) -> Float[Array, " r"]:
        r"""$a = \Theta_{2:}/\Theta_1$."""
        return self.theta[1:] / self.theta[0]

    @property
    def b(self) -> Float[Array, ""]:
        r"""$b = 1/\Theta_1$."""
        return 1.0 / self.theta[0]

    def highest_derivative(self, X, u, d):
        r"""$x^{(n)} = a^T\varphi(X) + b\phi(X)u + d$."""
        return dot(self.a, self.regressor(X)) + self.b * self.gain_function(X) * u[0] + d[0]

    def vector_field(self, t, x, u, d):
        r"""$\dot X = [X_2, \dots, X_n,\ x^{(n)}]$."""
        del t
        top = self.highest_derivative(x, u, d).astype(x.dtype)
        return jnp.concatenate([x[1:], top[None]])


def _check_scalar_fields(owner, plant, names):
    for name in names:
        value = getattr(plant, name)
        if jnp.shape(value) != ():
            raise ValueError(f"{owner}.{name} must be a scalar, got shape {jnp.shape(value)}.")
        try:
            ok = float(value) > 0
        except TypeError:  # traced: checked where concrete
            continue
        if not ok:
            raise ValueError(f"{owner}.{name} must be > 0, got {float(value)}.")


class MassDamper(AbstractIsolatedPlant):
    r"""Mass-damper (5.52)–(5.53): $m\dot v = u - f_0 - f_1v - f_2v^2$ (Table 5.1 defaults).

    $n = 1$, $X = [v]$ (m/s), $\varphi(v) = -[1, v, v^2]$, $\phi = 1$, $a = [f_0, f_1, f_2]/m$,
    $b = 1/m$, so $\Theta = [m, f_0, f_1, f_2]$.

    Attributes:
        mass: $m$ (kg).
        f0: Coulomb-like friction $f_0$ (N).
        f1: Viscous friction $f_1$ (N s/m).
        f2: Quadratic friction $f_2$ (N s²/m²).
    """

    state_dim: ClassVar[int] = 1
    order: ClassVar[int] = 1

    mass: Float[Array, ""] = eqx.field(converter=as_float, default=7.0)
    f0: Float[Array, ""] = eqx.field(converter=as_float, default=0.1)
    f1: Float[Array, ""] = eqx.field(converter=as_float, default=5.0)
    f2: Float[Array, ""] = eqx.field(converter=as_float, default=0.25)

    def __check_init__(self):
        _check_scalar_fields("MassDamper", self, ("mass", "f0", "f1", "f2"))

    def regressor(self, X):
        r"""$\varphi(v) = -[1, v, v^2]$ (5.53)."""
        v = X[0]
        return -jnp.stack([jnp.ones_like(v), v, v * v])

    def gain_function(self, X):
        r"""$\phi = 1$."""
        return jnp.ones_like(X[0])

    @property
    def theta(self):
        r"""$\Theta = [m, f_0, f_1, f_2]$."""
        return jnp.stack([self.mass, self.f0, self.f1, self.f2])
