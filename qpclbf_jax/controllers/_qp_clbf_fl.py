r"""Chapter 4's baseline QP-CLBF/FL: a RES-CLF and exponential CBFs on Spong's feedback-linearising coordinates (spec §12).

For the class (4.1) with output $y = q_1$ the relative degree from $u_n$ is $2n$, and the linearising coordinates are
$y_k = L_f^{k-1}q_1$, $k = 1..2n$, with $\dot y_{2n} = a(z) + b(z)u_n$ (for the flexible joint these are $y_3 = -\frac{MgL}{I}\sin
q_1 -
\frac KI(q_1-q_2)$, $b = K/(IJ)$, spec §12). They are computed here by nested `jax.jvp` along the *nominal* field, so the
construction holds for any $n$; `tests/test_ch4.py` checks it against the closed form of spec §12.

Per sample, with $\epsilon_y = y - [z_1^d, \dots, z_1^{d(2n-1)}]$ and $\mu = a + bu - z_1^{d(2n)}$:

- RES-CLF row $L_FV + L_GV\mu \le -\frac{c_3}{\varepsilon}V + \delta$ ($V = \epsilon_y^TP_\varepsilon\epsilon_y$, the Chapter 2
construction for relative degree $2n$);
- exponential CBF rows $\ddot h_i + \alpha_{\dot h}\dot h_i + \alpha_hh_i \ge 0$ on $q_n$ with the nominal $\ddot q_n = f_{k,n} +
b_0u_n$ (hard);
- torque rows $|u_n| \le \bar u + \rho_c$;
- $\min \mu^2 + p_\delta\delta^2 + \sigma_c\rho_c^2$ on the shared QP core. No adaptation, no robust terms, no disturbance
estimate.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._misc import as_float
from .._validation import check_controller_sizes
from ..certificates import RESCLF
from ..qp import ActiveSetQP
from ..sim._signals import AbstractReference
from ._backstepping import StrictFeedbackModel, _status_int, three_variable_qp, to_z
from ._base import AbstractController, Diagnostics


def linearising_coordinates(model: StrictFeedbackModel, z) -> tuple[Float[Array, " m"], Float[Array, ""], Float[Array, ""]]:
    r"""$(y, a, b)$: $y_k = L_f^{k-1}q_1$ ($k = 1..2n$) and $\dot y_{2n} = a + bu_n$, along the nominal field (exact, by AD)."""
    m = 2 * model.num_dof
    fns = [lambda w: w[0]]
    for _ in range(1, m):
        prev = fns[-1]
        fns.append(lambda w, prev=prev: jax.jvp(prev, (w,), (model.nominal_field(w, jnp.zeros((), w.dtype)),))[1])
    y = jnp.stack([f(z) for f in fns])
    a = jax.jvp(fns[-1], (z,), (model.nominal_field(z, jnp.zeros((), z.dtype)),))[1]
    unit = jnp.zeros_like(z).at[-1].set(model.input_gain().astype(z.dtype))
    b = jax.jvp(fns[-1], (z,), (unit,))[1]
    return y, a, b


class QPCLBFFL(AbstractController):
    r"""QP-CLBF on feedback-linearising coordinates (spec §12), for any member of the class (4.1).

    Attributes:
        reference: $z_1^d(t)$.
        model: `StrictFeedbackModel` of the nominal plant.
        clf: `rapid_exponential_clf(I_{2n}, epsilon)` on the $2n$-chain.
        clf_slack_weight: $p_\delta$; torque_slack_weight: $\sigma_c$; u_max: $\bar u$.
        barrier_lower, barrier_upper, alpha_hdot, alpha_h: the box on $q_n$ and the CBF coefficients.
        enforce_barriers: add the CBF rows (static).
    """

    reference: AbstractReference
    model: StrictFeedbackModel
    clf: RESCLF
    clf_slack_weight: Float[Array, ""] = eqx.field(converter=as_float, default=1e4)
    torque_slack_weight: Float[Array, ""] = eqx.field(converter=as_float, default=1e4)
    u_max: Float[Array, ""] = eqx.field(converter=as_float, default=1000.0)
    barrier_lower: Float[Array, ""] = eqx.field(converter=as_float, default=-2 * np.pi / 5)
    barrier_upper: Float[Array, ""] = eqx.field(converter=as_float, default=2 * np.pi / 5)
    alpha_hdot: Float[Array, ""] = eqx.field(converter=as_float, default=20.0)
    alpha_h: Float[Array, ""] = eqx.field(converter=as_float, default=100.0)
    enforce_barriers: bool = eqx.field(static=True, default=True)
    # A factory, not an instance: an array built at import would start JAX's backend then (fixing its device count
    # and dtype before the user's `jax.config`/`XLA_FLAGS` settings).
    solver: ActiveSetQP = eqx.field(default_factory=lambda: ActiveSetQP(relax_weight=1e6))

    def __check_init__(self):
        if not isinstance(self.model, StrictFeedbackModel):
            raise ValueError(f"QPCLBFFL.model must be a StrictFeedbackModel, got {type(self.model).__name__}.")
        check_controller_sizes("QPCLBFFL", reference=self.reference, outputs=1)
        m = 2 * self.model.num_dof
        if self.clf.P.shape != (m, m):
            raise ValueError(
                f"QPCLBFFL.clf must be a RES-CLF on the {m}-chain (relative degree 2n), got P of shape {self.clf.P.shape}."
            )
        try:
            for name in ("clf_slack_weight", "torque_slack_weight", "u_max", "alpha_hdot", "alpha_h"):
                if not float(getattr(self, name)) > 0:
                    raise ValueError(f"QPCLBFFL.{name} must be > 0, got {float(getattr(self, name))}.")
            if not float(self.barrier_upper) > float(self.barrier_lower):
                raise ValueError(
                    f"QPCLBFFL.barrier_upper must be > barrier_lower = {float(self.barrier_lower)}, "
                    f"got {float(self.barrier_upper)}."
                )
        except TypeError:
            pass

    def init(self, t0, x0):
        """No internal state."""
        return (), ()

    def sample(self, t, x, continuous, discrete):
        """Spec §12 at one sample."""
        z = to_z(x)
        m = z.shape[0]
        y, a, b = linearising_coordinates(self.model, z)
        derivs = self.reference.derivatives(t, m)
        yd = jnp.stack([d[0] for d in derivs]).astype(z.dtype)
        eps = y - yd[:m]
        V = self.clf.value(eps)
        LFV, LGV = self.clf.lie_derivatives(eps)
        zero, one = jnp.zeros((), z.dtype), jnp.ones((), z.dtype)
        rows_A = [jnp.stack([-one, zero, LGV])]
        rows_b = [-LFV - self.clf.decay_rate * V]
        # u = (mu + yd^(2n) - a)/b; nominal qddot_n = f_kn + b0 u.
        offset = (yd[m] - a) / b
        b0 = self.model.input_gain().astype(z.dtype)
        fkn = self.model.known_functions(z)[-1]
        h = jnp.stack([z[-2] - self.barrier_lower, self.barrier_upper - z[-2]])
        if self.enforce_barriers:
            acc0 = fkn + b0 * offset  # qddot_n at mu = 0
            coef = b0 / b
            rows_A += [jnp.stack([zero, zero, coef]), jnp.stack([zero, zero, -coef])]
            rows_b += [
                -acc0 - self.alpha_hdot * z[-1] + self.alpha_h * h[1],
                acc0 + self.alpha_hdot * z[-1] + self.alpha_h * h[0],
            ]
        rows_A += [jnp.stack([zero, -one, 1.0 / b]), jnp.stack([zero, -one, -1.0 / b])]
        rows_b += [self.u_max - offset, self.u_max + offset]
        weights = jnp.stack([self.clf_slack_weight, self.torque_slack_weight, one])
        sol = three_variable_qp(weights, jnp.stack(rows_A), jnp.stack(rows_b), self.solver)
        mu = sol.z[2]
        u = mu / b + offset
        diag = Diagnostics(
            tracking_error=jnp.reshape(-eps[0], (1,)),
            tracking_error_rate=jnp.reshape(-eps[1], (1,)),
            lyapunov=V,
            v_opt=jnp.reshape(mu, (1,)),
            slack=jnp.maximum(sol.z[0], 0.0),
            qp_status=_status_int(sol.status),
            barrier=h,
            input_limit=jnp.reshape(self.u_max, (1,)).astype(z.dtype),
        )
        return jnp.reshape(u, (1,)), (), diag
