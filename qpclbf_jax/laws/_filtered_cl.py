r"""Filtering-based concurrent learning (FCL), (5.28)–(5.38).

Both sides of the isolated form $\Theta^TY = \phi(X)u$ (5.3) are filtered by $c_f/(s+c_f)$ with zero
initial state. The $x^{(n)}$ entry is integrated by parts (5.30), so no derivative of the state is
ever formed. Realised causally as ODE states (ch5 spec §5.1):

$$\dot{\bar\psi} = c_f(X_n - \bar\psi),\ \bar\psi(0) = X_n(0);\qquad
\dot\varphi_f = c_f(\varphi(X) - \varphi_f),\ \varphi_f(0) = 0;\qquad
\dot z = c_f(\phi(X)u - z),\ z(0) = 0,$$

$$Y_f = [c_f(X_n - \bar\psi);\ -\varphi_f],\qquad z = \Theta^TY_f\ \ (5.31)\ \text{exactly}.$$

The adaptation law (5.35)–(5.36) is

$$\dot{\hat\Theta} = -\Gamma\Big(\hat Y\,(\xi^TPG)\,\mathrm{sgn}(b) + \sum_i Y_{f,i}\,\delta_i\Big),
\qquad \delta_i = \hat\Theta^TY_{f,i} - z_i,$$

with $\delta_i$ recomputed from the stored pairs $(Y_{f,i}, z_i)$ with the *current* $\hat\Theta$ (spec
§12 #8). The pairs are recorded on the shared `HistoryStack` with the novelty test (5.37).
"""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from .._misc import as_float, as_inexact
from ._history_stack import HistoryStack


class FilterState(eqx.Module):
    r"""The filter states of (5.32)–(5.33): $\bar\psi$, $\varphi_f$ and $z$.

    Attributes:
        psi_bar: $\bar\psi$, the low-passed $x^{(n-1)}$.
        basis: $\varphi_f$, the low-passed basis, shape `(r,)`.
        z: The filtered input term $z$ (5.33).
    """

    psi_bar: Float[Array, ""]
    basis: Float[Array, " r"]
    z: Float[Array, ""]


class FilteredConcurrentLearning(eqx.Module):
    r"""The FCL law (5.35)–(5.37): filters, recording policy and $\dot{\hat\Theta}$.

    Attributes:
        gamma: Adaptation gain $\Gamma = \Gamma^T \succ 0$, shape `(p, p)` with $p = r + 1$ (the
            thesis's $\gamma$). A scalar or vector is read as $\gamma I$ / $\mathrm{diag}(\gamma)$.
        filter_constant: $c_f > 0$ of the filter $c_f/(s + c_f)$ (the thesis's $c$).
        threshold: $\varepsilon_p$ of the recording test (5.37).
        capacity: Stack size $m$ (static).
        norm_guard: Candidates with $\lVert Y_f\rVert$ below it are skipped ($Y_f(0) = 0$; spec §11 #8).
        sign_b: The known sign of $b$ (static, $\pm1$).
    """

    gamma: Float[Array, "p p"] = eqx.field(converter=as_float)
    filter_constant: Float[Array, ""] = eqx.field(converter=as_float, default=2.0)
    threshold: Float[Array, ""] = eqx.field(converter=as_float, default=0.05)
    capacity: int = eqx.field(static=True, default=10)
    norm_guard: Float[Array, ""] = eqx.field(converter=as_float, default=1e-6)
    sign_b: int = eqx.field(static=True, default=1)

    def __check_init__(self):
        if self.gamma.ndim != 2 or self.gamma.shape[0] != self.gamma.shape[1]:
            raise ValueError(f"FilteredConcurrentLearning.gamma must be a square matrix, got shape {self.gamma.shape}.")
        if self.sign_b not in (1, -1):
            raise ValueError(f"FilteredConcurrentLearning.sign_b must be +1 or -1, got {self.sign_b!r}.")
        if not isinstance(self.capacity, int) or self.capacity < 1:
            raise ValueError(f"FilteredConcurrentLearning.capacity must be an int >= 1, got {self.capacity!r}.")
        for name in ("filter_constant", "threshold", "norm_guard"):
            value = getattr(self, name)
            if jnp.shape(value) != ():
                raise ValueError(f"FilteredConcurrentLearning.{name} must be a scalar, got shape {jnp.shape(value)}.")
            try:
                ok = float(value) > 0 if name == "filter_constant" else float(value) >= 0
            except TypeError:
                continue
            if not ok:
                raise ValueError(f"FilteredConcurrentLearning.{name} must be {'> 0' if name == 'filter_constant' else '>= 0'}, got {float(value)}.")
        try:
            sym = jnp.allclose(self.gamma, self.gamma.T) and float(jnp.linalg.eigvalsh(self.gamma)[0]) > 0
        except TypeError:  # traced gain
            sym = True
        if not sym:
            raise ValueError("FilteredConcurrentLearning.gamma must be symmetric positive definite.")

    @property
    def num_parameters(self) -> int:
        r"""$p = r + 1$."""
        return self.gamma.shape[0]

    def init_filters(self, X0: Float[Array, " n"]) -> FilterState:
        r"""$\bar\psi(0) = x^{(n-1)}(0)$, $\varphi_f(0) = 0$, $z(0) = 0$ (so $Y_f(0) = 0$)."""
        X0 = as_inexact(X0)
        return FilterState(psi_bar=X0[-1], basis=jnp.zeros((self.num_parameters - 1,), X0.dtype), z=jnp.zeros((), X0.dtype))

    def filter_rate(self, X: Float[Array, " n"], basis: Float[Array, " r"], phi_u: Float[Array, ""], state: FilterState) -> FilterState:
        r"""Time derivative of the filter states (spec §5.1) for $X$, $\varphi(X)$ and $\phi(X)u$."""
        c = self.filter_constant
        return FilterState(psi_bar=c * (X[-1] - state.psi_bar), basis=c * (basis - state.basis), z=c * (phi_u - state.z))

    def filtered_regressor(self, X: Float[Array, " n"], state: FilterState) -> Float[Array, " p"]:
        r"""$Y_f = [c_f(X_n - \bar\psi);\ -\varphi_f]$ (5.32), realised causally."""
        return jnp.concatenate([(self.filter_constant * (X[-1] - state.psi_bar))[None], -state.basis])

    def empty_stack(self, dtype=float) -> HistoryStack:
        """An empty stack of `capacity` pairs $(Y_{f,i}^T, z_i)$, regressor shape `(1, p)`."""
        return HistoryStack.empty(self.capacity, (1, self.num_parameters), dtype)

    def record(self, stack: HistoryStack, Y_f: Float[Array, " p"], z: Float[Array, ""],
               enabled: Bool[Array, ""] = True) -> tuple[HistoryStack, Bool[Array, ""]]:
        r"""Offer $(Y_f, z)$ to the stack: guard $\lVert Y_f\rVert \ge$ `norm_guard`, novelty test (5.37), $\sigma_{min}$ replacement."""
        ok = jnp.asarray(enabled) & (jnp.linalg.norm(Y_f) >= self.norm_guard)
        return stack.record(Y_f[None, :], z[None], self.threshold, ok)

    def prediction_errors(self, stack: HistoryStack, theta_hat: Float[Array, " p"]) -> Float[Array, " m"]:
        r"""$\delta_i = \hat\Theta^TY_{f,i} - z_i$ (5.36), with the current $\hat\Theta$ (0 in empty slots)."""
        return stack.residuals(theta_hat)[:, 0]

    def rate(self, theta_hat: Float[Array, " p"], Y_hat: Float[Array, " p"], xi_PG: Float[Array, ""],
             stack: HistoryStack) -> Float[Array, " p"]:
        r"""$\dot{\hat\Theta}$ of (5.35): the TEB term $\hat Y\xi^TPG\,\mathrm{sgn}\,b$ plus the PEB term $\sum_iY_{f,i}\delta_i$."""
        peb = stack.history_term(theta_hat)  # Σ_i Y_f,i δ_i = H Θ̂ - b with the current Θ̂ (the stack is held)
        return -self.gamma @ (Y_hat * xi_PG * self.sign_b + peb)


def adaptation_gain(gamma, num_parameters: int) -> Float[Array, "p p"]:
    r"""$\Gamma$ from a scalar ($\gamma I$), a vector ($\mathrm{diag}$) or a matrix."""
    g = as_float(gamma)
    if g.ndim == 0:
        return g * jnp.eye(num_parameters, dtype=g.dtype)
    if g.ndim == 1:
        if g.shape[0] != num_parameters:
            raise ValueError(f"adaptation gain: expected {num_parameters} diagonal entries, got {g.shape[0]}.")
        return jnp.diag(g)
    if g.shape != (num_parameters, num_parameters):
        raise ValueError(f"adaptation gain: expected shape ({num_parameters}, {num_parameters}), got {g.shape}.")
    return g
