r"""The projection-adapted robust gain of a CLF as a layer of the generic `QPController`.

The thesis adapts the gain of a robust CLF term with the projection operator (4.7): Chapter 3's IRCLF
(3.28), (3.34)–(3.36), $R = K_r\lVert\zeta^TPE\rVert$ with $\dot K_r = K_{r0}\mathrm{Proj}(K_r, \lVert\zeta^TPE\rVert)$, and
Chapter 4's TVRCLF (4.43), (4.45)–(4.46), the same law with a σ-modification. In both, the signal that drives
the gain is the factor that multiplies it in the robust term. On a generic CLF row
$\Psi_0 + L_gV\,u \le \rho$ with $R = K\,s\lVert L_gV\rVert$ (`TrackingCLF`, `Lyapunov`) the layer is therefore

$$\dot K = K_{r0}\big(\mathrm{Proj}(K,\ s\lVert L_gV\rVert) - \sigma K\big),$$

on any `ControlAffinePlant`, with the shared `laws.AdaptiveRobustGain` (its rate $K_{r0}$, $K(0)$, bound
$K_{max}$ and tolerance $\nu$: $\lvert K\rvert \le K_{max}\sqrt{1+\nu}$ for $\sigma = 0$, (3.36)). $s$ (`scale`) maps the
thesis's normalisation onto $L_gV$ on $u$: for the IRCLF on a chain whose last state is driven by $v$ with unit gain,
$L_gV = -L_EV = -2\zeta^TPE$, so $s = 1/2$ gives exactly (3.28) and (3.34).

`integration="sampled"` (default) is the thesis's implementation (Ch.3 spec §4.7 step 7): $K$ is a discrete
state, one forward-Euler step per sample with the sample's own interval, $K_k = K_{k-1} + (t_k - t_{k-1})\dot K(K_{k-1}, y_{k-1})$,
and $K_k$ is the gain of the QP at $t_k$. `"continuous"` integrates $\dot K$ with the plant (the law as written).
"""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from .._misc import as_float
from ..certificates import robust_term_norm
from ..laws._robust_gain import AdaptiveRobustGain
from ._qp_controller import AbstractLayer

INTEGRATIONS = ("sampled", "continuous")


class RobustGainState(eqx.Module):
    """Discrete state of a sampled `RobustGainAdaptation`.

    Attributes:
        gain: $K_k$, the gain of this sample's QP.
        update: $y_k = s\\lVert L_gV\\rVert$ at this sample (drives the next step).
        t: This sample's time.
        valid: Whether a sample was taken yet (no step before the first one).
    """

    gain: Float[Array, ""]
    update: Float[Array, ""]
    t: Float[Array, ""]
    valid: Bool[Array, ""]


class RobustGainAdaptation(AbstractLayer):
    r"""Adapt the robust gain $K$ of CLF number `clf_index` by projection (module docstring).

    The CLF's own `robust_gain` is replaced by $sK$ at every sample; its constructor value is ignored.

    Attributes:
        law: The projection law (`laws.AdaptiveRobustGain`: rate $K_{r0}$, $K(0)$, $K_{max}$, $\nu$).
        scale: $s > 0$: $R = K\,s\lVert L_gV\rVert$, and $s\lVert L_gV\rVert$ drives $K$.
        leakage: $\sigma \ge 0$ of the σ-modification (4.46) (0: the IRCLF law (3.34)).
        clf_index: Which CLF of the controller (static).
        integration: `"sampled"` or `"continuous"` (static).
    """

    law: AdaptiveRobustGain
    scale: Float[Array, ""] = eqx.field(converter=as_float, default=1.0)
    leakage: Float[Array, ""] = eqx.field(converter=as_float, default=0.0)
    clf_index: int = eqx.field(static=True, default=0)
    integration: str = eqx.field(static=True, default="sampled")

    def __check_init__(self):
        if not isinstance(self.law, AdaptiveRobustGain):
            raise ValueError(f"RobustGainAdaptation.law must be a laws.AdaptiveRobustGain, got {type(self.law).__name__}.")
        if self.integration not in INTEGRATIONS:
            raise ValueError(f"RobustGainAdaptation.integration must be one of {INTEGRATIONS}, got {self.integration!r}.")
        for name in ("scale", "leakage"):
            if jnp.shape(getattr(self, name)) != ():
                raise ValueError(f"RobustGainAdaptation.{name} must be a scalar, got shape {jnp.shape(getattr(self, name))}.")
        try:
            if not float(self.scale) > 0:
                raise ValueError(f"RobustGainAdaptation.scale must be > 0, got {float(self.scale)}.")
            if not float(self.leakage) >= 0:
                raise ValueError(f"RobustGainAdaptation.leakage must be >= 0, got {float(self.leakage)}.")
        except TypeError:  # traced (vmap/grad over the layer's gains): checked where concrete
            pass

    def check_against(self, controller):
        """The CLF `clf_index` exists and has a `robust_gain` to adapt."""
        c = len(controller.clfs)
        if not 0 <= self.clf_index < c:
            raise ValueError(f"RobustGainAdaptation.clf_index must index one of the controller's {c} CLFs, got {self.clf_index}.")
        if not hasattr(controller.clfs[self.clf_index], "robust_gain"):
            raise ValueError(f"RobustGainAdaptation.clf_index: CLF {self.clf_index} ({type(controller.clfs[self.clf_index]).__name__}) "
                             "has no robust_gain to adapt.")

    # -------------------------------------------------------------- the law on the generic row
    def gain_rate(self, gain, update):
        r"""$\dot K = K_{r0}(\mathrm{Proj}(K, y) - \sigma K)$, with the shared law's projection."""
        return self.law.derivative(gain, update) - self.law.rate * self.leakage * gain

    def update_signal(self, controller, model, t, x) -> Float[Array, ""]:
        r"""$y = s\lVert L_gV\rVert$ of the CLF's row with the (adapted) model (gradient-safe at $L_gV = 0$)."""
        _, LgV, _ = controller.clfs[self.clf_index].row(model, t, x)
        return robust_term_norm(LgV, self.scale.astype(x.dtype))

    # -------------------------------------------------------------- AbstractLayer
    def init(self, t0, x0, model):
        """$K(0)$: a discrete state (sampled) or a continuous one."""
        dtype = jnp.result_type(x0, float)
        gain0 = jnp.asarray(self.law.initial, dtype)
        if self.integration == "continuous":
            return gain0, ()
        zero = jnp.zeros((), dtype)
        return (), RobustGainState(gain=gain0, update=zero, t=jnp.asarray(t0, dtype), valid=jnp.asarray(False))

    def gain(self, continuous, discrete) -> Float[Array, ""]:
        """The current $K$."""
        return continuous if self.integration == "continuous" else discrete.gain

    def adapt_controller(self, controller, continuous, discrete):
        """The CLF's robust gain $sK$."""
        gain = self.gain(continuous, discrete)
        return eqx.tree_at(lambda c: c.clfs[self.clf_index].robust_gain, controller, self.scale.astype(gain.dtype) * gain)

    def before_solve(self, t, x, continuous, discrete, model, controller):
        """Sampled: the Euler step over the interval that just ended, $K_k = K_{k-1} + (t_k - t_{k-1})\\dot K$."""
        if self.integration == "continuous":
            return discrete, None
        s = discrete
        dt = (t - s.t).astype(s.gain.dtype)
        gain = jnp.where(s.valid, s.gain + dt * self.gain_rate(s.gain, s.update), s.gain)
        return RobustGainState(gain=gain, update=s.update, t=s.t, valid=s.valid), None

    def after_solve(self, t, x, u, continuous, discrete, scratch, model, controller):
        """Sampled: remember $y_k$ and $t_k$ for the next step."""
        if self.integration == "continuous":
            return discrete
        y = self.update_signal(controller, model, t, x).astype(discrete.gain.dtype)
        return RobustGainState(gain=discrete.gain, update=y, t=jnp.asarray(t, discrete.t.dtype), valid=jnp.asarray(True))

    def rate(self, t, x, u, continuous, discrete, model, controller):
        """Continuous: $\\dot K$ at the stage's state; sampled: nothing to integrate."""
        if self.integration == "continuous":
            return self.gain_rate(continuous, self.update_signal(controller, model, t, x).astype(continuous.dtype))
        return ()
