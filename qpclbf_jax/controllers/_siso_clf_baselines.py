"""Chapter 2 baselines (spec §6): non-adaptive QP-CLF and QP-CLBF with the nominal model."""

import equinox as eqx
import jax.numpy as jnp

from .._misc import as_float
from .._validation import check_controller_sizes
from ..certificates import RESCLF
from ..plants._base import AbstractSecondOrderPlant
from ..sim._signals import AbstractReference
from ._base import AbstractController
from ._siso_outer_layer import make_diagnostics, outer_layer, tracking_error_state, velocity_zcbf_interval


def _check_positive(owner, name, value, allow_zero=False):
    try:
        v = float(value)
    except (TypeError, ValueError):  # traced: checked by the caller's concrete values
        return
    if not (v >= 0 if allow_zero else v > 0):
        expected = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{owner}.{name} must be {expected}, got {v}.")


class QPCLF(AbstractController):
    r"""Baseline QP-CLF (spec §6): the QP (2.40) with the nominal model and no adaptation.

    $v_{ad} = f_{nom}(x)$ (the nominal model's drift, $\theta_{nom}^T\Phi(x)$ for the pendulum),
    $u^* = (\ddot y_d - v_{opt} - v_{ad})/b_0$ (2.6), and $v_{opt}$ solves (2.40) exactly.
    `robust_gain = 0` is the plain CLF constraint (2.33) (spec default); a positive value is the
    "robust baseline" that shares the proposed controller's $K_r$.

    Attributes:
        reference: Desired output $y_d(t)$.
        model: The nominal plant the controller believes in.
        clf: The rapidly exponentially stabilising CLF (2.27)–(2.33); its `gamma` is a traced leaf.
        robust_gain: $K_r \ge 0$ of (2.38).
        slack_weight: $l > 0$ of (2.40).
        u_max: Torque bound $u_{max} > 0$.
        b0: Nominal control coefficient $b_0 \ne 0$ (Assumption 1).
    """

    reference: AbstractReference
    model: AbstractSecondOrderPlant
    clf: RESCLF
    robust_gain: jnp.ndarray = eqx.field(converter=as_float)
    slack_weight: jnp.ndarray = eqx.field(converter=as_float)
    u_max: jnp.ndarray = eqx.field(converter=as_float)
    b0: jnp.ndarray = eqx.field(converter=as_float, default=1.0)

    def __check_init__(self):
        _check_positive(type(self).__name__, "robust_gain", self.robust_gain, allow_zero=True)
        _check_positive(type(self).__name__, "slack_weight", self.slack_weight)
        _check_positive(type(self).__name__, "u_max", self.u_max)
        try:
            if float(self.b0) == 0.0:
                raise ValueError(f"{type(self).__name__}.b0 must be nonzero (Assumption 1), got 0.")
        except TypeError:
            pass
        check_controller_sizes(type(self).__name__, reference=self.reference, outputs=1, clf=self.clf, clf_size=2,
                               clf_why="the RES-CLF of the error state [e, e_dot]")

    def init(self, t0, x0):
        """No internal state."""
        return (), ()

    def sample(self, t, x, continuous, discrete):
        """(2.6) with $v_{opt}$ from (2.40)."""
        xi, y_d_ddot = tracking_error_state(self.reference, t, x)
        v_ad = self.model.drift(x)
        u, v_opt, rho, status, V = outer_layer(
            self.clf, self.robust_gain, self.slack_weight, self.u_max, self.b0, xi, y_d_ddot, v_ad
        )
        diag = make_diagnostics(xi, V, v_opt, rho, status, jnp.zeros((0,), xi.dtype), self.u_max)
        return jnp.reshape(u, (1,)), discrete, diag


class QPCLBF(AbstractController):
    r"""Baseline QP-CLBF (spec §6): (2.63) with the nominal model, $\hat\varepsilon_e \equiv 0$.

    Adds the velocity ZCBF rows (2.59) for $v_{min} \le x_2 \le v_{max}$ with
    $\alpha_{41} = \alpha_{42} = \beta$ to the QP-CLF baseline. The baseline trusts its model, so the
    barrier rows use $\hat\varepsilon_e = 0$.

    Attributes:
        reference, model, clf, robust_gain, slack_weight, u_max, b0: as in `QPCLF`.
        barrier_gain: $\beta > 0$.
        v_min: Lower velocity bound (rad/s).
        v_max: Upper velocity bound (rad/s), $> v_{min}$.
    """

    reference: AbstractReference
    model: AbstractSecondOrderPlant
    clf: RESCLF
    robust_gain: jnp.ndarray = eqx.field(converter=as_float)
    slack_weight: jnp.ndarray = eqx.field(converter=as_float)
    u_max: jnp.ndarray = eqx.field(converter=as_float)
    barrier_gain: jnp.ndarray = eqx.field(converter=as_float)
    v_min: jnp.ndarray = eqx.field(converter=as_float, default=-1.0)
    v_max: jnp.ndarray = eqx.field(converter=as_float, default=1.0)
    b0: jnp.ndarray = eqx.field(converter=as_float, default=1.0)

    def __check_init__(self):
        name = type(self).__name__
        _check_positive(name, "robust_gain", self.robust_gain, allow_zero=True)
        _check_positive(name, "slack_weight", self.slack_weight)
        _check_positive(name, "u_max", self.u_max)
        _check_positive(name, "barrier_gain", self.barrier_gain)
        try:
            if not float(self.v_max) > float(self.v_min):
                raise ValueError(f"{name}: v_max must be > v_min, got v_min={float(self.v_min)}, v_max={float(self.v_max)}.")
        except TypeError:
            pass
        check_controller_sizes(name, reference=self.reference, outputs=1, clf=self.clf, clf_size=2,
                               clf_why="the RES-CLF of the error state [e, e_dot]")

    def init(self, t0, x0):
        """No internal state."""
        return (), ()

    def sample(self, t, x, continuous, discrete):
        r"""(2.6) with $v_{opt}$ from (2.63), $\hat\varepsilon_e = 0$."""
        xi, y_d_ddot = tracking_error_state(self.reference, t, x)
        v_ad = self.model.drift(x)
        lower, upper, h = velocity_zcbf_interval(
            x, y_d_ddot, jnp.zeros_like(y_d_ddot), self.v_min, self.v_max, self.barrier_gain, self.barrier_gain
        )
        u, v_opt, rho, status, V = outer_layer(
            self.clf, self.robust_gain, self.slack_weight, self.u_max, self.b0, xi, y_d_ddot, v_ad,
            zcbf_interval=(lower, upper),
        )
        diag = make_diagnostics(xi, V, v_opt, rho, status, h, self.u_max)
        return jnp.reshape(u, (1,)), discrete, diag
