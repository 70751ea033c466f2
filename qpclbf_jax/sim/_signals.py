"""Reference trajectories and disturbances: pure functions of time.

Every signal is an `equinox.Module` whose parameters are traced leaves, so a sweep over push
magnitudes or noise seeds is a `jax.vmap` over the signal PyTree.
"""

import abc
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, PRNGKeyArray, PyTree

from .._misc import as_float


class AbstractReference(eqx.Module):
    """A desired output $y_d(t)$ with its first two time derivatives."""

    @abc.abstractmethod
    def value(self, t: Float[Array, ""]) -> Float[Array, " p"]:
        """$y_d(t)$."""

    def derivatives(self, t: Float[Array, ""], order: int = 2) -> tuple[Float[Array, " p"], ...]:
        r"""$(y_d, \dot y_d, \ldots, y_d^{(order)})$ at `t`, by nested forward-mode autodiff."""
        fns = [self.value]
        for _ in range(order):
            prev = fns[-1]
            fns.append(lambda s, prev=prev: jax.jvp(prev, (s,), (jnp.ones_like(s),))[1])
        return tuple(fn(t) for fn in fns)


class SinusoidReference(AbstractReference):
    r"""$y_d(t) = c + A\sin(\omega t + \varphi)$, with analytic derivatives.

    Attributes:
        amplitude: $A$ (per output component).
        angular_frequency: $\omega$ in rad/s.
        phase: $\varphi$ in rad.
        offset: $c$.
    """

    amplitude: Float[Array, " p"] = eqx.field(converter=lambda a: jnp.atleast_1d(as_float(a)), default=0.5)
    angular_frequency: Float[Array, " p"] = eqx.field(converter=lambda a: jnp.atleast_1d(as_float(a)), default=1.0)
    phase: Float[Array, " p"] = eqx.field(converter=lambda a: jnp.atleast_1d(as_float(a)), default=0.0)
    offset: Float[Array, " p"] = eqx.field(converter=lambda a: jnp.atleast_1d(as_float(a)), default=0.0)

    def value(self, t):
        """$y_d(t)$."""
        return self.offset + self.amplitude * jnp.sin(self.angular_frequency * t + self.phase)

    def derivatives(self, t, order: int = 2):
        """Analytic derivatives: cheaper than autodiff inside the per-sample controller."""
        w, arg = self.angular_frequency, self.angular_frequency * t + self.phase
        out = [self.value(t)]
        for k in range(1, order + 1):
            # d^k/dt^k sin(arg) = w^k sin(arg + k*pi/2)
            out.append(self.amplitude * w**k * jnp.sin(arg + k * jnp.pi / 2))
        return tuple(out)


class ConstantReference(AbstractReference):
    """A set point: $y_d(t) = c$."""

    setpoint: Float[Array, " p"] = eqx.field(converter=lambda a: jnp.atleast_1d(as_float(a)), default=0.0)

    def value(self, t):
        """$y_d(t) = c$."""
        return self.setpoint + 0.0 * t


class AbstractDisturbance(eqx.Module):
    r"""A disturbance $d(t)$ entering the plant, a pure function of time.

    In `simulate`, a deterministic disturbance is evaluated at the solver's stage times. A stochastic one
    (`held_per_sample = True`: a draw per period, `GaussianNoise`, `BrownianDisturbance`) is drawn once per
    control sample, at $t_k$, and held over the stages of $[t_k, t_{k+1})$: the last RK4 stage sits at
    $t_{k+1}$, where a draw read at the stage time would already be the next period's (spec silent, [P]).
    """

    # Whether `simulate` draws this disturbance once per control sample and holds it over the solver stages.
    held_per_sample: ClassVar[bool] = False

    @abc.abstractmethod
    def __call__(self, t: Float[Array, ""]) -> Float[Array, " d"]:
        """Value at time `t`."""

    def sample_held(self, t: Float[Array, ""]) -> PyTree:
        """The part held over the period that starts at the sample `t` (None: nothing is held)."""
        return self(t) if self.held_per_sample else None

    def at_stage(self, t: Float[Array, ""], held: PyTree) -> Float[Array, " d"]:
        """The value at a solver stage `t`, given `held` = `sample_held(t_k)` of the period's sample."""
        return held if self.held_per_sample else self(t)


class NoDisturbance(AbstractDisturbance):
    """$d(t) = 0$ in `dim` channels."""

    dim: int = eqx.field(static=True, default=1)

    def __call__(self, t):
        """Zero."""
        return jnp.zeros((self.dim,), dtype=jnp.result_type(t, float))


class RectangularPush(AbstractDisturbance):
    r"""A push: $d(t) = d_0$ on $[t_0, t_0 + \tau)$ and 0 otherwise (spec §8 #25).

    Attributes:
        magnitude: $d_0$ per channel.
        start: $t_0$ in s.
        duration: $\tau$ in s.
    """

    magnitude: Float[Array, " d"] = eqx.field(converter=lambda a: jnp.atleast_1d(as_float(a)))
    start: Float[Array, ""] = eqx.field(converter=as_float)
    duration: Float[Array, ""] = eqx.field(converter=as_float)

    def __call__(self, t):
        """Rectangular pulse."""
        on = (t >= self.start) & (t < self.start + self.duration)
        return jnp.where(on, self.magnitude, jnp.zeros_like(self.magnitude))


class SinusoidDisturbance(AbstractDisturbance):
    r"""$d(t) = c + A\sin(\omega t + \varphi)$, e.g. Chapter 4's $3 + 3\sin 8t$."""

    amplitude: Float[Array, " d"] = eqx.field(converter=lambda a: jnp.atleast_1d(as_float(a)))
    angular_frequency: Float[Array, " d"] = eqx.field(converter=lambda a: jnp.atleast_1d(as_float(a)))
    phase: Float[Array, " d"] = eqx.field(converter=lambda a: jnp.atleast_1d(as_float(a)), default=0.0)
    offset: Float[Array, " d"] = eqx.field(converter=lambda a: jnp.atleast_1d(as_float(a)), default=0.0)

    def __call__(self, t):
        """Sinusoid."""
        return self.offset + self.amplitude * jnp.sin(self.angular_frequency * t + self.phase)


class GaussianNoise(AbstractDisturbance):
    r"""Seeded white Gaussian noise, held over periods of length `period`.

    The value on $[k\,T, (k+1)T)$ is $\sigma\,\mathcal N(0, I)$ drawn from `fold_in(key, k)`, so it is a
    pure function of time: the same `t` always gives the same sample, inside RK stages too. Nothing is
    stored per period (a counter-based draw), so a run's memory does not grow with its horizon; as
    `simulate`'s `measurement_noise` it is drawn once per control sample and held over the period.

    Attributes:
        key: PRNG key (batch it to vmap over seeds).
        std: $\sigma$ per channel.
        period: hold period $T$ in s (usually the control period).
    """

    key: PRNGKeyArray
    std: Float[Array, " d"] = eqx.field(converter=lambda a: jnp.atleast_1d(as_float(a)))
    period: Float[Array, ""] = eqx.field(converter=as_float)
    held_per_sample: ClassVar[bool] = True  # as a plant disturbance: drawn at the sample, held over the stages

    def __call__(self, t):
        """Noise sample of the period that contains `t`."""
        # A small offset guards t = k*T evaluated as k*T - ulp (RK stages hit the boundary exactly).
        index = jnp.floor(t / self.period + 1e-9).astype(jnp.int32)
        sample = jax.random.normal(jax.random.fold_in(self.key, index), self.std.shape, dtype=self.std.dtype)
        return self.std * sample


class SumDisturbance(AbstractDisturbance):
    """The sum of several disturbances (same dimension)."""

    terms: tuple[AbstractDisturbance, ...]

    def __call__(self, t):
        """Sum of the terms."""
        total = self.terms[0](t)
        for term in self.terms[1:]:
            total = total + term(t)
        return total

    def sample_held(self, t):
        """Each term's held part (a deterministic term holds None)."""
        held = tuple(term.sample_held(t) for term in self.terms)
        return None if all(h is None for h in held) else held

    def at_stage(self, t, held):
        """Sum of the terms at a stage: held stochastic terms, deterministic ones at `t` (the order of `__call__`)."""
        held = (None,) * len(self.terms) if held is None else held
        total = self.terms[0].at_stage(t, held[0])
        for term, h in zip(self.terms[1:], held[1:]):
            total = total + term.at_stage(t, h)
        return total
