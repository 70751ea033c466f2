r"""Chapter 5: the exponential adaptive QP-CLBF (5.39) with filtering-based concurrent learning.

Per sample (ch5 spec §8), with $\xi = X - X_d$ (Chapter 5's sign, $e = x - x_d$):

1. CLF row (5.17)–(5.18): $\Phi_0 = L_FV + \eta V$, $\Phi_1 = L_GV$ with the CARE CLF $V = \xi^TP\xi$ (5.14).
2. Control-bound rows of (5.39): $u = \hat\Theta^TY^d + \kappa v_{opt}$, $\kappa = \hat\Theta_1/\phi(X)$,
   $\lvert u\rvert \le \bar u$ (hard).
3. Exponential ZCBF rows (5.25)–(5.26) for $\underline x \le X_1 \le \bar x$ (relative degree $n$ with
   respect to $v_{opt}$), built with `jax.jvp` on the companion form (5.22)–(5.24), when enforced.
4. $v_{opt} = \mathrm{clip}(v_{CLF}, I)$: the exact minimiser of (5.39) when it is feasible and the
   $l\to\infty$ limit of the CLF-slack relaxation when it is not (spec §6, §11 #13; the thesis's QP has
   no slack and is infeasible in Cases 2 and 4). A finite `slack_weight` uses the closed-form
   slack QP of the QP core instead. Status `relaxed` whenever the CLF row is violated.
5. $u = \hat\Theta^T\hat Y/\phi(X)$ with $\hat Y = [x_d^{(n)} + v_{opt};\ -\varphi(X)]$ (5.5)–(5.8).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._misc import as_float, as_inexact
from .._validation import check_controller_sizes
from ..certificates import (
    QuadraticCLF,
    control_bound_rows,
    ecbf_lie_derivatives,
    exponential_cbf_row,
    pwmnc,
    robust_input_disturbance_rows,
)
from ..laws._filtered_cl import FilteredConcurrentLearning, FilterState
from ..laws._history_stack import HistoryStack
from ..plants._mass_damper import AbstractIsolatedPlant
from ..qp import QPStatus, intersect_intervals, solve_scalar_slack_qp
from ..sim._signals import AbstractDisturbance, AbstractReference
from ._base import AbstractController, Diagnostics

_RELAX_TOL = 1e-10


class FCLState(eqx.Module):
    r"""Continuous states of the FCL controller: $\hat\Theta$ and the filters of (5.32)–(5.33)."""

    theta_hat: Float[Array, " p"]
    filters: FilterState


def error_state(reference: AbstractReference, t, X, order: int):
    r"""$\xi = X - X_d$ and $x_d^{(n)}$ (Chapter 5's sign, spec §0)."""
    derivs = reference.derivatives(t, order)
    X_d = jnp.stack([d[0] for d in derivs[:order]]).astype(X.dtype)
    return X - X_d, derivs[order][0].astype(X.dtype)


def _rows_to_interval(A, b):
    # Rows a_i v <= b_i on a scalar v -> [lo, up]; a_i = 0 rows hold iff b_i >= 0 (else `bad`).
    a = A[:, 0]
    pos, neg = a > 0, a < 0
    safe = jnp.where(pos | neg, a, jnp.ones_like(a))
    up = jnp.min(jnp.where(pos, b / safe, jnp.inf))
    lo = jnp.max(jnp.where(neg, b / safe, -jnp.inf))
    bad = jnp.any(~(pos | neg) & (b < 0))
    return lo, up, bad


def box_barriers(X, lower, upper):
    r"""$h_1 = \bar x - X_1$, $h_2 = X_1 - \underline x$ ((5.54), (5.57))."""
    return jnp.stack([upper - X[0], X[0] - lower])


def virtual_input(clf, theta_hat, X, xi, x_d_n, basis, gain, u_max, slack_weight,
                  barrier_lower, barrier_upper, barrier_gains, enforce_barriers: bool, disturbance_bound=None):
    r"""Solve (5.39) for $v_{opt}$ (closed form, spec §6). Returns `(v, rho, status, V, h)`.

    `disturbance_bound` $\bar\beta \ge \lvert b\rvert\lVert\tilde\Theta\rVert$ (None: the thesis's rows) tightens the eZCBF rows
    against $D(\tilde\Theta) = b\tilde\Theta^T\hat Y$ (`robust_input_disturbance_rows`), so (5.27)'s offset is covered;
    where $\bar\beta = \infty$ (no bound yet) or the tightened rows admit no $v$, the thesis's rows are kept.
    """
    n = X.shape[0]
    V = clf.value(xi)
    psi0, psi1 = clf.rclf_row(xi)
    # Control-bound rows: u = u0 + kappa v, |u| <= u_max (hard).
    kappa = theta_hat[0] / gain
    u0 = (theta_hat[0] * x_d_n - jnp.dot(theta_hat[1:], basis)) / gain
    A_cb, b_cb = control_bound_rows(u_max, input_map=jnp.reshape(kappa, (1, 1)), input_offset=jnp.reshape(u0, (1,)))
    cb_lo, cb_up, cb_bad = _rows_to_interval(A_cb, b_cb)
    h = box_barriers(X, barrier_lower, barrier_upper)
    if enforce_barriers:
        def f_b(Y):  # companion form (5.22)-(5.24) at fixed t
            return jnp.concatenate([Y[1:], jnp.broadcast_to(x_d_n, (1,)).astype(Y.dtype)])

        def g_b(Y):
            return jnp.zeros_like(Y).at[-1].set(1.0)

        h_derivs, Lg = ecbf_lie_derivatives(lambda Y: box_barriers(Y, barrier_lower, barrier_upper), f_b, g_b, X, n)
        A_h, b_h = exponential_cbf_row(h_derivs, Lg, barrier_gains)
        cbf_lo, cbf_up, cbf_bad = _rows_to_interval(A_h, b_h)
        if disturbance_bound is not None:  # |D| <= β̄ (|x_d^(n) + v| + ‖φ(X)‖) >= |b Θ̃ᵀŶ|
            beta = jnp.where(jnp.isfinite(disturbance_bound), disturbance_bound, 0.0)
            A_r, b_r = robust_input_disturbance_rows(A_h, b_h, beta, beta * jnp.linalg.norm(basis), x_d_n)
            r_lo, r_up, r_bad = _rows_to_interval(A_r, b_r)
            # Where no bound is known yet (β̄ = inf) or the tightened rows admit no v, the thesis's rows are used.
            use = jnp.isfinite(disturbance_bound) & ~r_bad & (r_lo <= r_up)
            cbf_lo, cbf_up, cbf_bad = jnp.where(use, r_lo, cbf_lo), jnp.where(use, r_up, cbf_up), jnp.where(use, r_bad, cbf_bad)
    else:
        cbf_lo, cbf_up, cbf_bad = jnp.asarray(-jnp.inf, X.dtype), jnp.asarray(jnp.inf, X.dtype), jnp.asarray(False)
    # Control bounds win when the barrier interval misses them (spec §11 #14).
    lo, up, empty = intersect_intervals(cb_lo, cb_up, cbf_lo, cbf_up)
    l_inf = jnp.isinf(slack_weight)
    v_limit = jnp.clip(pwmnc(psi0, psi1), lo, up)  # l -> infinity: nearest point of I to the CLF half-line
    finite = solve_scalar_slack_qp(psi0, psi1, jnp.where(l_inf, 1.0, slack_weight), cbf_lo, cbf_up,
                                   hard_lower=cb_lo, hard_upper=cb_up)
    v = jnp.where(l_inf, v_limit, finite.z[0])
    rho = jnp.maximum(psi0 + psi1 * v, 0.0)
    relaxed = empty | cb_bad | cbf_bad | (rho > _RELAX_TOL * (1.0 + jnp.abs(psi0)))
    status = QPStatus.where(relaxed, QPStatus.relaxed, QPStatus.solved)
    return v, rho, status, V, h


def _status_int(status):
    return getattr(status, "_value", status)


def _check_gain_scalar(owner, name, value, positive=True, allow_inf=False):
    if jnp.shape(value) != ():
        raise ValueError(f"{owner}.{name} must be a scalar, got shape {jnp.shape(value)}.")
    try:
        v = float(value)
    except TypeError:
        return
    if not (v > 0 if positive else v >= 0) or (v == float("inf") and not allow_inf):
        raise ValueError(f"{owner}.{name} must be {'> 0' if positive else '>= 0'}{' (inf allowed)' if allow_inf else ' and finite'}, got {v}.")


class _IsolatedOuterLayer(eqx.Module):
    """Shared outer layer (CLF, TEB term, barrier rows, QP) of the two isolated-plant CLBF controllers (a helper, not a controller)."""

    reference: AbstractReference
    model: AbstractIsolatedPlant
    clf: QuadraticCLF
    u_max: Float[Array, ""]
    slack_weight: Float[Array, ""]
    barrier_lower: Float[Array, ""]
    barrier_upper: Float[Array, ""]
    barrier_gains: Float[Array, " n"]
    enforce_barriers: bool = eqx.field(static=True)

    def solve(self, theta_hat, X, t, disturbance_bound=None):
        """Steps 1–5 of spec §8: `(u, v, rho, status, V, h, xi, x_d_n, basis, gain)` (see `virtual_input`)."""
        xi, x_d_n = error_state(self.reference, t, X, self.model.order)
        basis, gain = self.model.regressor(X), self.model.gain_function(X)
        v, rho, status, V, h = virtual_input(self.clf, theta_hat, X, xi, x_d_n, basis, gain, self.u_max,
                                             self.slack_weight, self.barrier_lower, self.barrier_upper,
                                             self.barrier_gains, self.enforce_barriers, disturbance_bound)
        u = (theta_hat[0] * (x_d_n + v) - jnp.dot(theta_hat[1:], basis)) / gain
        return u, v, rho, status, V, h, xi, x_d_n, basis, gain

    def diagnostics(self, xi, V, v, rho, status, h):
        r"""Diagnostics with the library's sign convention $e = y_d - y$ (so `tracking_error` $= -\xi_1$)."""
        n = xi.shape[0]
        rate = -xi[1:2] if n >= 2 else jnp.zeros((1,), xi.dtype)  # n = 1: de/dt is not measured
        return Diagnostics(
            tracking_error=-xi[:1], tracking_error_rate=rate, lyapunov=V, v_opt=jnp.reshape(v, (1,)),
            slack=rho, qp_status=jnp.asarray(_status_int(status), jnp.int32),
            barrier=h if self.enforce_barriers else jnp.zeros((0,), xi.dtype),
            input_limit=jnp.reshape(self.u_max, (1,)).astype(xi.dtype),
        )

    def teb_terms(self, theta_hat, X, u, t):
        r"""$\hat Y(t)$ and $\xi^TPG$ inside a step.

        $\hat Y = [\hat x^{(n)}; -\varphi(X)]$ with the commanded $\hat x^{(n)}$ implied by the held $u$ and
        the current $\hat\Theta$, $\hat\Theta^T\hat Y = \phi(X)u$; it equals $x_d^{(n)} + v_{opt}$ at each sample
        (spec §8 step 6 [P]: makes the TEB cancellation of (5.46) exact inside the step too).
        """
        xi, _ = error_state(self.reference, t, X, self.model.order)
        basis, gain = self.model.regressor(X), self.model.gain_function(X)
        phi_u = gain * u[0]
        t1 = theta_hat[0]
        t1 = jnp.where(jnp.abs(t1) < 1e-12, jnp.where(t1 < 0, -1e-12, 1e-12), t1)
        x_hat_n = (phi_u + jnp.dot(theta_hat[1:], basis)) / t1
        Y_hat = jnp.concatenate([x_hat_n[None], -basis])
        xi_PG = (self.clf.P @ xi) @ self.clf.G
        return Y_hat, xi_PG, basis, phi_u


def _check_outer(owner, model, clf, u_max, slack_weight, barrier_lower, barrier_upper, barrier_gains, theta0, p):
    if not isinstance(model, AbstractIsolatedPlant):
        raise ValueError(f"{owner}.model must be an AbstractIsolatedPlant (Chapter 5 class), got {type(model).__name__}.")
    n = model.order
    if clf.P.shape != (n, n):
        raise ValueError(f"{owner}.clf must be an n x n CLF for the model's order n = {n}, got P of shape {clf.P.shape}.")
    _check_gain_scalar(owner, "u_max", u_max)
    _check_gain_scalar(owner, "slack_weight", slack_weight, allow_inf=True)
    if barrier_gains.shape != (n,):
        raise ValueError(f"{owner}.barrier_gains must have shape ({n},) (relative degree n), got {barrier_gains.shape}.")
    try:
        if not float(barrier_upper) > float(barrier_lower):
            raise ValueError(f"{owner}.barrier_upper must be > barrier_lower, got {float(barrier_lower)}, {float(barrier_upper)}.")
        if not bool(jnp.all(barrier_gains > 0)):
            raise ValueError(f"{owner}.barrier_gains must be > 0, got {barrier_gains}.")
    except TypeError:
        pass
    if theta0.shape != (p,):
        raise ValueError(f"{owner}.theta0 must have shape ({p},) = (r + 1,), got {theta0.shape}.")


class ParameterErrorBound(eqx.Module):
    r"""A bound $\bar\beta(t) \ge \lvert b\rvert\lVert\tilde\Theta(t)\rVert$ for the robust eZCBF rows (beyond the thesis).

    Two sources, the smaller one is used (`inf` where neither is available):

    - the FCL stack itself (`use_stack`): its pairs satisfy $z_i = \Theta^TY_{f,i}$ exactly (5.31), so
      $\delta_i = \hat\Theta^TY_{f,i} - z_i = \tilde\Theta^TY_{f,i}$ and $e := \lVert\delta\rVert/\sigma_{min}(Z) \ge \lVert\tilde\Theta\rVert$
      once $\sigma_{min}(Z) >$ `sigma_guard`; and since $\Theta_1 = 1/b$, $\lvert b\rvert \le 1/(\lvert\hat\Theta_1\rvert - e)$
      when $\lvert\hat\Theta_1\rvert > e$. Noise-free measurements (sensor noise breaks the identity).
    - an optional known prior box $\Theta \in [\underline\Theta, \overline\Theta]$ ($\Theta_1$'s range excluding 0):
      $\lVert\tilde\Theta\rVert \le \lVert\max(\lvert\hat\Theta - \underline\Theta\rvert, \lvert\overline\Theta - \hat\Theta\rvert)\rVert$,
      $\lvert b\rvert \le 1/\min(\lvert\underline\Theta_1\rvert, \lvert\overline\Theta_1\rvert)$.

    Attributes:
        theta_lower, theta_upper: The prior box on $\Theta$, shape `(p,)`, or None (no prior).
        use_stack: Use the stack bound (static).
        sigma_guard: Smallest $\sigma_{min}(Z)$ at which the stack bound is used.
    """

    theta_lower: Float[Array, " p"] | None = eqx.field(converter=lambda v: None if v is None else as_float(v), default=None)
    theta_upper: Float[Array, " p"] | None = eqx.field(converter=lambda v: None if v is None else as_float(v), default=None)
    use_stack: bool = eqx.field(static=True, default=True)
    sigma_guard: Float[Array, ""] = eqx.field(converter=as_float, default=1e-2)

    def __check_init__(self):
        if (self.theta_lower is None) != (self.theta_upper is None):
            raise ValueError("ParameterErrorBound.theta_lower and theta_upper must be given together (or both None).")
        if self.theta_lower is None:
            if not self.use_stack:
                raise ValueError("ParameterErrorBound needs a prior box or use_stack=True.")
            return
        if self.theta_lower.ndim != 1 or self.theta_lower.shape != self.theta_upper.shape:
            raise ValueError(f"ParameterErrorBound.theta_lower/theta_upper must be vectors of one shape, got "
                             f"{self.theta_lower.shape} and {self.theta_upper.shape}.")
        try:
            lo, hi = jnp.asarray(self.theta_lower), jnp.asarray(self.theta_upper)
            if not bool(jnp.all(hi >= lo)):
                raise ValueError(f"ParameterErrorBound.theta_upper must be >= theta_lower, got {lo} and {hi}.")
            if not float(lo[0]) * float(hi[0]) > 0:
                raise ValueError(f"ParameterErrorBound: the range of Theta_1 = 1/b must exclude 0, got [{float(lo[0])}, {float(hi[0])}].")
        except TypeError:  # traced
            pass

    def _box(self, theta_hat):
        if self.theta_lower is None:
            inf = jnp.asarray(jnp.inf, theta_hat.dtype)
            return inf, inf
        err = jnp.linalg.norm(jnp.maximum(jnp.abs(theta_hat - self.theta_lower), jnp.abs(self.theta_upper - theta_hat)))
        return err, 1.0 / jnp.minimum(jnp.abs(self.theta_lower[0]), jnp.abs(self.theta_upper[0]))

    def _stack(self, theta_hat, stack: HistoryStack):
        inf = jnp.asarray(jnp.inf, theta_hat.dtype)
        if not self.use_stack:
            return inf, inf
        sigma = stack.sigma_min()
        ok = sigma > self.sigma_guard
        err = jnp.where(ok, jnp.linalg.norm(stack.residuals(theta_hat)) / jnp.where(ok, sigma, 1.0), inf)
        margin = jnp.abs(theta_hat[0]) - err
        gain = jnp.where(ok & (margin > 0), 1.0 / jnp.where(margin > 0, margin, 1.0), inf)
        return err, gain

    def error_bound(self, theta_hat, stack: HistoryStack) -> Float[Array, ""]:
        r"""$\lVert\tilde\Theta\rVert \le$ the smaller of the box and stack bounds (`inf` if neither applies)."""
        return jnp.minimum(self._box(theta_hat)[0], self._stack(theta_hat, stack)[0])

    def __call__(self, theta_hat, stack: HistoryStack) -> Float[Array, ""]:
        r"""$\bar\beta = \bar b\,\overline{\lVert\tilde\Theta\rVert}$ (`inf` when unknown)."""
        (e_box, b_box), (e_stack, b_stack) = self._box(theta_hat), self._stack(theta_hat, stack)
        beta = jnp.minimum(b_box, b_stack) * jnp.minimum(e_box, e_stack)
        return jnp.where(jnp.isfinite(beta), beta, jnp.inf)


class FCLQPCLBF(AbstractController):
    r"""The exponential adaptive QP-CLBF (5.39) with the FCL law (5.35) (Theorem 7).

    Continuous state: `FCLState` ($\hat\Theta$ and the filters $\bar\psi, \varphi_f, z$), integrated by
    diffrax together with the plant. Discrete state: the `HistoryStack` of pairs $(Y_{f,i}, z_i)$,
    offered a candidate at every sample. No estimate of $x^{(n)}$ is used anywhere.

    Attributes:
        reference: $x_d(t)$ (needs derivatives up to order $n$).
        model: The plant class (only its basis $\varphi$, gain function $\phi$ and order are used;
            its parameter values are ignored).
        clf: `quadratic_clf(Q, eta)` for the $n$-chain (5.14)–(5.18).
        law: `FilteredConcurrentLearning`.
        theta0: $\hat\Theta(0) = [1/\hat b(0);\ \hat a(0)/\hat b(0)]$ (spec §11 #12); see `theta_from_estimates`.
        u_max: $\bar u$ of the control-bound rows.
        slack_weight: $l$ of the relaxed CLF row; `inf` (default) is the $l\to\infty$ limit (clip).
        barrier_lower, barrier_upper: $\underline x$, $\bar x$ of the box on $X_1$.
        barrier_gains: $K = [k_1, \dots, k_n]$ of (5.25).
        enforce_barriers: Add the eZCBF rows (static; False in Cases 1 and 3).
        measurement_noise: Optional sensor noise added to $X$ in `sample` *and* `rate`, so the filters
            see it too (pass it here, not to `simulate`).
        record_period: Offer a candidate to the stack only at samples $t$ that are multiples of it
            (0, the default: every sample). A large vmapped sweep uses it to skip the $\sigma_{min}$
            trials on most samples; the predicate depends on $t$ only, so it stays a real
            `lax.cond` under `vmap`.
        robust_margin: Optional `ParameterErrorBound`: the eZCBF rows are tightened by the bound on
            $D(\tilde\Theta)$ it gives, so $h \ge 0$ holds despite (5.27) (beyond the thesis; None: the thesis's rows).
    """

    reference: AbstractReference
    model: AbstractIsolatedPlant
    clf: QuadraticCLF
    law: FilteredConcurrentLearning
    theta0: Float[Array, " p"] = eqx.field(converter=as_float)
    u_max: Float[Array, ""] = eqx.field(converter=as_float, default=20.0)
    slack_weight: Float[Array, ""] = eqx.field(converter=as_float, default=float("inf"))
    barrier_lower: Float[Array, ""] = eqx.field(converter=as_float, default=-0.7)
    barrier_upper: Float[Array, ""] = eqx.field(converter=as_float, default=0.7)
    barrier_gains: Float[Array, " n"] = eqx.field(converter=as_float, default=(10.0,))
    enforce_barriers: bool = eqx.field(static=True, default=False)
    measurement_noise: AbstractDisturbance | None = None
    record_period: Float[Array, ""] = eqx.field(converter=as_float, default=0.0)
    robust_margin: ParameterErrorBound | None = None

    def __check_init__(self):
        if (self.robust_margin is not None and self.robust_margin.theta_lower is not None
                and self.robust_margin.theta_lower.shape != (self.law.num_parameters,)):
            raise ValueError(f"FCLQPCLBF.robust_margin's box must have shape ({self.law.num_parameters},), "
                             f"got {self.robust_margin.theta_lower.shape}.")
        _check_gain_scalar("FCLQPCLBF", "record_period", self.record_period, positive=False)
        check_controller_sizes("FCLQPCLBF", reference=self.reference, outputs=1)
        if isinstance(self.model, AbstractIsolatedPlant):
            r = jax.eval_shape(self.model.regressor, jnp.zeros((self.model.order,))).shape[0]
            if r + 1 != self.law.num_parameters:
                raise ValueError(f"FCLQPCLBF.law.gamma must be ({r + 1}, {r + 1}) for a basis of size r = {r}, got {self.law.gamma.shape}.")
        _check_outer("FCLQPCLBF", self.model, self.clf, self.u_max, self.slack_weight, self.barrier_lower,
                     self.barrier_upper, self.barrier_gains, self.theta0, self.law.num_parameters)

    def _outer(self) -> _IsolatedOuterLayer:
        return _IsolatedOuterLayer(self.reference, self.model, self.clf, self.u_max, self.slack_weight, self.barrier_lower,
                                   self.barrier_upper, self.barrier_gains, self.enforce_barriers)

    def measure(self, t, x):
        """The state the controller reads: $X = x + $ noise$(t)$."""
        return x if self.measurement_noise is None else x + self.measurement_noise(t).astype(x.dtype)

    def init(self, t0, x0):
        r"""$\hat\Theta(0)$, filters at $Y_f(0) = 0$, empty stack."""
        X0 = self.measure(t0, x0)
        cont = FCLState(theta_hat=self.theta0.astype(X0.dtype), filters=self.law.init_filters(X0))
        return cont, self.law.empty_stack(X0.dtype)

    def filtered_regressor(self, t, x, continuous: FCLState):
        r"""$(Y_f, z)$ at the measured state."""
        return self.law.filtered_regressor(self.measure(t, x), continuous.filters), continuous.filters.z

    def sample(self, t, x, continuous, discrete):
        """Steps 1–5 of spec §8, then the recording policy (5.37) on $(Y_f, z)$ at $t_k$."""
        X = self.measure(t, x)
        outer = self._outer()
        bound = None if self.robust_margin is None else self.robust_margin(continuous.theta_hat, discrete)
        u, v, rho, status, V, h, xi, *_ = outer.solve(continuous.theta_hat, X, t, bound)
        Y_f = self.law.filtered_regressor(X, continuous.filters)
        period = self.record_period
        phase = t / jnp.where(period > 0, period, 1.0)
        due = (period <= 0) | (jnp.abs(phase - jnp.round(phase)) < 1e-6)
        stack = jax.lax.cond(due, lambda s: self.law.record(s, Y_f, continuous.filters.z)[0], lambda s: s, discrete)
        return jnp.reshape(u, (1,)), stack, outer.diagnostics(xi, V, v, rho, status, h)

    def rate(self, t, x, u, continuous, discrete):
        r"""$\dot{\hat\Theta}$ (5.35) and the filter ODEs (spec §5.1), with $u$ and the stack held."""
        X = self.measure(t, x)
        Y_hat, xi_PG, basis, phi_u = self._outer().teb_terms(continuous.theta_hat, X, u, t)
        return FCLState(theta_hat=self.law.rate(continuous.theta_hat, Y_hat, xi_PG, discrete),
                        filters=self.law.filter_rate(X, basis, phi_u, continuous.filters))


def theta_from_estimates(a0, b0) -> Float[Array, " p"]:
    r"""$\hat\Theta(0) = [1/\hat b(0);\ \hat a(0)/\hat b(0)]$ from initial physical estimates (spec §11 #12)."""
    a0, b0 = as_inexact(a0), as_inexact(b0)
    if a0.ndim != 1 or b0.ndim != 0:
        raise ValueError(f"theta_from_estimates: `a0` must be a vector and `b0` a scalar, got {a0.shape}, {b0.shape}.")
    return jnp.concatenate([(1.0 / b0)[None], a0 / b0])


def estimates_from_theta(theta_hat: Float[Array, "... p"]) -> tuple[Float[Array, "... r"], Float[Array, "..."]]:
    r"""$(\hat a, \hat b) = (\hat\Theta_{2:}/\hat\Theta_1,\ 1/\hat\Theta_1)$."""
    theta_hat = as_inexact(theta_hat)
    return theta_hat[..., 1:] / theta_hat[..., :1], 1.0 / theta_hat[..., 0]


def lyapunov_w(plant: AbstractIsolatedPlant, controller, trajectory):
    r"""$W = \xi^TP\xi + \lvert b\rvert\tilde\Theta^T\Gamma^{-1}\tilde\Theta$ (5.40) and its analytic $\dot W$ at the saved samples.

    Uses the true state and the true $\Theta$ of `plant` (the thesis's Figs. 5.1(d), 5.3(d)). $\dot W$ is
    $2\xi^TP\dot\xi + 2\lvert b\rvert\tilde\Theta^T\Gamma^{-1}\dot{\hat\Theta}$ with $\dot\xi$ from the plant's vector
    field at the held $u$ and $\dot{\hat\Theta}$ from `controller.rate` (spec §7 item 4).

    Returns:
        `(W, W_dot)`, each of shape `(s,)`.
    """
    theta = plant.theta
    abs_b = jnp.abs(plant.b)
    gamma = controller.law.gamma
    P = controller.clf.P
    n = plant.order

    def one(t, x, u, cont, disc):
        xi, _ = error_state(controller.reference, t, x, n)
        derivs = controller.reference.derivatives(t, n)
        Xd_dot = jnp.stack([d[0] for d in derivs[1:n + 1]]).astype(x.dtype)
        xi_dot = plant.vector_field(t, x, u, jnp.zeros((1,), x.dtype)) - Xd_dot
        fcl = isinstance(cont, FCLState)
        tilde = (cont.theta_hat if fcl else cont) - theta
        gi_tilde = jnp.linalg.solve(gamma, tilde)
        W = xi @ P @ xi + abs_b * tilde @ gi_tilde
        theta_dot = controller.rate(t, x, u, cont, disc)
        theta_dot = theta_dot.theta_hat if fcl else theta_dot
        W_dot = 2 * xi @ P @ xi_dot + 2 * abs_b * gi_tilde @ theta_dot
        return W, W_dot

    tr = trajectory
    return jax.vmap(one)(tr.ts, tr.xs, tr.us, tr.controller_states, tr.discrete_states)


def theorem7_rate(plant: AbstractIsolatedPlant, controller, stack: HistoryStack) -> Float[Array, ""]:
    r"""$\beta$ of (5.48) with the given stack: $\min(\eta\lambda_{min}(P), \lambda_{min}(H)) / \max(\lambda_{max}(P), \lambda_{max}(\lvert b\rvert\Gamma^{-1}))$, $H = 2\lvert b\rvert ZZ^T$."""
    abs_b = jnp.abs(plant.b)
    lam_P = jnp.linalg.eigvalsh(controller.clf.P)
    H = 2 * abs_b * stack.information()
    lam_H = jnp.linalg.eigvalsh(H)[0]
    lam_Gi = jnp.linalg.eigvalsh(abs_b * jnp.linalg.inv(controller.law.gamma))[-1]
    return jnp.minimum(controller.clf.rate * lam_P[0], lam_H) / jnp.maximum(lam_P[-1], lam_Gi)
