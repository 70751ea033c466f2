r"""Barrier and Lyapunov objects of the generic layer: values, Lie derivatives by `jax.jvp`, and QP rows.

A certificate reads the plant only through `model.f(x)` and `model.g(x)` (a
`qpclbf_jax.plants.ControlAffinePlant`, or anything with those two methods), so the same object
serves the true plant, the nominal model and an adapted model $\hat f = f_0 + Y\hat\theta$. Rows come
out in the form of the QP core:

- a barrier gives one row $a^Tu \le b$ (hard; built by `zcbf_row` / `exponential_cbf_row`);
- a Lyapunov function gives $(\Psi_0, \Psi_1)$ of $\Psi_0 + \Psi_1^Tu \le \rho$ (built by `rclf_row`).

High-order barriers (Xiao–Belta; the exponential CBF of Nguyen–Sreenath is the linear special case)
build the chain $\psi_0 = h$, $\psi_i = \dot\psi_{i-1} + \alpha_i(\psi_{i-1})$ by nested `jax.jvp` along
$f$, so no Jacobian or Hessian of $h$ is ever formed.
"""

import abc
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, PyTree

from .._misc import as_float, as_inexact
from ..sim._signals import AbstractReference
from ._cbf import _directional, ecbf_lie_derivatives, exponential_cbf_row, zcbf_row
from ._clf import AbstractCLF, rclf_row, robust_term_norm


def linear_class_k(s: Float[Array, ""], gain: Float[Array, ""]) -> Float[Array, ""]:
    r"""$\alpha(s) = k s$, the default extended class-K function."""
    return gain * s


def cubic_class_k(s: Float[Array, ""], gain: Float[Array, ""]) -> Float[Array, ""]:
    r"""$\alpha(s) = k s^3$: weak far from the boundary, a common alternative to the linear one."""
    return gain * s**3


class Barrier(eqx.Module):
    r"""A control barrier function $h(x) \ge 0$ of relative degree $r$, with its QP row.

    `form="high_order"` (default): $\psi_0 = h$, $\psi_i = L_f\psi_{i-1} + \alpha_i(\psi_{i-1})$
    ($i < r$), and the row

    $$L_f\psi_{r-1} + L_g\psi_{r-1}u + \alpha_r(\psi_{r-1}) \ge \mu + K_b\lVert L_g\psi_{r-1}\rVert$$

    (`zcbf_row` with the last class-K function). `form="exponential"`: the exponential CBF
    $h^{(r)} + k_1h^{(r-1)} + \dots + k_rh \ge \mu + K_b\lVert L_gL_f^{r-1}h\rVert$ (`exponential_cbf_row`);
    with linear $\alpha_i(s) = p_is$ both forms are the same row with $K$ = `ecbf_gains_from_poles(p)`.
    $\mu \ge 0$ (`margin`) and $K_b \ge 0$ (`robust_gain`) are robust tightenings (a robust CBF
    margin against a bounded model error entering through the input channel).

    The relative degree is the caller's claim ($L_gL_f^jh = 0$ for $j < r - 1$ is not verified).

    Attributes:
        h: $h(x, p)$, `(n,) -> ()`.
        gains: The class-K gains $[k_1, \dots, k_r]$ (traced; vmappable and differentiable).
        relative_degree: $r \ge 1$ (static).
        params: `p`, passed to `h` (traced).
        class_k: $\alpha(s, k)$ used at every level of the high-order chain (static; default linear).
        form: `"high_order"` or `"exponential"` (static).
        margin: $\mu \ge 0$.
        robust_gain: $K_b \ge 0$.

    References:
        W. Xiao, C. Belta, "Control barrier functions for systems with high relative degree", CDC 2019.
        Q. Nguyen, K. Sreenath, "Exponential control barrier functions for enforcing high
        relative-degree safety-critical constraints", ACC 2016.
    """

    h: Callable
    gains: Float[Array, " r"] = eqx.field(converter=lambda a: jnp.atleast_1d(as_float(a)))
    relative_degree: int = eqx.field(static=True, default=1)
    params: PyTree = None
    class_k: Callable = eqx.field(static=True, default=linear_class_k)
    form: str = eqx.field(static=True, default="high_order")
    margin: Float[Array, ""] = eqx.field(converter=as_float, default=0.0)
    robust_gain: Float[Array, ""] = eqx.field(converter=as_float, default=0.0)

    def __check_init__(self):
        r = self.relative_degree
        if not isinstance(r, int) or r < 1:
            raise ValueError(f"Barrier.relative_degree must be an int >= 1, got {r!r}.")
        if self.gains.shape != (r,):
            raise ValueError(f"Barrier.gains must have shape ({r},) (one class-K gain per derivative), got {self.gains.shape}.")
        if self.form not in ("high_order", "exponential"):
            raise ValueError(f"Barrier.form must be 'high_order' or 'exponential', got {self.form!r}.")
        if self.form == "exponential" and self.class_k is not linear_class_k:
            raise ValueError("Barrier.class_k must be linear for form='exponential' (the gains are polynomial coefficients).")

    def check_against(self, state_dim: int) -> None:
        """Raise `ValueError` unless `h` maps a state of length `state_dim` to a scalar (nothing computed)."""
        try:
            shape = eqx.filter_eval_shape(self.h, jnp.zeros((state_dim,)), self.params).shape
        except Exception as err:
            raise ValueError(f"Barrier.h failed on a dummy state of shape ({state_dim},): {err}") from err
        if shape != ():
            raise ValueError(f"Barrier.h must return a scalar, got shape {shape}.")

    def value(self, x: Float[Array, " n"]) -> Float[Array, ""]:
        """$h(x)$."""
        return jnp.asarray(self.h(x, self.params), x.dtype)

    def chain(self, model, x: Float[Array, " n"]) -> list[Callable]:
        r"""The functions $[\psi_0, \dots, \psi_{r-1}]$ of the high-order chain along `model.f`."""
        fns = [self.value]
        for i in range(self.relative_degree - 1):
            prev = fns[-1]
            gain = self.gains[i]
            fns.append(lambda y, prev=prev, gain=gain: jax.jvp(prev, (y,), (model.f(y),))[1] + self.class_k(prev(y), gain))
        return fns

    def lie_derivatives(self, model, x: Float[Array, " n"]) -> tuple[Float[Array, ""], Float[Array, ""], Float[Array, " m"]]:
        r"""$(\psi_{r-1}, L_f\psi_{r-1}, L_g\psi_{r-1})$ by nested `jax.jvp` (the last one a vmap over $g$'s columns)."""
        psi = self.chain(model, x)[-1]
        value, Lf = jax.jvp(psi, (x,), (model.f(x),))
        return value, Lf, _directional(psi, x, model.g(x))

    def row(self, model, x: Float[Array, " n"]) -> tuple[Float[Array, "1 m"], Float[Array, " 1"]]:
        """The barrier's row $a^Tu \\le b$ with the model's Lie derivatives."""
        x = as_inexact(x)
        if self.form == "exponential":
            h_derivs, Lg = ecbf_lie_derivatives(self.value, model.f, model.g, x, self.relative_degree)
            A, b = exponential_cbf_row(h_derivs, Lg, self.gains)
        else:
            psi, Lf, Lg = self.lie_derivatives(model, x)
            A, b = zcbf_row(psi, Lf, Lg, lambda s: self.class_k(s, self.gains[-1]))
        tighten = self.margin + robust_term_norm(A[0], self.robust_gain)
        return A, b - tighten.astype(b.dtype)


class AbstractLyapunov(eqx.Module):
    r"""A (possibly time-varying) CLF $V(t, x)$ with its row $\Psi_0 + \Psi_1^Tu \le \rho$."""

    @abc.abstractmethod
    def value(self, t: Float[Array, ""], x: Float[Array, " n"]) -> Float[Array, ""]:
        """$V(t, x)$."""

    @abc.abstractmethod
    def row(self, model, t: Float[Array, ""], x: Float[Array, " n"]) -> tuple[Float[Array, ""], Float[Array, " m"], Float[Array, ""]]:
        r"""`(psi0, psi1, V)`: $\Psi_0 = \partial_tV + L_fV + cV + R$, $\Psi_1 = L_gV$."""

    def tracking_errors(self, t, x) -> tuple[Float[Array, " 1"], Float[Array, " 1"]]:
        """`(e, de/dt)` for the diagnostics (zeros for a CLF that tracks nothing)."""
        zero = jnp.zeros((1,), x.dtype)
        return zero, zero

    def state_gradient(self, t, x) -> Float[Array, " n"]:
        r"""$\partial V/\partial x$ (for the adaptive-CLF update of the adaptive layers)."""
        return jax.grad(lambda y: self.value(t, y))(x)


class Lyapunov(AbstractLyapunov):
    r"""A user CLF $V(t, x, p)$ with decay rate $c$ and robust term $K_r\lVert L_gV\rVert$ (2.38).

    $\partial_tV + L_fV$ is one `jax.jvp` of $V$ along $(1, f(x))$; $L_gV$ a vmap of `jvp` over $g$'s columns.

    Attributes:
        V: $V(t, x, p)$, scalar.
        rate: $c > 0$ in $\dot V \le -cV + \rho$ (traced).
        params: `p` (traced).
        robust_gain: $K_r \ge 0$ (traced).
    """

    V: Callable
    rate: Float[Array, ""] = eqx.field(converter=as_float)
    params: PyTree = None
    robust_gain: Float[Array, ""] = eqx.field(converter=as_float, default=0.0)

    def value(self, t, x):
        """$V(t, x)$."""
        return jnp.asarray(self.V(t, x, self.params), x.dtype)

    def row(self, model, t, x):
        """$(\\Psi_0, \\Psi_1, V)$ by forward-mode AD, through `rclf_row`."""
        t = jnp.asarray(t, x.dtype)
        V, LFV = jax.jvp(self.value, (t, x), (jnp.ones_like(t), model.f(x)))
        LGV = _directional(lambda y: self.value(t, y), x, model.g(x))
        psi0, psi1 = rclf_row(LFV, LGV, V, self.rate, robust_term_norm(LGV, self.robust_gain))
        return psi0, psi1, V


class TrackingCLF(AbstractLyapunov):
    r"""A thesis CLF $V(\xi)$ on the tracking error of a chain of states, $V(t, x) = V(\xi(t, x))$.

    $\xi = \pm(X_d(t) - X)$ with $X = x_{[indices]}$ and $X_d = [y_d, \dot y_d, \dots, y_d^{(k-1)}]$ from the
    reference (`error_sign="reference_minus_state"` is Chapter 2's $e = y_d - y$ (2.9),
    `"state_minus_reference"` Chapter 5's). With the model's $\dot X = f_X(x) + g_X(x)u$,

    $$L_fV = \nabla V\cdot(\pm(\dot X_d - f_X)),\qquad L_gV = \nabla V\cdot(\mp g_X),$$

    both by `jax.jvp` of the CLF's own `value`, and the row is `rclf_row` with the CLF's decay rate
    and $R = K_r\lVert L_gV\rVert$. On the thesis's chain models this is the CLF row (2.36)–(2.38) /
    (5.17) written on $u$ instead of the virtual input $v$ ($L_gV = -b_0L_GV$ for Chapter 2).

    Attributes:
        clf: An `AbstractCLF` (`rapid_exponential_clf`, `quadratic_clf`): value and decay rate.
        reference: $y_d(t)$, with derivatives up to order `len(indices)`.
        indices: The states forming the chain $X$ (static; default the first `clf`-sized block).
        error_sign: `"reference_minus_state"` or `"state_minus_reference"` (static).
        robust_gain: $K_r \ge 0$ on $\lVert L_gV\rVert$ (traced).
    """

    clf: AbstractCLF
    reference: AbstractReference
    indices: tuple[int, ...] | None = eqx.field(static=True, default=None)
    error_sign: str = eqx.field(static=True, default="reference_minus_state")
    robust_gain: Float[Array, ""] = eqx.field(converter=as_float, default=0.0)

    def __check_init__(self):
        if self.error_sign not in ("reference_minus_state", "state_minus_reference"):
            raise ValueError(f"TrackingCLF.error_sign must be 'reference_minus_state' or 'state_minus_reference', got {self.error_sign!r}.")

    @property
    def order(self) -> int:
        """Length $k$ of the chain."""
        return len(self.indices) if self.indices is not None else self.clf.P.shape[0]

    def _chain(self, x):
        idx = tuple(range(self.order)) if self.indices is None else self.indices
        return jnp.asarray(idx)

    def error(self, t, x) -> tuple[Float[Array, " k"], Float[Array, " k"], Float[Array, " k"]]:
        r"""$(\xi, X_d, \dot X_d)$."""
        k = self.order
        derivs = self.reference.derivatives(t, k)
        X_d = jnp.stack([d[0] for d in derivs[:k]]).astype(x.dtype)
        X_d_dot = jnp.stack([d[0] for d in derivs[1:k + 1]]).astype(x.dtype)
        e = X_d - x[self._chain(x)]
        return (e if self.error_sign == "reference_minus_state" else -e), X_d, X_d_dot

    def value(self, t, x):
        """$V(\\xi(t, x))$."""
        return self.clf.value(self.error(t, x)[0])

    def row(self, model, t, x):
        """$(\\Psi_0, \\Psi_1, V)$ via the CLF's value and `rclf_row`."""
        xi, _, X_d_dot = self.error(t, x)
        idx = self._chain(x)
        sign = 1.0 if self.error_sign == "reference_minus_state" else -1.0
        xi_dot_drift = sign * (X_d_dot - model.f(x)[idx])
        V, LFV = jax.jvp(self.clf.value, (xi,), (xi_dot_drift,))
        LGV = _directional(self.clf.value, xi, -sign * model.g(x)[idx])
        psi0, psi1 = rclf_row(LFV, LGV, V, self.clf.decay_rate, robust_term_norm(LGV, self.robust_gain))
        return psi0, psi1, V

    def tracking_errors(self, t, x):
        """$e = y_d - y$ and $\\dot e$ (the library's sign for the metrics)."""
        _, X_d, _ = self.error(t, x)
        e = X_d - x[self._chain(x)]
        rate = e[1:2] if self.order >= 2 else jnp.zeros((1,), x.dtype)
        return e[:1], rate
