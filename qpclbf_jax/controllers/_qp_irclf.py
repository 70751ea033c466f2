r"""Chapter 3's adaptive QP-IRCLF (3.17), (3.28)–(3.41) on the active space of an underactuated plant.

Per sample $t_k$ (spec §4.7), with measured $(q_k, \dot q_k)$:

1. the Kalman filter (3.9) gives $\hat{\ddot q}_k$; the fixed-point smoother (Remark 17) finishes a pending
   recorded point, which is offered to the history stack;
2. $\zeta = [q_a^d - q_a;\ \dot q_a^d - \dot q_a]$;
3. $\hat\Psi = [Y(q,\dot q,\hat{\ddot q}),\ \mathrm{diag}(u_{k-1})]$, $v_{ad} = \hat\Psi\hat\Upsilon$ (3.17) (spec §4.1: the input
   applied on the previous interval, so no $\hat B^{-1}$ is needed);
4. the IRCLF row $\psi_{0r} = L_FV + \alpha_QV + K_r\lVert\zeta^TPE\rVert$, $\psi_1 = L_EV$ (3.28), (3.31);
5. the QP (3.41) in $\mathbf h = (h_{rclf}, h_{cont}, v_{opt})$ on the shared QP core;
6. $u^* = B_0^{-1}(\ddot q_a^d - v_{opt} - v_{ad})$ and $u = \mathrm{clip}(u^*, \underline u, \bar u)$ (3.3);
7. $K_r$ by (3.34) (Euler) and $\hat\Upsilon$ by the semi-implicit CL step (3.39);
8. every `record_every` samples a new fixed point is started (one pending at a time, spec §3.2).

Options beyond the literal thesis (static fields, literal reading by default):

- `recording="prediction_error"`: a finished point enters the stack's novelty test only if its prediction error
  against the current estimate, $\lVert\tilde\Psi_i\hat\Upsilon - T_i\rVert$, is within `record_outlier_factor`
  times a running RMS of the earlier candidates' errors (`laws.PredictionErrorGate`). Remark 16 wants the stack
  to hold informative points *of the undisturbed model*; the literal novelty test ("sufficiently different from the
  last point") admits exactly the points recorded during a push, whose targets carry $Bd_a$.
- `u_loop="exact"`: solve the algebraic loop of $\hat U$ (spec Ch.3 §4.1) instead of using $u_{k-1}$:
  $u^* = (B_0 + \mathrm{diag}\,\Delta\hat B)^{-1}(\ddot q_a^d - v_{opt} - Y\hat\vartheta)$, with
  $\lvert b_{0,i} + \Delta\hat B_i\rvert \ge$ `EXACT_LOOP_GUARD` $\lvert b_{0,i}\rvert$ (same sign as $b_{0,i}$); the bound rows of
  (3.41) then use $\hat B = B_0 + \mathrm{diag}\,\Delta\hat B$, so they still bound the applied $u^*$.

- `acceleration_oracle=ExactAccelerations(true_plant)`: an ORACLE, not an estimator: the true plant's $\ddot q$ at
  the sample replaces the filter's in $\hat\Psi$ and in the recorded points, to meet Theorem 4's hypothesis of exact
  accelerations in a check run (`estimators/_oracle.py`); never for deployment.

All controller states are discrete (`ActiveSpaceState`): the CL term is too stiff for an explicit
integrator at 1 ms (spec §4.5), and the thesis's laws run at the sample rate.

The baselines of Remark 14 (`controllers/_qp_rclf.py`) share `active_space_sample` with
`estimate="physical"` (CL on $\vartheta$ only) or `estimate="none"` (nominal model), and a constant $K_r$.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from .._misc import as_float
from .._validation import check_controller_sizes
from ..certificates import QuadraticCLF, rclf_row, robust_term_norm
from ..estimators import ExactAccelerations, KinematicKalmanFilter
from ..estimators._kalman import SmootherState
from ..laws import HistoryStack, PredictionErrorGate
from ..laws._concurrent_learning import ConcurrentLearning
from ..laws._robust_gain import AdaptiveRobustGain
from ..plants._underactuated import AbstractUnderactuatedPlant
from ..qp import ActiveSetQP, solve_qp
from ..sim._signals import AbstractReference
from ._base import AbstractController, Diagnostics

# Every row of (3.41) carries its own relaxation variable, so the QP is always feasible and small (1 + 2 n_a
# variables and rows: 8 candidate active sets for one active coordinate). Trying them all at once is branch-free
# under vmap, where the dual method's loop runs until the slowest member of the batch has finished.
# (Built where it is used, not at import: an array made at import would start JAX's backend.)
_QP_METHOD = "enumerate"

RECORDING_RULES = ("novelty", "prediction_error")
U_LOOPS = ("previous", "exact")
# |b0 + ΔB̂| is kept >= this fraction of |b0| in the exact U loop (spec §4.1's guard ε, relative to B0).
EXACT_LOOP_GUARD = 0.1


class ActiveSpaceState(eqx.Module):
    r"""Discrete state of the Chapter 3 controllers.

    Attributes:
        smoother: Kalman filter augmented with the pending fixed point (Remark 17).
        u_prev: The input applied on the previous interval ($\hat U = \mathrm{diag}(u_{k-1})$).
        estimate: $\hat\Upsilon$ (proposed), $\hat\vartheta$ (adaptive QP-RCLF) or the frozen $\vartheta_{nom}$.
        robust_gain: $K_r$ at this sample.
        stack: Recorded points $(\tilde\Psi_i, T_i)$.
        pending_u: Input applied at the pending fixed point.
        v_ad: The adaptive term used at this sample ($\hat\xi$).
        acceleration: The filtered $\hat{\ddot q}$ at this sample.
        step: Sample counter.
        gate: Running prediction-error scale of the `recording="prediction_error"` rule (unused otherwise).
        regressor: $\hat\Psi = [Y(q,\dot q,\hat{\ddot q}),\ \mathrm{diag}(u)]$ of this sample (augmented, for every kind),
            so that $\hat\Psi\Upsilon$ with the true $\Upsilon$, the augmented dynamics on the controller's own
            accelerations, can be compared with $\hat\xi$ (`RMSExi_known`).
    """

    smoother: SmootherState
    u_prev: Float[Array, " na"]
    estimate: Float[Array, " p"]
    robust_gain: Float[Array, ""]
    stack: HistoryStack
    pending_u: Float[Array, " na"]
    v_ad: Float[Array, " na"]
    acceleration: Float[Array, " n"]
    step: Int[Array, ""]
    gate: PredictionErrorGate
    regressor: Float[Array, "na p"]


def check_recording(owner: str, recording, factor, rate):
    """Boundary validation of the recording-rule fields (ValueError naming the field)."""
    if recording not in RECORDING_RULES:
        raise ValueError(f"{owner}.recording must be one of {RECORDING_RULES}, got {recording!r}.")
    try:
        if not float(factor) > 0:
            raise ValueError(f"{owner}.record_outlier_factor must be > 0, got {float(factor)}.")
        if not 0 < float(rate) <= 1:
            raise ValueError(f"{owner}.record_scale_rate must be in (0, 1], got {float(rate)}.")
    except TypeError:  # traced
        pass


def check_common(owner: str, model, clf, reference, u_min, u_max, slack_weight, bound_slack_weight, dt):
    """Boundary validation shared by the three Chapter 3 controllers (ValueError naming the field)."""
    if not isinstance(model, AbstractUnderactuatedPlant):
        raise ValueError(f"{owner}.model must be an AbstractUnderactuatedPlant, got {type(model).__name__}.")
    na = model.num_active
    if not isinstance(clf, QuadraticCLF) or clf.P.shape != (2 * na, 2 * na):
        raise ValueError(f"{owner}.clf must be a QuadraticCLF on the {2 * na}-dimensional error state (quadratic_clf(Q, alpha_Q, F, E)).")
    if not isinstance(reference, AbstractReference):
        raise ValueError(f"{owner}.reference must be an AbstractReference.")
    for name, value in (("u_min", u_min), ("u_max", u_max)):
        if jnp.shape(value) != (na,):
            raise ValueError(f"{owner}.{name} must have shape ({na},), got {jnp.shape(value)}.")
    try:
        if not bool(jnp.all(u_min < u_max)):
            raise ValueError(f"{owner}: u_min must be < u_max componentwise, got {u_min} and {u_max}.")
        if not bool(jnp.all(u_min <= 0)) or not bool(jnp.all(u_max >= 0)):
            raise ValueError(f"{owner}: the input bounds must contain u = 0, got [{u_min}, {u_max}].")
        for name, value in (("slack_weight", slack_weight), ("bound_slack_weight", bound_slack_weight), ("dt", dt)):
            if not float(value) > 0:
                raise ValueError(f"{owner}.{name} must be > 0, got {float(value)}.")
    except TypeError:  # traced bounds (vmap/grad over gains): checked where concrete
        pass


def error_state_clf(Q: Float[Array, "k k"], decay_rate, num_active: int) -> QuadraticCLF:
    r"""The CARE CLF (3.23) of $\dot\zeta = F\zeta + Ev$ (3.20)–(3.21), $\zeta = [e;\dot e]$, $E = [0; I_{n_a}]$."""
    from ..certificates import quadratic_clf

    na = num_active
    F = jnp.zeros((2 * na, 2 * na)).at[:na, na:].set(jnp.eye(na))
    E = jnp.zeros((2 * na, na)).at[na:].set(jnp.eye(na))
    return quadratic_clf(jnp.asarray(Q, float), decay_rate, F, E)


def initial_state(ctrl, t0, x0, estimate0, robust_gain0, regressor_shape) -> tuple[tuple, ActiveSpaceState]:
    """Empty stack, KF at the first measurement with zero acceleration, $u_{-1} = 0$ (spec §9 #15, #20)."""
    model = ctrl.model
    n, na = model.num_dof, model.num_active
    dtype = jnp.result_type(x0, float)
    q0, qd0 = x0[:n], x0[n:]
    state = ActiveSpaceState(
        smoother=ctrl.estimator.smoother_init(q0.astype(dtype), qd0.astype(dtype)),
        u_prev=jnp.zeros((na,), dtype), estimate=jnp.asarray(estimate0, dtype),
        robust_gain=jnp.asarray(robust_gain0, dtype), stack=HistoryStack.empty(ctrl.capacity, regressor_shape, dtype),
        pending_u=jnp.zeros((na,), dtype), v_ad=jnp.zeros((na,), dtype), acceleration=jnp.zeros((n,), dtype),
        step=jnp.asarray(0, jnp.int32), gate=PredictionErrorGate.empty(dtype),
        regressor=jnp.zeros((na, model.parameters().shape[0] + na), dtype),
    )
    return (), state


def _regressor(model, kind, q, qdot, qddot, u):
    if kind == "augmented":
        return model.augmented_regressor(q, qdot, qddot, u)
    return model.regressor(q, qdot, qddot)


def offer_point(ctrl, stack: HistoryStack, gate: PredictionErrorGate, psi, target, estimate, done):
    r"""Offer one finished (smoothed) point $(\tilde\Psi_j, T_j)$ to the stack by the controller's recording rule.

    `"prediction_error"` first tests $\tilde\Psi_j\hat\Upsilon - T_j$ against the running scale (`PredictionErrorGate`);
    then (both rules) the relative novelty test and the $\sigma_{min}$ replacement of the shared stack.

    Returns:
        `(stack, gate, stored)`.
    """
    offer = jnp.asarray(done)
    if getattr(ctrl, "recording", "novelty") == "prediction_error":
        # One residual per finished point, against the estimate the controller holds now.
        gate, consistent = gate.test(psi @ estimate - target, ctrl.record_outlier_factor, ctrl.record_scale_rate, offer)
        offer = offer & consistent
    # Scale-free novelty ‖ψ_c − ψ_L‖/‖ψ_c‖ ≥ ε (spec §4.5) expressed in the shared stack's test
    # ‖ψ_c − ψ_L‖²/‖ψ_c‖ ≥ threshold, with threshold = ε²‖ψ_c‖.
    threshold = ctrl.record_threshold**2 * jnp.linalg.norm(jax.lax.stop_gradient(psi))
    stack, stored = jax.lax.cond(offer, lambda s: s.record(psi, target, threshold, True),
                                 lambda s: (s, jnp.asarray(False)), stack)
    return stack, gate, stored


def active_space_sample(ctrl, kind: str, adaptive_gain: bool, t, x, state: ActiveSpaceState):
    """One sample of the Chapter 3 controllers (module docstring); `kind` and `adaptive_gain` are static.

    Returns:
        `(u, state, diagnostics)`.
    """
    model = ctrl.model
    n, l, na = model.num_dof, model.num_passive, model.num_active
    dtype = x.dtype
    q, qdot = x[:n], x[n:]
    b0 = model.control_map(jnp.zeros((n,), dtype))

    # 1. Filter and smoother (one augmented filter: its first block is the causal KF).
    learning = kind != "none"
    start = learning & (state.step % ctrl.record_every == 0) & (t >= getattr(ctrl, "record_start", 0.0))
    begin = start & ~state.smoother.active
    smoother, done, smoothed, filtered = ctrl.estimator.smoother_update(state.smoother, q, qdot, jnp.asarray(start))
    qddot_hat = filtered[:, 2]
    point_u = state.pending_u
    oracle = getattr(ctrl, "acceleration_oracle", None)
    if oracle is not None:  # Theorem 4's exact accelerations (an oracle, `estimators.ExactAccelerations`), when enabled
        qddot_hat, smoothed, point_u = oracle.choose(q, qdot, state.u_prev, qddot_hat, smoothed, state.pending_u)
    stack, gate = state.stack, state.gate
    if learning:
        qs, qds, qdds = smoothed[:, 0], smoothed[:, 1], smoothed[:, 2]
        psi_j = _regressor(model, kind, qs, qds, qdds, point_u)
        target_j = qdds[l:] - b0 * point_u
        stack, gate, _ = offer_point(ctrl, stack, gate, psi_j, target_j, state.estimate, done)

    # 2. Error state, e = q_a^d − q_a (§3.4.2 B).
    ref, ref_dot, ref_ddot = ctrl.reference.derivatives(t, 2)
    e, edot = ref - q[l:], ref_dot - qdot[l:]
    zeta = jnp.concatenate([e, edot])

    # 3. Adaptive term with the previous applied input, or (exact U loop) its input-free part Yϑ̂ and B̂ = B0 + ΔB̂.
    exact_loop = getattr(ctrl, "u_loop", "previous") == "exact"
    if exact_loop:
        v_ad = _regressor(model, kind, q, qdot, qddot_hat, jnp.zeros_like(state.u_prev)) @ state.estimate
        b_hat = b0 + state.estimate[-na:]
        if oracle is not None:
            # With the oracle on, the loop is solved with this sample's exact accelerations: q̈(u) is affine in u and
            # Y linear in q̈, so v_ad(u) = Ψ(q, q̇, q̈(u), u)Υ̂ = v0 + G u (one active coordinate, checked at construction).
            def v_of_u(u_):
                return _regressor(model, kind, q, qdot, oracle.accelerations(q, qdot, u_), u_) @ state.estimate

            zero_u = jnp.zeros_like(state.u_prev)
            on = oracle.enabled > 0
            v_ad = jnp.where(on, v_of_u(zero_u), v_ad)
            b_hat = jnp.where(on, b0 + jnp.diagonal(jax.jacfwd(v_of_u)(zero_u)), b_hat)
        sign = jnp.sign(b0)
        b_lin = sign * jnp.maximum(sign * b_hat, EXACT_LOOP_GUARD * jnp.abs(b0))
    else:
        psi_hat = _regressor(model, kind, q, qdot, qddot_hat, state.u_prev)
        v_ad = psi_hat @ state.estimate
        b_lin = b0

    # 4. IRCLF row: R = K_r‖ζᵀPE‖ = (K_r/2)‖L_EV‖ (3.28), spec §10 item 20.
    clf = ctrl.clf
    V = clf.value(zeta)
    LFV, LEV = clf.lie_derivatives(zeta)
    Kr = state.robust_gain
    psi0, psi1 = rclf_row(LFV, LEV, V, clf.rate, robust_term_norm(LEV, 0.5 * Kr))

    # 5. QP (3.41): z = (h_rclf, h_cont, v_opt), 1 + 2 n_a variables and rows (spec §4.6 table).
    I = jnp.eye(na, dtype=dtype)
    zc = jnp.zeros((na, 1), dtype)
    H = 2.0 * jnp.diag(jnp.concatenate([jnp.reshape(ctrl.slack_weight, (1,)), jnp.broadcast_to(ctrl.bound_slack_weight, (na,)),
                                        jnp.ones((na,), dtype)]).astype(dtype))
    A = jnp.concatenate([
        jnp.concatenate([-jnp.ones((1, 1), dtype), jnp.zeros((1, na), dtype), psi1[None, :]], axis=1),
        jnp.concatenate([zc, -I, I], axis=1),
        jnp.concatenate([zc, -I, -I], axis=1),
    ])
    b = jnp.concatenate([-psi0[None], ref_ddot - v_ad - b_lin * ctrl.u_min, -ref_ddot + v_ad + b_lin * ctrl.u_max])
    solution = solve_qp(H, jnp.zeros((1 + 2 * na,), dtype), A, b, solver=ActiveSetQP(method=_QP_METHOD))
    h_rclf, v_opt = solution.z[0], solution.z[1 + na:]

    # 6. Control law (3.17) and saturation (3.3).
    u_star = (ref_ddot - v_opt - v_ad) / b_lin
    u = jnp.clip(u_star, ctrl.u_min, ctrl.u_max)
    if exact_loop:  # Ψ̂ with this sample's input: ξ̂ and the instantaneous CL term see the loop solved
        if oracle is not None:  # ... and, with the oracle on, this sample's exact accelerations under that input
            qddot_hat = jnp.where(oracle.enabled > 0, oracle.accelerations(q, qdot, u), qddot_hat)
        psi_hat = _regressor(model, kind, q, qdot, qddot_hat, u)
        v_ad = psi_hat @ state.estimate

    # 7. Adaptation: ζᵀPE = L_EV/2.
    zPE = 0.5 * LEV
    if adaptive_gain:
        Kr_new = ctrl.robust_gain.step(Kr, jnp.linalg.norm(zPE), ctrl.dt)
    else:
        Kr_new = Kr
    if learning:
        estimate_new = ctrl.learning.semi_implicit_step(state.estimate, psi_hat.T @ zPE, stack, ctrl.dt)
    else:
        estimate_new = state.estimate

    new_state = ActiveSpaceState(
        smoother=smoother, u_prev=u, estimate=estimate_new, robust_gain=Kr_new, stack=stack,
        pending_u=jnp.where(begin, u, state.pending_u), v_ad=v_ad, acceleration=qddot_hat,
        step=state.step + 1, gate=gate,
        regressor=model.augmented_regressor(q, qdot, qddot_hat, u if exact_loop else state.u_prev),
    )
    limit = jnp.maximum(jnp.abs(ctrl.u_min), jnp.abs(ctrl.u_max)).astype(dtype)
    diag = Diagnostics(
        tracking_error=e, tracking_error_rate=edot, lyapunov=V, v_opt=v_opt, slack=jnp.maximum(h_rclf, 0.0),
        qp_status=jnp.asarray(getattr(solution.status, "_value", solution.status), jnp.int32),
        barrier=jnp.zeros((0,), dtype), input_limit=limit,
    )
    return u, new_state, diag


class QPIRCLF(AbstractController):
    r"""The adaptive QP-IRCLF of Chapter 3 (3.17), (3.34), (3.39), (3.41).

    Attributes:
        reference: $q_a^d(t)$ (one component per active coordinate).
        model: The nominal plant: its regressor $Y$, $\vartheta_{nom}$ and $B_0$.
        clf: CARE CLF (3.23) with decay rate $\alpha_Q$ (see `error_state_clf`).
        robust_gain: The adaptive $K_r$ law (3.34)–(3.35).
        learning: CL gains $\eta_1$, $\eta_2$ on $\Upsilon = [\vartheta;\ \Delta B]$ (3.39).
        estimator: Kalman filter / fixed-point smoother on $[q,\dot q,\ddot q]$ (3.9), Remark 17.
        u_min, u_max: Input bounds $\underline u < \bar u$ of (3.41).
        slack_weight: $l_{rclf}$.
        bound_slack_weight: $l_{cont}$.
        dt: Control period (the laws' step).
        record_threshold: $\varepsilon_{rec}$ of the relative novelty test (spec §9 #17).
        record_outlier_factor: $\kappa$ of the `prediction_error` rule (a candidate passes with error $\le\kappa s$).
        record_scale_rate: $\lambda$ of the running error scale $s^2$ of that rule.
        record_start: No recording candidate before this time (s); 0 = from the first sample (spec §4.5).
        record_every: Samples between recording candidates (static).
        capacity: History-stack size $m$ (static).
        recording: `"novelty"` (Remark 16 as written) or `"prediction_error"` (module docstring) (static).
        u_loop: `"previous"` ($\hat U = \mathrm{diag}(u_{k-1})$, spec §9 #20) or `"exact"` (module docstring) (static).
        acceleration_oracle: None (default: the accelerations are the Kalman filter's / smoother's), or an
            `estimators.ExactAccelerations` ORACLE of the true plant, used where its `enabled` is 1: it exists to meet
            Theorem 4's hypothesis of exact accelerations in a check run, not for deployment. With `u_loop="exact"`
            (one active coordinate) the loop is solved with this sample's exact accelerations under its own input.
    """

    reference: AbstractReference
    model: AbstractUnderactuatedPlant
    clf: QuadraticCLF
    robust_gain: AdaptiveRobustGain
    learning: ConcurrentLearning
    estimator: KinematicKalmanFilter
    u_min: Float[Array, " na"] = eqx.field(converter=lambda a: jnp.atleast_1d(as_float(a)))
    u_max: Float[Array, " na"] = eqx.field(converter=lambda a: jnp.atleast_1d(as_float(a)))
    slack_weight: Float[Array, ""] = eqx.field(converter=as_float, default=10.0)
    bound_slack_weight: Float[Array, ""] = eqx.field(converter=as_float, default=1.0)
    dt: Float[Array, ""] = eqx.field(converter=as_float, default=1e-3)
    record_threshold: Float[Array, ""] = eqx.field(converter=as_float, default=0.1)
    record_outlier_factor: Float[Array, ""] = eqx.field(converter=as_float, default=4.0)
    record_scale_rate: Float[Array, ""] = eqx.field(converter=as_float, default=0.05)
    record_start: Float[Array, ""] = eqx.field(converter=as_float, default=0.0)
    record_every: int = eqx.field(static=True, default=10)
    capacity: int = eqx.field(static=True, default=31)
    recording: str = eqx.field(static=True, default="novelty")
    u_loop: str = eqx.field(static=True, default="previous")
    acceleration_oracle: ExactAccelerations | None = None

    def __check_init__(self):
        check_controller_sizes("QPIRCLF", reference=self.reference, outputs=getattr(self.model, "num_active", None))
        check_common("QPIRCLF", self.model, self.clf, self.reference, self.u_min, self.u_max, self.slack_weight,
                     self.bound_slack_weight, self.dt)
        check_recording("QPIRCLF", self.recording, self.record_outlier_factor, self.record_scale_rate)
        if self.u_loop not in U_LOOPS:
            raise ValueError(f"QPIRCLF.u_loop must be one of {U_LOOPS}, got {self.u_loop!r}.")
        if self.acceleration_oracle is not None and not isinstance(self.acceleration_oracle, ExactAccelerations):
            raise ValueError("QPIRCLF.acceleration_oracle must be None or an estimators.ExactAccelerations, "
                             f"got {type(self.acceleration_oracle).__name__}.")
        if self.acceleration_oracle is not None and self.u_loop == "exact" and self.model.num_active != 1:
            raise ValueError("QPIRCLF.acceleration_oracle with u_loop = 'exact' solves the loop for one active coordinate; "
                             f"got num_active = {self.model.num_active} (use u_loop = 'previous').")
        p = self.model.parameters().shape[0] + self.model.num_active
        for name in ("eta_instant", "eta_history"):
            if getattr(self.learning, name).shape not in ((), (p,)):
                raise ValueError(f"QPIRCLF.learning.{name} must be a scalar or have shape ({p},) (r + n_a), "
                                 f"got {getattr(self.learning, name).shape}.")

    def init(self, t0, x0):
        r"""$\hat\Upsilon(0) = [\vartheta_{nom};\ 0]$ (spec §9 #19), $K_r(0)$, empty stack."""
        theta = self.model.parameters()
        estimate0 = jnp.concatenate([theta, jnp.zeros((self.model.num_active,), theta.dtype)])
        return initial_state(self, t0, x0, estimate0, self.robust_gain.initial,
                             (self.model.num_active, estimate0.shape[0]))

    def sample(self, t, x, continuous, discrete):
        """Spec §4.7 steps 1–8."""
        return active_space_sample(self, "augmented", True, t, x, discrete)
