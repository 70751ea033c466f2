r"""Concurrent learning over a `HistoryStack`: (2.41) of Chapter 2 and (3.39)–(3.40) of Chapter 3.

$$\dot{\hat\theta} = -\eta_a\,w - \eta_b\sum_{i=1}^m \Phi_i^T\hat\varepsilon_i,\qquad \hat\varepsilon_i = \Phi_i\hat\theta - y_i,$$

with an instantaneous (tracking-error) term $w$ supplied by the caller: $\Phi(x)\,\xi^TP_\gamma G$ in (2.41),
$\hat\Psi^TE^TP\zeta$ in (3.39). $\eta_a$, $\eta_b$ are diagonal gains (vectors, or scalars).
The residuals are always recomputed with the *current* estimate (spec Ch.3 §4.5).

The history term is stiff: $\eta_bH_s$, $H_s = \sum_i\Phi_i^T\Phi_i$, reaches $10^3$–$10^6$ when $\Phi$ carries torques
(Chapter 3's $U = \mathrm{diag}(u)$), so `semi_implicit_step` integrates it linearly-implicitly (spec Ch.3 §4.5):
$$\hat\theta_{k+1} = (I + h\,\eta_bH_s)^{-1}\big(\hat\theta_k + h(-\eta_a w + \eta_b b_s)\big),\qquad b_s = \sum_i\Phi_i^Ty_i,$$
exact for the linear part and unconditionally stable.

References:
    Chowdhary & Johnson, "Concurrent learning for convergence in adaptive control without persistency
    of excitation", IEEE CDC 2010.
"""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from .._linalg import solve_identity_plus_psd_product
from .._misc import as_float, as_inexact
from ._history_stack import HistoryStack


class ConcurrentLearning(eqx.Module):
    r"""The CL update law with diagonal gains.

    Attributes:
        eta_instant: $\eta_a$ ($\eta_1$ of (3.39)), shape `()` or `(p,)`, $\ge 0$.
        eta_history: $\eta_b$ ($\eta_2$ of (3.39)), shape `()` or `(p,)`, $\ge 0$.
    """

    eta_instant: Float[Array, " *p"] = eqx.field(converter=as_float)
    eta_history: Float[Array, " *p"] = eqx.field(converter=as_float)

    def __check_init__(self):
        for name in ("eta_instant", "eta_history"):
            value = getattr(self, name)
            if value.ndim > 1:
                raise ValueError(f"ConcurrentLearning.{name} must be a scalar or a vector (diagonal gain), got shape {value.shape}.")
            try:
                if not bool(jnp.all(value >= 0)):
                    raise ValueError(f"ConcurrentLearning.{name} must be >= 0, got {value}.")
            except Exception as err:  # traced: checked where concrete
                if isinstance(err, ValueError):
                    raise

    def history_term(self, stack: HistoryStack, estimate: Float[Array, " p"]) -> Float[Array, " p"]:
        r"""$\sum_i\Phi_i^T\hat\varepsilon_i$ with the current estimate."""
        return stack.history_term(estimate)

    def derivative(self, estimate: Float[ArrayLike, " p"], instantaneous: Float[ArrayLike, " p"], stack: HistoryStack) -> Float[Array, " p"]:
        r"""$\dot{\hat\theta} = -\eta_a w - \eta_b\sum_i\Phi_i^T\hat\varepsilon_i$ ((2.41), (3.39))."""
        estimate, instantaneous = as_inexact(estimate), as_inexact(instantaneous)
        return -self.eta_instant * instantaneous - self.eta_history * self.history_term(stack, estimate)

    def semi_implicit_step(self, estimate: Float[ArrayLike, " p"], instantaneous: Float[ArrayLike, " p"],
                           stack: HistoryStack, dt: Float[ArrayLike, ""]) -> Float[Array, " p"]:
        r"""One linearly-implicit step of length `dt` (module docstring)."""
        estimate, instantaneous = as_inexact(estimate), as_inexact(instantaneous)
        p = estimate.shape[0]
        eta_b = jnp.broadcast_to(self.eta_history, (p,))
        H, b = stack.normal_equations()
        lhs = jnp.eye(p, dtype=H.dtype) + dt * eta_b[:, None] * H
        rhs = estimate + dt * (-self.eta_instant * instantaneous + eta_b * b)
        return solve_identity_plus_psd_product(lhs, rhs)  # I + dt diag(eta_b) H, H = sum Phi_i^T Phi_i >= 0
