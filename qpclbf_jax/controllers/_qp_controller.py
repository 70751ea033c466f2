r"""The generic control-affine CLF-CBF-QP controller and its composable adaptive layers.

At each sample, with the model $\hat f, \hat g$ that the layers hand over (the nominal one, or
$f_0 + Y\hat\theta$ from an estimator), the controller solves

$$\min_{u,\rho}\ (u - u_{ref})^TR\,(u - u_{ref}) + \sum_i l_i\rho_i^2\quad\text{s.t.}\quad
\Psi_{0,i} + \Psi_{1,i}^Tu \le \rho_i\ \text{(CLFs)},\quad a_j^Tu \le b_j\ \text{(CBFs)},\quad
u_{min} \le u \le u_{max},\quad A_uu \le b_u$$

on the one QP core (`qpclbf_jax.qp`). $u_{ref}$ is a nominal controller: the user's $u_{nom}(t, x)$
(safety-filter mode, usually without CLFs), a model-inversion feedforward, or 0.

Solver paths (`solver="auto"`): one input and at most one CLF is the scalar slack QP of the core,
solved in closed form (`solve_scalar_slack_qp`; barrier rows are the soft interval, input rows the
hard one, which wins when they do not intersect, status `relaxed`); a single barrier row and nothing
else is the closed-form projection on a half-space; everything else goes to the exact active-set
solver (`ActiveSetQP`, whose documented elastic relaxation and `QPStatus` apply).

Layers (`AbstractLayer`) compose: each keeps its own continuous state (integrated by `simulate`
with the plant) and discrete state (updated at the samples), may replace the model the rows see
(`adapt_model`: certainty equivalence with $\hat\theta$) or the controller's gains (`adapt_controller`:
an adapted robust gain, `RobustGainAdaptation`), and sees the control that was applied.
"""

import abc
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, PyTree

from .._interfaces import AbstractController, Diagnostics
from .._misc import as_float
from ..certificates._barriers import AbstractLyapunov, Barrier
from ..laws import HistoryStack, PredictionErrorGate
from ..plants._control_affine import ControlAffinePlant
from ..qp import ActiveSetQP, QPStatus, intersect_intervals, solve_qp, solve_scalar_slack_qp
from ..certificates import pwmnc

_RELAX_TOL = 1e-10
_GATE_NORM_GUARD = 1e-9  # the history stack's own guard on ||F|| (laws._history_stack)


# ---------------------------------------------------------------------- nominal controllers
class AbstractNominal(eqx.Module):
    r"""$u_{ref}(t, x)$, the point the QP stays closest to; it sees the (adapted) model."""

    @abc.abstractmethod
    def __call__(self, t: Float[Array, ""], x: Float[Array, " n"], model) -> Float[Array, " m"]:
        """The reference control."""


class NominalFunction(AbstractNominal):
    r"""A user nominal controller $u_{nom}(t, x, p)$ (safety-filter mode); `params` are traced.

    Attributes:
        fn: `fn(t, x, params)`, or `fn(t, x, params, model)` with `with_model=True` (a nominal law
            that uses the adapted model, e.g. the estimated mass).
        params: Traced parameters of the nominal law (gains).
        with_model: Pass the (adapted) model as a fourth argument (static).
    """

    fn: Callable
    params: PyTree = None
    with_model: bool = eqx.field(static=True, default=False)

    def __call__(self, t, x, model):
        """$u_{nom}(t, x, p)$."""
        out = self.fn(t, x, self.params, model) if self.with_model else self.fn(t, x, self.params)
        return jnp.atleast_1d(jnp.asarray(out, x.dtype))


class ChainFeedforward(AbstractNominal):
    r"""Model inversion of a chain's last state: $u_{ref} = g_k(x)^{-1}(y_d^{(k)}(t) - f_k(x))$.

    For the thesis's SISO chains this is the input at which the virtual input of (2.6) / (5.39) is
    zero, so $\min (u - u_{ref})^2 b^2$ is their $\min v^2$.

    Attributes:
        reference: $y_d(t)$.
        order: $k$ (static); the chain is the first $k$ states.
    """

    reference: eqx.Module
    order: int = eqx.field(static=True)

    def __call__(self, t, x, model):
        """$(y_d^{(k)} - \\hat f_k)/\\hat g_k$."""
        y_k = self.reference.derivatives(t, self.order)[self.order][0].astype(x.dtype)
        k = self.order - 1
        return jnp.reshape((y_k - model.f(x)[k]) / model.g(x)[k, 0], (1,))


class ChainInputWeight(eqx.Module):
    r"""$R(x) = g_k(x)^Tg_k(x)$ with $g_k$ row $k$ of the model's input matrix: the weight of the virtual input.

    On a chain whose last state obeys $\dot x_k = f_k + g_ku$, the virtual input is $v = g_k(u - u_{ref})$,
    so $(u - u_{ref})^TR(u - u_{ref}) = \lVert v\rVert^2$: the thesis's $\min v^2$ ((2.40), (5.39)), for
    a known $b_0$ or an estimated $\hat b\phi(X)$ alike.

    Attributes:
        order: $k$ (static); row $k - 1$ of $g$.
    """

    order: int = eqx.field(static=True)

    def __call__(self, x, model):
        """$g_k^Tg_k$, shape `(m, m)`."""
        g_k = model.g(x)[self.order - 1]
        return jnp.outer(g_k, g_k)


# ---------------------------------------------------------------------- layers
class AbstractLayer(eqx.Module):
    """A composable piece of the controller with its own states (an estimator, an adapted gain, ...).

    Every method has a do-nothing default, so a layer overrides only what it contributes. `model` is the
    model after every layer's `adapt_model`; `controller` the controller after every layer's `adapt_controller`
    (before `before_solve`: with the discrete states of the previous sample; after it: with this sample's).
    """

    def check_against(self, controller: "QPController") -> None:
        """Raise `ValueError` if the layer does not fit the controller (called by `QPController`'s checks)."""

    def init(self, t0, x0, model) -> tuple[PyTree, PyTree]:
        """Initial `(continuous, discrete)` states."""
        return (), ()

    def adapt_model(self, model, continuous):
        """The model the certificates and the nominal controller see (default: unchanged)."""
        return model

    def adapt_controller(self, controller: "QPController", continuous, discrete) -> "QPController":
        """The controller with adapted gains (default: unchanged), e.g. an adapted robust gain."""
        return controller

    def before_solve(self, t, x, continuous, discrete, model, controller: "QPController") -> tuple[PyTree, PyTree]:
        """Discrete update before the QP (commit data whose target became known). Returns `(discrete, scratch)`."""
        return discrete, None

    def after_solve(self, t, x, u, continuous, discrete, scratch, model, controller: "QPController") -> PyTree:
        """Discrete update once the control of this sample is known."""
        return discrete

    def rate(self, t, x, u, continuous, discrete, model, controller: "QPController") -> PyTree:
        """Time derivative of the continuous state."""
        return jax.tree_util.tree_map(jnp.zeros_like, continuous)


class _Pending(eqx.Module):
    x: Float[Array, " n"]
    u: Float[Array, " m"]
    t: Float[Array, ""]
    valid: jnp.ndarray


class CLDifferenceState(eqx.Module):
    """Discrete state of `ConcurrentLearning`: the history stack, the previous sample and the recording gate."""

    stack: HistoryStack
    pending: _Pending
    gate: PredictionErrorGate


RECORDING_RULES = ("novelty", "prediction_error")


class ConcurrentLearning(AbstractLayer):
    r"""Adaptive CLF + concurrent learning on the model's linear parametrisation (2.41)–(2.42), generic.

    $$\dot{\hat\theta} = \eta_a F(x, u)^T\nabla_x\tfrac12 V - \eta_b\sum_i F_i^T(F_i\hat\theta - y_i)$$

    with $F = \partial\dot x/\partial\theta$ (`ControlAffinePlant.uncertainty_regressor`) and $V$ the
    controller's CLF number `clf_index` (Taylor–Ames adaptive CLF; on Chapter 2's chain it is
    $-\eta_a\Phi\,\xi^TP_\gamma G$ of (2.41)). The stack (the shared `HistoryStack`, novelty test and
    $\sigma_{min}$ replacement) holds $(F_i, y_i)$ on the rows `rows` of the state, with targets
    $y_i = \hat{\dot x} - f_0 - g_0u$ from a difference of two samples: $\hat{\dot x} = (x_k - x_{k-1})/\Delta t$,
    paired with the midpoint $\tfrac12(x_{k-1} + x_k)$ and the held $u_{k-1}$ (second-order accurate
    under a zero-order hold; the backward pairing is first order). The model the rows see is
    $f_0 + Y\hat\theta$, $g_0 + \sum\hat\theta_{g,i}G_i$ (certainty equivalence).

    Recording rule (`recording`): `"novelty"` offers every point to the stack's novelty test and $\sigma_{min}$
    replacement. `"prediction_error"` first passes it through Chapter 3's `laws.PredictionErrorGate`: a point
    whose prediction error per unit of regressor, $\lVert F_i\hat\theta - y_i\rVert/\lVert F_i\rVert$, against the current
    estimate exceeds `record_outlier_factor` times the running RMS of the earlier candidates' errors is not offered.
    A point taken during a push carries the push in its target and is often the most novel one, so the novelty test
    alone keeps it and the push is learned as model (a mass, a drag); the gate keeps it out. [P] The division by
    $\lVert F_i\rVert$ (Chapter 3 tests the raw error, from a nominal estimate): a consistent point's error
    $F_i\tilde\theta$ grows with its excitation, so from a poor $\hat\theta(0)$ the raw errors of the first, barely
    excited candidates would set a scale that rejects the excitation the estimate needs. Here every sample is a
    candidate, so `record_scale_rate` $\lambda$ is per sample: a rejected candidate inflates the limit by
    $\sqrt{1 + \lambda}$, so a push of $n$ samples stays rejected while $(1+\lambda)^{n/2}$ is below its error
    rise over $\kappa$.

    Attributes:
        theta0: $\hat\theta(0)$.
        eta_a: $\eta_a \ge 0$ (0: concurrent learning only, no CLF-driven term).
        eta_b: $\eta_b \ge 0$.
        rows: State rows whose derivative carries the uncertainty (static; default all).
        capacity: Stack size (static).
        record_threshold: Novelty threshold.
        clf_index: Which CLF drives the adaptive-CLF term (static; ignored when there is none).
        recording: `"novelty"` or `"prediction_error"` (static; see above).
        record_outlier_factor: $\kappa > 0$ of the gate (a candidate passes with error $\le\kappa s$).
        record_scale_rate: $\lambda \in (0, 1]$ of the gate's running scale $s^2$, per candidate.
    """

    theta0: Float[Array, " p"] = eqx.field(converter=as_float)
    eta_a: Float[Array, ""] = eqx.field(converter=as_float, default=0.0)
    eta_b: Float[Array, ""] = eqx.field(converter=as_float, default=1.0)
    rows: tuple[int, ...] | None = eqx.field(static=True, default=None)
    capacity: int = eqx.field(static=True, default=8)
    record_threshold: Float[Array, ""] = eqx.field(converter=as_float, default=0.05)
    clf_index: int = eqx.field(static=True, default=0)
    recording: str = eqx.field(static=True, default="novelty")
    record_outlier_factor: Float[Array, ""] = eqx.field(converter=as_float, default=4.0)
    record_scale_rate: Float[Array, ""] = eqx.field(converter=as_float, default=0.05)

    def __check_init__(self):
        if self.recording not in RECORDING_RULES:
            raise ValueError(f"ConcurrentLearning.recording must be one of {RECORDING_RULES}, got {self.recording!r}.")
        try:
            if not float(self.record_outlier_factor) > 0:
                raise ValueError(f"ConcurrentLearning.record_outlier_factor must be > 0, got {float(self.record_outlier_factor)}.")
            if not 0 < float(self.record_scale_rate) <= 1:
                raise ValueError(f"ConcurrentLearning.record_scale_rate must be in (0, 1], got {float(self.record_scale_rate)}.")
        except TypeError:  # traced (vmap/grad over the gate's settings): checked where concrete
            pass

    def _rows(self, n):
        return jnp.asarray(tuple(range(n)) if self.rows is None else self.rows)

    def init(self, t0, x0, model):
        """$\\hat\\theta(0)$, an empty stack, no previous sample."""
        n, m, p = x0.shape[0], model.input_dim, self.theta0.shape[0]
        q = n if self.rows is None else len(self.rows)
        stack = HistoryStack.empty(self.capacity, (q, p), x0.dtype)
        pending = _Pending(jnp.zeros_like(x0), jnp.zeros((m,), x0.dtype), jnp.zeros((), x0.dtype), jnp.asarray(False))
        return self.theta0.astype(x0.dtype), CLDifferenceState(stack, pending, PredictionErrorGate.empty(x0.dtype))

    def adapt_model(self, model, continuous):
        """Certainty equivalence: the model with $\\theta = \\hat\\theta$."""
        return model.with_theta(continuous)

    def before_solve(self, t, x, continuous, discrete, model, controller):
        """Commit the point of the previous interval, now that its derivative is known (through the gate if on)."""
        p = discrete.pending
        dt = jnp.where(p.valid, t - p.t, 1.0)
        mid = 0.5 * (p.x + x)
        rows = self._rows(x.shape[0])
        F = model.uncertainty_regressor(mid, p.u)[rows]
        target = ((x - p.x) / dt - model.nominal_drift(mid) - model.nominal_input_matrix(mid) @ p.u)[rows]
        offer, gate = p.valid, discrete.gate
        if self.recording == "prediction_error":
            # The residual against the estimate held now (the one the QP of this sample uses), per unit of regressor:
            # a consistent point's error F(theta_hat - theta) grows with ||F||, so the raw error of the first, barely
            # excited candidates would set a scale that rejects the excitation the estimate needs. A point without
            # information (||F|| ~ 0) is no candidate (the stack rejects it anyway).
            norm = jnp.linalg.norm(jax.lax.stop_gradient(F))
            informative = p.valid & (norm > _GATE_NORM_GUARD)
            residual = (F @ continuous - target) / jnp.maximum(norm, _GATE_NORM_GUARD)
            gate, consistent = gate.test(residual, self.record_outlier_factor, self.record_scale_rate, informative)
            offer = offer & consistent
        stack, _ = discrete.stack.record(F, target, self.record_threshold, offer)
        return CLDifferenceState(stack, p, gate), None

    def after_solve(self, t, x, u, continuous, discrete, scratch, model, controller):
        """Remember this sample for the next difference."""
        return CLDifferenceState(discrete.stack, _Pending(x, u.astype(x.dtype), t, jnp.asarray(True)), discrete.gate)

    def rate(self, t, x, u, continuous, discrete, model, controller):
        """Adaptive-CLF term plus the concurrent-learning term, with the stack held."""
        cl = discrete.stack.history_term(continuous)
        if not controller.clfs:
            return -self.eta_b * cl
        clf = controller.clfs[self.clf_index]
        grad_V = clf.state_gradient(t, x)
        F = model.uncertainty_regressor(x, u)
        return self.eta_a * 0.5 * (F.T @ grad_V) - self.eta_b * cl


# ---------------------------------------------------------------------- the controller
def _nested(layers, fn):
    return tuple(fn(layer, i) for i, layer in enumerate(layers))


class QPController(AbstractController):
    r"""Generic CLF-CBF-QP controller for a control-affine model (see the module docstring).

    Every gain (CLF rates, class-K gains, weights, bounds, the nominal controller's parameters, the
    layers' adaptation gains) is a traced leaf, so closed loops vmap and differentiate over them;
    the number of CLFs, barriers and layers is static.

    Attributes:
        model: The `ControlAffinePlant` the controller believes in (its `theta` is the prior).
        clfs: CLFs (`TrackingCLF`, `Lyapunov`), each with its own slack.
        barriers: `Barrier`s (any relative degree).
        nominal: $u_{ref}$ (`NominalFunction` for a user $u_{nom}(t, x)$, `ChainFeedforward`); `None` is 0.
        input_weight: $R \succ 0$: a vector (diagonal) of shape `(m,)`, a matrix `(m, m)`, or a state-dependent
            `ChainInputWeight` (any `(x, model) -> (m, m)` Module); default the identity.
        slack_weights: $l_i > 0$, one per CLF; `inf` is allowed on the scalar path (the $l\to\infty$ limit).
        u_min: Lower input bound(s) (`-inf` entries for none); default $-u_{max}$.
        u_max: Upper input bound(s) (`inf` entries for none); `None` (with `u_min=None`) means no bound rows at all
            (a static choice: the one-barrier safety filter then takes the closed-form half-space path).
        input_polytope: Optional `(A_u, b_u)` with $A_uu \le b_u$.
        layers: Composable layers (estimators, adapted gains), applied in order.
        solver: `"auto"`, `"active_set"`, or an `AbstractQPSolver` (static choice).
    """

    model: ControlAffinePlant
    clfs: tuple[AbstractLyapunov, ...] = ()
    barriers: tuple[Barrier, ...] = ()
    nominal: AbstractNominal | None = None
    input_weight: Float[Array, " m"] | eqx.Module | None = None
    slack_weights: Float[Array, " c"] = eqx.field(converter=lambda a: jnp.atleast_1d(as_float(a)), default=())
    u_max: Float[Array, " m"] | None = eqx.field(converter=lambda a: None if a is None else jnp.atleast_1d(as_float(a)), default=None)
    u_min: Float[Array, " m"] | None = None
    input_polytope: tuple[Float[Array, "q m"], Float[Array, " q"]] | None = None
    layers: tuple[AbstractLayer, ...] = ()
    solver: str | eqx.Module = "auto"

    def __check_init__(self):
        m, n = self.model.input_dim, self.model.state_dim
        if not isinstance(self.clfs, tuple) or not isinstance(self.barriers, tuple) or not isinstance(self.layers, tuple):
            raise ValueError("QPController.clfs, .barriers and .layers must be tuples.")
        if self.slack_weights.shape != (len(self.clfs),):
            raise ValueError(f"QPController.slack_weights must have shape ({len(self.clfs)},) (one per CLF), got {self.slack_weights.shape}.")
        if self.u_max is not None and self.u_max.shape not in ((1,), (m,)):
            raise ValueError(f"QPController.u_max must be a scalar or have shape ({m},), got {self.u_max.shape}.")
        if self.u_min is not None and jnp.shape(self.u_min) not in ((), (1,), (m,)):
            raise ValueError(f"QPController.u_min must be a scalar or have shape ({m},), got {jnp.shape(self.u_min)}.")
        if self.input_weight is not None and not callable(self.input_weight) and jnp.shape(self.input_weight) not in ((m,), (m, m)):
            raise ValueError(f"QPController.input_weight must have shape ({m},) or ({m}, {m}), got {jnp.shape(self.input_weight)}.")
        if self.input_polytope is not None:
            A, b = self.input_polytope
            if jnp.ndim(A) != 2 or jnp.shape(A)[1] != m or jnp.shape(b) != (jnp.shape(A)[0],):
                raise ValueError(f"QPController.input_polytope must be (A, b) with A of shape (q, {m}) and b of shape (q,), got {jnp.shape(A)}, {jnp.shape(b)}.")
        if not (self.solver in ("auto", "active_set") or isinstance(self.solver, eqx.Module)):
            raise ValueError(f"QPController.solver must be 'auto', 'active_set' or an AbstractQPSolver, got {self.solver!r}.")
        for i, barrier in enumerate(self.barriers):
            if not isinstance(barrier, Barrier):
                raise ValueError(f"QPController.barriers[{i}] must be a Barrier, got {type(barrier).__name__}.")
            barrier.check_against(n)
        for i, clf in enumerate(self.clfs):
            if not isinstance(clf, AbstractLyapunov):
                raise ValueError(f"QPController.clfs[{i}] must be an AbstractLyapunov (TrackingCLF, Lyapunov), got {type(clf).__name__}.")
        if self.nominal is not None:
            shape = eqx.filter_eval_shape(self.nominal, jnp.zeros(()), jnp.zeros((n,)), self.model).shape
            if shape != (m,):
                raise ValueError(f"QPController.nominal must return shape ({m},), got {shape}.")
        for i, layer in enumerate(self.layers):
            if not isinstance(layer, AbstractLayer):
                raise ValueError(f"QPController.layers[{i}] must be an AbstractLayer, got {type(layer).__name__}.")
            layer.check_against(self)

    # -------------------------------------------------------------- pieces
    def _weight(self, model, x):
        m, dtype = model.input_dim, x.dtype
        if self.input_weight is None:
            return jnp.eye(m, dtype=dtype)
        if callable(self.input_weight):
            return jnp.asarray(self.input_weight(x, model), dtype)
        R = jnp.asarray(self.input_weight, dtype)
        return jnp.diag(R) if R.ndim == 1 else R

    def _bounds(self, dtype):
        m = self.model.input_dim
        u_max = jnp.full((m,), jnp.inf, dtype) if self.u_max is None else jnp.broadcast_to(self.u_max.astype(dtype), (m,))
        if self.u_min is None:
            u_min = -u_max
        else:
            u_min = jnp.broadcast_to(jnp.asarray(self.u_min, dtype), (m,))
        return u_min, u_max

    def adapted(self, continuous, discrete) -> tuple["QPController", ControlAffinePlant]:
        """The controller and model after every layer's adaptation (in order)."""
        controller, model = self, self.model
        for layer, cont, disc in zip(self.layers, continuous, discrete, strict=True):
            model = layer.adapt_model(model, cont)
            controller = layer.adapt_controller(controller, cont, disc)
        return controller, model

    def rows(self, model, t, x):
        """`(psi0 (c,), psi1 (c, m), V (c,), A_h (k, m), b_h (k,), h (k,))` at `(t, x)`."""
        dtype, m = x.dtype, model.input_dim
        clf_rows = [clf.row(model, t, x) for clf in self.clfs]
        psi0 = jnp.stack([r[0] for r in clf_rows]) if clf_rows else jnp.zeros((0,), dtype)
        psi1 = jnp.stack([jnp.reshape(r[1], (m,)) for r in clf_rows]) if clf_rows else jnp.zeros((0, m), dtype)
        V = jnp.stack([r[2] for r in clf_rows]) if clf_rows else jnp.zeros((0,), dtype)
        barrier_rows = [b.row(model, x) for b in self.barriers]
        A_h = jnp.concatenate([r[0] for r in barrier_rows]) if barrier_rows else jnp.zeros((0, m), dtype)
        b_h = jnp.concatenate([r[1] for r in barrier_rows]) if barrier_rows else jnp.zeros((0,), dtype)
        h = jnp.stack([b.value(x) for b in self.barriers]) if self.barriers else jnp.zeros((0,), dtype)
        return psi0, psi1, V, A_h, b_h, h

    def _input_rows(self, dtype):
        m = self.model.input_dim
        A, b = [jnp.zeros((0, m), dtype)], [jnp.zeros((0,), dtype)]
        if not self._unbounded():
            u_min, u_max = self._bounds(dtype)
            eye = jnp.eye(m, dtype=dtype)
            A, b = [eye, -eye], [u_max, -u_min]
        if self.input_polytope is not None:
            A.append(jnp.asarray(self.input_polytope[0], dtype))
            b.append(jnp.asarray(self.input_polytope[1], dtype))
        return jnp.concatenate(A), jnp.concatenate(b)

    def _unbounded(self) -> bool:
        # Static: no bound rows at all (not a test of values, which may be traced).
        return self.u_max is None and self.u_min is None

    def _path(self) -> str:
        if self.solver != "auto":
            return "active_set"
        m, c, k = self.model.input_dim, len(self.clfs), len(self.barriers)
        if m == 1 and c <= 1:
            return "scalar"
        if c == 0 and k == 1 and self.input_polytope is None and self._unbounded():
            return "halfspace"
        return "active_set"

    def solve(self, model, t, x, u_ref):
        r"""The QP at `(t, x)`: `(u, slack (c,), status, V (c,), h (k,))`."""
        dtype, m, c = x.dtype, model.input_dim, len(self.clfs)
        psi0, psi1, V, A_h, b_h, h = self.rows(model, t, x)
        R = self._weight(model, x)
        A_u, b_u = self._input_rows(dtype)
        path = self._path()
        if path == "scalar":
            u, slack, status = self._solve_scalar(psi0, psi1, A_h, b_h, A_u, b_u, R[0, 0], u_ref)
        elif path == "halfspace":
            u, status = _halfspace_projection(A_h[0], b_h[0], R, u_ref)
            slack = jnp.zeros((0,), dtype)
        else:
            solver = ActiveSetQP() if self.solver in ("auto", "active_set") else self.solver
            l = self.slack_weights.astype(dtype)
            H = jax.scipy.linalg.block_diag(2 * R, jnp.diag(2 * l)) if c else 2 * R
            lin = jnp.concatenate([-2 * R @ u_ref, jnp.zeros((c,), dtype)])
            A = jnp.concatenate([
                jnp.concatenate([psi1, -jnp.eye(c, dtype=dtype)], axis=1),
                jnp.pad(A_h, ((0, 0), (0, c))),
                jnp.pad(A_u, ((0, 0), (0, c))),
            ])
            b = jnp.concatenate([-psi0, b_h, b_u])
            sol = solve_qp(H, lin, A, b, solver=solver)
            u, slack, status = sol.z[:m], sol.z[m:], sol.status
        return u, slack, status, V, h

    def _solve_scalar(self, psi0, psi1, A_h, b_h, A_u, b_u, R, u_ref):
        # One input, at most one CLF: the scalar slack QP of the core in w = u - u_ref,
        # min R w^2 + l rho^2 = R (w^2 + (l / R) rho^2), rows psi0 + psi1 u_ref + psi1 w <= rho.
        dtype = u_ref.dtype
        cbf_lo, cbf_up, cbf_bad = _rows_to_interval(A_h, b_h - A_h[:, 0] * u_ref[0])
        in_lo, in_up, in_bad = _rows_to_interval(A_u, b_u - A_u[:, 0] * u_ref[0])
        if self.clfs:
            p0 = psi0[0] + psi1[0, 0] * u_ref[0]
            p1 = psi1[0, 0]
            l = self.slack_weights[0].astype(dtype)
        else:
            p0, p1, l = -jnp.ones((), dtype), jnp.zeros((), dtype), jnp.ones((), dtype)
        l_inf = jnp.isinf(l)
        lo, up, empty = intersect_intervals(in_lo, in_up, cbf_lo, cbf_up)
        # l -> infinity: the nearest point of the interval to the CLF half-line (spec ch5 §6).
        w_limit = jnp.clip(pwmnc(p0, p1), lo, up)
        finite = solve_scalar_slack_qp(p0, p1, jnp.where(l_inf, 1.0, l / R), cbf_lo, cbf_up, hard_lower=in_lo, hard_upper=in_up)
        w = jnp.where(l_inf, w_limit, finite.z[0])
        rho = jnp.maximum(p0 + p1 * w, 0.0)
        relaxed = empty | cbf_bad | in_bad | (l_inf & (rho > _RELAX_TOL * (1.0 + jnp.abs(p0))))
        status = QPStatus.where(relaxed, QPStatus.relaxed, QPStatus.solved)
        slack = jnp.reshape(rho, (1,)) if self.clfs else jnp.zeros((0,), dtype)
        return u_ref + w, slack, status

    # -------------------------------------------------------------- AbstractController
    def init(self, t0, x0):
        """Each layer's `(continuous, discrete)` state, as tuples."""
        states = _nested(self.layers, lambda layer, i: layer.init(t0, x0, self.model))
        return tuple(s[0] for s in states), tuple(s[1] for s in states)

    def sample(self, t, x, continuous, discrete):
        """Layers' pre-updates, the QP with the adapted model and gains, then the layers' post-updates."""
        controller, model = self.adapted(continuous, discrete)
        pre = [layer.before_solve(t, x, cont, disc, model, controller)
               for layer, cont, disc in zip(self.layers, continuous, discrete, strict=True)]
        discrete = tuple(p[0] for p in pre)
        # Gains held in discrete states (a sampled robust gain) are committed by `before_solve`: re-adapt.
        controller, model = self.adapted(continuous, discrete)
        u_ref = (jnp.zeros((model.input_dim,), x.dtype) if controller.nominal is None
                 else controller.nominal(t, x, model).astype(x.dtype))
        u, slack, status, V, h = controller.solve(model, t, x, u_ref)
        discrete = tuple(layer.after_solve(t, x, u, cont, disc, p[1], model, controller)
                         for layer, cont, disc, p in zip(self.layers, continuous, discrete, pre, strict=True))
        if controller.clfs:
            e, e_dot = controller.clfs[0].tracking_errors(t, x)
        else:
            e, e_dot = jnp.zeros((1,), x.dtype), jnp.zeros((1,), x.dtype)
        _, u_max = controller._bounds(x.dtype)
        diag = Diagnostics(
            tracking_error=e, tracking_error_rate=e_dot,
            lyapunov=V[0] if V.shape[0] else jnp.zeros((), x.dtype),
            v_opt=u - u_ref,
            slack=jnp.max(slack, initial=0.0).astype(x.dtype),
            qp_status=jnp.asarray(getattr(status, "_value", status), jnp.int32),
            barrier=h, input_limit=u_max,
        )
        return u, discrete, diag

    def rate(self, t, x, u, continuous, discrete):
        """Each layer's rate with the model it adapted (the samples' discrete states held)."""
        controller, model = self.adapted(continuous, discrete)
        return tuple(layer.rate(t, x, u, cont, disc, model, controller)
                     for layer, cont, disc in zip(self.layers, continuous, discrete, strict=True))


def _rows_to_interval(A, b):
    # Rows a_i w <= b_i on a scalar w -> [lo, up]; a_i = 0 rows hold iff b_i >= 0 (else `bad`); b = inf: absent.
    a = A[:, 0]
    pos, neg = a > 0, a < 0
    safe = jnp.where(pos | neg, a, jnp.ones_like(a))
    up = jnp.min(jnp.where(pos, b / safe, jnp.inf), initial=jnp.inf)
    lo = jnp.max(jnp.where(neg, b / safe, -jnp.inf), initial=-jnp.inf)
    bad = jnp.any(~(pos | neg) & (b < 0))
    return lo.astype(b.dtype), up.astype(b.dtype), bad


def _halfspace_projection(a, b, R, u_ref):
    r"""$\min (u - u_r)^TR(u - u_r)$ s.t. $a^Tu \le b$: $u = u_r - R^{-1}a\,\max(0, a^Tu_r - b)/(a^TR^{-1}a)$.

    The closed form of the one-row QP (the safety filter of Ames et al. 2017), used only when the
    input bounds are infinite; $a = 0$ with $b < 0$ is infeasible and returned as $u_r$, status `relaxed`.
    """
    Ri_a = jnp.linalg.solve(R, a)
    denom = a @ Ri_a
    excess = a @ u_ref - b
    ok = denom > 0
    step = jnp.where(ok & (excess > 0), excess / jnp.where(ok, denom, 1.0), 0.0)
    u = u_ref - step * Ri_a
    relaxed = ~ok & (excess > 0)
    return u, QPStatus.where(relaxed, QPStatus.relaxed, QPStatus.solved)
