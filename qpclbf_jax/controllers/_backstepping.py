r"""Chapter 4: 2n-step RBF-network backstepping with a TVRCLF and a TVRZCBF in one QP (4.9)–(4.67).

For an $n$-DoF, one-DoA plant with a diagonal inertia matrix (class (4.1)), the strict-feedback form (4.2)–(4.4) is
built from the nominal model (`StrictFeedbackModel`), and the virtual inputs are generated for any $n$ (spec §3):

$$z^d_{s+1} = \dot z^d_{s,k} - [s\ \text{even}]\,f_{k,s/2}(z) - \hat f_s(z) - k_se_s - k_{rs}\tanh(e_s/a_s),\qquad s =
1,\dots,2n-1,$$

with $e_s = z_s - z^d_s$, $z^d_1 = z^d_1(t)$, $\hat f_1 \equiv 0$. This single line is (4.11), (4.15), (4.20), (4.25) and (4.29).
The network $\hat f_s$ of step $s \ge 2$ approximates the thesis's $f_{un,1}$ ($s = 2$), $f_{un,n+s-2}$ ($3 \le s \le 2n-2$),
$f_{un,3n-3}$ ($s = 2n-1$) and $f_{un,3n-2}$ ($s = 2n$): one network per step.

**Known and unknown parts** (spec §3.2, normative): every $z^d_s$ is a known function of $(z, t, \theta)$ and

$$\dot z^d_{s,k} = \frac{\partial z^d_s}{\partial t} + \frac{\partial z^d_s}{\partial z}f_{nom}(z, u) + \frac{\partial
z^d_s}{\partial\theta}\Lambda(z,t,\theta),$$

computed *exactly* by one `jax.jvp` of the (nested) function $z^d_s$; the nesting is the recursion itself. The
unknown part $\dot z^d_{s,u} = \sum_j \partial z^d_s/\partial z_{2j}\,(f_{un,j} + d_{mj})$ is another JVP, with the
acceleration residual $r_j = \ddot q_j - \ddot q_{nom,j}$ as tangent; it gives the `cl_targets="kf_residual"` variant of
the CL targets. The default is (4.53) as the thesis states it: $f_{un,l} = \hat{\dot e}_{s,l} + \nu_{s,l}$, with
$\hat{\dot e}_{s,l}$ from a fixed-point smoother of the recorded error signal $e_s$ (`SignalSmoother`, $N_s$ samples of
look-ahead; one pending candidate per network) and $\nu_{s,l}$ (`target_offsets`) computed at $t_l$.

**Weights' projection (a repair, beyond the thesis):** with `weight_bound` set, the rate of (4.51) is projected by (4.7),
$\dot{\hat P}_s = \mathrm{Proj}(\hat P_s, \cdot)$, in the law *and* in its feed-forward $\Lambda$, so the networks (and
their slopes in $z$) stay bounded. Without it the networks chase the lumps' disturbance content (gain x $d(t)$, not a
function of $z$) and the flexible joint loses the loop (the scenario's notes).

**Last step** (spec §3.3): $z^d_{2n}$ depends on $z_{2n}$ through the $-z_{2i+1}$ term of $f_{k,i}$, so $\dot z^d_{2n,k} = A_0 +
\beta b_0u_n$
and (4.34) is solved exactly, $u_n = (c_0 + v_{opt})/b_{eff}$, $b_{eff} = b_0(1-\beta)$; `last_step="literal"` evaluates (4.34) at
$u_n = 0$.

**QP** (4.66) in $U = (\rho_r, \rho_c, v_{opt})$ on the shared core (`solve_qp`, `ActiveSetQP`): the TVRCLF row (4.42),
the two TVRZCBF rows (4.62)–(4.63) with the Kalman-filter disturbance estimate (4.61), and the relaxed torque bounds.

All adaptive states ($k_{ri}$ and the weights $\hat P_f$) are discrete: they change at the samples (spec §0), $k_{ri}$ by
a forward-Euler step of (4.46) and $\hat P_f$ by the linearly implicit step of (4.51) (spec §6, stiffness).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from .._misc import as_float
from .._validation import check_controller_sizes
from ..estimators import KinematicKalmanFilter
from ..estimators._kalman import KalmanState, SignalSmoother, SmootherState
from ..laws import HistoryStack
from ..laws._projection import projection
from ..plants._underactuated import AbstractUnderactuatedPlant
from ..qp import ActiveSetQP, solve_qp
from ..sim._signals import AbstractReference
from ._base import AbstractController, Diagnostics


# --------------------------------------------------------------------------------------------- state orderings
def to_z(x: Float[Array, " 2n"]) -> Float[Array, " 2n"]:
    r"""Chapter 4's $z = [q_1,\dot q_1,\dots,q_n,\dot q_n]$ from the library's $x = [q;\dot q]$."""
    n = x.shape[-1] // 2
    return jnp.stack([x[..., :n], x[..., n:]], axis=-1).reshape(x.shape)


def to_x(z: Float[Array, " 2n"]) -> Float[Array, " 2n"]:
    r"""$x = [q;\dot q]$ from $z$."""
    return jnp.concatenate([z[..., 0::2], z[..., 1::2]], axis=-1)


def _check_diagonal_inertia(owner, model):
    if not isinstance(model, AbstractUnderactuatedPlant):
        raise ValueError(f"{owner}.model must be an AbstractUnderactuatedPlant, got {type(model).__name__}.")
    if model.num_active != 1:
        raise ValueError(f"{owner}.model must have one actuated coordinate (class (4.1)), got {model.num_active}.")
    leaves = jax.tree_util.tree_leaves(model)
    if any(isinstance(leaf, jax.core.Tracer) for leaf in leaves):
        return
    n = model.num_dof
    for q in (np.zeros(n), np.linspace(-0.7, 0.9, n)):
        M = np.asarray(model.mass_matrix(jnp.asarray(q)))
        if np.max(np.abs(M - np.diag(np.diagonal(M)))) > 1e-12 * np.max(np.abs(M)):
            raise ValueError(
                f"{owner}.model must have a diagonal inertia matrix (class (4.1)); M(q) at q = {q.tolist()} is {M.tolist()}."
            )


class StrictFeedbackModel(eqx.Module):
    r"""The strict-feedback form (4.2)–(4.4) of a nominal diagonal-inertia plant.

    $f_{k,i}(z) = \ddot q_{nom,i}(z, u=0) - z_{2i+1}$ for $i < n$, $f_{k,n} = \ddot q_{nom,n}(z, 0)$, $b_0 = 1/\hat m_{nn}$ (4.3);
    the nominal field $f_{nom}(z, u)$ is (4.2) with $f_{un} = 0$, $d = 0$, i.e. the nominal plant in $z$ coordinates.

    Attributes:
        plant: The nominal model (its parameter values are the controller's knowledge).
    """

    plant: AbstractUnderactuatedPlant

    def __check_init__(self):
        _check_diagonal_inertia("StrictFeedbackModel", self.plant)

    @property
    def num_dof(self) -> int:
        """$n$."""
        return self.plant.num_dof

    def nominal_accelerations(self, z, u_n):
        r"""$\ddot q_{nom}(z, u_n)$, with $d = 0$."""
        n = self.num_dof
        q, qdot = z[0::2], z[1::2]
        return self.plant.accelerations(q, qdot, jnp.reshape(u_n, (1,)).astype(z.dtype), jnp.zeros((n,), z.dtype))

    def nominal_field(self, z, u_n):
        r"""$f_{nom}(z, u_n)$ (spec §3.2)."""
        qddot = self.nominal_accelerations(z, u_n)
        return jnp.stack([z[1::2], qddot.astype(z.dtype)], axis=-1).reshape(z.shape)

    def known_functions(self, z) -> Float[Array, " n"]:
        r"""$[f_{k,1}, \dots, f_{k,n}]$ (4.3)."""
        qddot = self.nominal_accelerations(z, jnp.zeros((), z.dtype))
        shift = jnp.concatenate([z[2::2], jnp.zeros((1,), z.dtype)])  # z_{2i+1} = q_{i+1}, none for i = n
        return qddot - shift

    def input_gain(self) -> Float[Array, ""]:
        r"""$b_0 = 1/\hat m_{nn}$."""
        return 1.0 / jnp.diagonal(self.plant.mass_matrix(jnp.zeros((self.num_dof,))))[-1]


# --------------------------------------------------------------------------------------------- networks
class RBFNetworks(eqx.Module):
    r"""One Gaussian RBF network per backstepping step $s = 2..2n$ (4.47)–(4.50).

    $\hat f_s(z) = \hat P_s^T\Phi_s(z)$, $\Phi_s = [b_w,\ \exp(-\lVert\bar z_s - c_{s,i}\rVert^2/\eta^2)]$ with the squared norm
    (spec §16 item 3) and $\bar z$ the state scaled by the box half-widths. The networks of steps $s \le 2n-2$ ignore
    $z_{2n}$ (requirement R1, spec §3.2): that input is masked to 0 and so are its centre coordinates.

    Attributes:
        centres: $(2n-1, n_f, 2n)$ in scaled coordinates.
        half_widths: Box half-widths per state, $(2n,)$.
        width: $\eta$.
        bias: $b_w$.
    """

    centres: Float[Array, "k nf d"] = eqx.field(converter=as_float)
    half_widths: Float[Array, " d"] = eqx.field(converter=as_float)
    width: Float[Array, ""] = eqx.field(converter=as_float, default=1.0)
    bias: Float[Array, ""] = eqx.field(converter=as_float, default=1.0)

    @property
    def num_features(self) -> int:
        """$n_f + 1$."""
        return self.centres.shape[1] + 1

    def input_mask(self) -> Float[Array, "k d"]:
        r"""1 where network $s$ reads the state entry, 0 for $z_{2n}$ at steps $s \le 2n-2$ (R1)."""
        k, _, d = self.centres.shape
        mask = np.ones((k, d))
        mask[: max(k - 2, 0), d - 1] = 0.0
        return jnp.asarray(mask)

    def feature(self, index: int, z) -> Float[Array, " nf1"]:
        r"""$\Phi_s(z)$ of network `index` $= s - 2$ only (cheaper inside the nested JVPs)."""
        zbar = self.input_mask()[index] * z / self.half_widths
        gauss = jnp.exp(-jnp.sum((zbar[None, :] - self.centres[index]) ** 2, axis=-1) / self.width**2)
        return jnp.concatenate([jnp.reshape(self.bias, (1,)).astype(gauss.dtype), gauss])

    def features(self, z) -> Float[Array, "k nf1"]:
        r"""$\Phi_s(z)$ for every network, shape $(2n-1, n_f+1)$."""
        zbar = self.input_mask() * (z / self.half_widths)[None, :]
        sq = jnp.sum((zbar[:, None, :] - self.centres) ** 2, axis=-1)
        gauss = jnp.exp(-sq / self.width**2)
        return jnp.concatenate([jnp.broadcast_to(self.bias, (gauss.shape[0], 1)).astype(gauss.dtype), gauss], axis=1)


def random_networks(key, n: int, num_nodes: int, half_widths, width=1.0, bias=1.0) -> RBFNetworks:
    """Centres uniform in the scaled box $[-1, 1]^{2n}$ (Remark 22, spec §15 #12), masked per R1."""
    centres = jax.random.uniform(key, (2 * n - 1, num_nodes, 2 * n), minval=-1.0, maxval=1.0)
    nets = RBFNetworks(centres=centres, half_widths=jnp.asarray(half_widths, float), width=width, bias=bias)
    return eqx.tree_at(lambda m: m.centres, nets, nets.centres * nets.input_mask()[:, None, :])


# --------------------------------------------------------------------------------------------- states
class AdaptiveParameters(eqx.Module):
    r"""$\theta = (k_{r,1..2n},\ \hat P_{f,s})$ (spec §0): the adaptive states the virtual inputs depend on."""

    robust_gains: Float[Array, " m"]
    weights: Float[Array, "k nf1"]


class PendingPoints(eqx.Module):
    r"""One recording candidate per network waiting for its smoothed $\hat{\dot e}_{s,l}$ (4.53).

    Attributes:
        smoother: `SmootherState` per network (leading axis $2n-1$): the fixed-point smoother of $e_s(t)$.
        features: $\Phi_s(z_l)$ of the pending point.
        offsets: $\nu_{s,l}$ of (4.53), computed at $t_l$.
    """

    smoother: SmootherState
    features: Float[Array, "k nf1"]
    offsets: Float[Array, " k"]


class BacksteppingState(eqx.Module):
    r"""Discrete state of the proposed controller (all of it changes at the samples).

    Attributes:
        theta: The adaptive parameters at this sample.
        filter: Kalman filter (4.61) on every coordinate ($\hat{\ddot q}$).
        stacks: One `HistoryStack` per network (leading axis $2n-1$).
        u_prev: The torque applied on the previous interval.
        errors: $e_1..e_{2n}$ at this sample.
        estimates: $\hat f_s(z)$ at this sample, $s = 2..2n$.
        targets: The KF-residual CL targets of this sample, $s = 2..2n$ (the stored ones with `cl_targets="kf_residual"`;
            a diagnostic with the smoother targets).
        pending: The candidates waiting for their smoothed targets (`cl_targets="smoother"`).
        smoothed_targets: $\hat{\dot e}_{s,l|l+N_s} + \nu_{s,l}$ of the candidates finalised at this sample, else 0.
        finalised: Which networks finalised a candidate at this sample (offered to the stack).
        barrier_gain: $K_b(h_1), K_b(h_2)$ (4.63).
        disturbance_estimate: $\hat D$ (4.61).
        beta: $\partial z^d_{2n}/\partial z_{2n}$ (spec §3.3).
    """

    theta: AdaptiveParameters
    filter: KalmanState
    stacks: HistoryStack
    u_prev: Float[Array, ""]
    errors: Float[Array, " m"]
    estimates: Float[Array, " k"]
    targets: Float[Array, " k"]
    pending: PendingPoints
    smoothed_targets: Float[Array, " k"]
    finalised: Bool[Array, " k"]
    barrier_gain: Float[Array, " 2"]
    disturbance_estimate: Float[Array, ""]
    beta: Float[Array, ""]


def kernel_barrier_gain(h, Kb0, rho):
    r"""$K_b(h) = K_{b0}(1 - e^{-h^2/(2\rho^2)})$ (4.63)."""
    return Kb0 * (1.0 - jnp.exp(-(h**2) / (2.0 * rho**2)))


def _status_int(status):
    return jnp.asarray(getattr(status, "_value", status), jnp.int32)


def three_variable_qp(weights, rows_A, rows_b, solver):
    r"""$\min \sum_i w_iU_i^2$ s.t. $AU \le b$ on the QP core; returns the `QPSolution`."""
    H = jnp.diag(2.0 * weights)
    return solve_qp(H, jnp.zeros_like(weights), rows_A, rows_b, solver=solver)


# --------------------------------------------------------------------------------------------- controller
class BacksteppingTVRQP(AbstractController):
    r"""The proposed controller of Chapter 4 (Theorem 6): backstepping + RBF-CL + TVRCLF + TVRZCBF in the QP (4.66).

    Attributes (every number is a traced leaf: vmappable and differentiable):
        reference: $z_1^d(t)$ ($C^{2n}$ by forward-mode AD of `reference.value`; Assumption 7).
        model: `StrictFeedbackModel` of the nominal plant.
        networks: `RBFNetworks`, or None for $\hat f \equiv 0$ (robust gains only, as the spec §14 prototype).
        estimator: `KinematicKalmanFilter` for $\hat{\ddot q}$ (4.61).
        gains: $k_1..k_{2n-1}$ (4.11)–(4.29).
        clf_rate: $\lambda$ of the TVRCLF (4.42).
        widths: $a_1..a_{2n}$.
        gain_rates, gain_leakage: $l_i$, $\sigma_i$ of (4.46).
        gain_bound, gain_tolerance: $k_{r,\max}$, $\nu$ of the projection (4.7).
        gain_init: $k_{ri}(0)$.
        adaptation_gain: $\Gamma_f^{-1}$ (scalar times $I$), leakage: $\sigma_f$ (4.51).
        barrier_lower, barrier_upper: the box on $z_{2n-1} = q_n$ (4.55)–(4.56).
        alpha_hdot, alpha_h: CBF coefficients of $\dot h$ and $h$ (spec §16 item 6).
        Kb0, rho: kernel barrier gain (4.63).
        clf_slack_weight, torque_slack_weight: $\sigma_r$, $\sigma_c$ (4.66); u_max: $\bar u_n$.
        dt: control period (the laws are stepped at the samples).
        capacity, record_every, record_threshold: CL stack size $m$, offer period (samples) and novelty $\varepsilon$.
        enforce_barriers: add the TVRZCBF rows (static).
        last_step: `"exact"` (spec §3.3, default) or `"literal"` (static).
        cl_targets: `"smoother"` (default, (4.53): $\hat{\dot e}_{s,l}$ of the recorded error signal by a fixed-point smoother,
            plus $\nu_{s,l}$) or `"kf_residual"` (the causal identity $[s$ even$]r_{s/2} - \dot z^d_{s,u}$ with the KF
            acceleration residual $r$, available at once) (static).
        target_jerk, target_noise_std, target_lag: $q_j$ (per network), $\sigma_e$ and $N_s$ of the smoother (spec §6 [P]).
        weight_feedforward: feed the weights' rates forward into $\dot z^d_{s,k}$ (spec §3.2; False is an ablation).
        weight_bound, weight_tolerance: the repair: $\lVert\hat P_s\rVert$ bounded by the projection (4.7) (one bound per
            network, or None for the thesis's unbounded law (4.51)).
        solver: the QP core's solver.
    """

    reference: AbstractReference
    model: StrictFeedbackModel
    networks: RBFNetworks | None
    estimator: KinematicKalmanFilter
    gains: Float[Array, " m1"] = eqx.field(converter=as_float)
    clf_rate: Float[Array, ""] = eqx.field(converter=as_float)
    widths: Float[Array, " m"] = eqx.field(converter=as_float)
    gain_rates: Float[Array, " m"] = eqx.field(converter=as_float)
    gain_leakage: Float[Array, " m"] = eqx.field(converter=as_float)
    gain_bound: Float[Array, ""] = eqx.field(converter=as_float, default=50.0)
    gain_tolerance: Float[Array, ""] = eqx.field(converter=as_float, default=0.1)
    gain_init: Float[Array, ""] = eqx.field(converter=as_float, default=0.0)
    adaptation_gain: Float[Array, ""] = eqx.field(converter=as_float, default=10.0)
    leakage: Float[Array, ""] = eqx.field(converter=as_float, default=1e-3)
    barrier_lower: Float[Array, ""] = eqx.field(converter=as_float, default=-2 * np.pi / 5)
    barrier_upper: Float[Array, ""] = eqx.field(converter=as_float, default=2 * np.pi / 5)
    alpha_hdot: Float[Array, ""] = eqx.field(converter=as_float, default=20.0)
    alpha_h: Float[Array, ""] = eqx.field(converter=as_float, default=100.0)
    Kb0: Float[Array, ""] = eqx.field(converter=as_float, default=2.0)
    rho: Float[Array, ""] = eqx.field(converter=as_float, default=0.05)
    clf_slack_weight: Float[Array, ""] = eqx.field(converter=as_float, default=100.0)
    torque_slack_weight: Float[Array, ""] = eqx.field(converter=as_float, default=1e4)
    u_max: Float[Array, ""] = eqx.field(converter=as_float, default=1000.0)
    dt: Float[Array, ""] = eqx.field(converter=as_float, default=1e-3)
    capacity: int = eqx.field(static=True, default=30)
    record_every: int = eqx.field(static=True, default=10)
    record_threshold: Float[Array, ""] = eqx.field(converter=as_float, default=0.1)
    enforce_barriers: bool = eqx.field(static=True, default=True)
    last_step: str = eqx.field(static=True, default="exact")
    cl_targets: str = eqx.field(static=True, default="smoother")
    target_jerk: Float[Array, " k"] = eqx.field(converter=as_float, default=100.0)
    target_noise_std: Float[Array, ""] = eqx.field(converter=as_float, default=1e-4)
    target_lag: int = eqx.field(static=True, default=50)
    weight_feedforward: bool = eqx.field(static=True, default=True)
    weight_bound: Float[Array, " k"] | None = eqx.field(converter=lambda v: None if v is None else as_float(v), default=None)
    weight_tolerance: Float[Array, ""] = eqx.field(converter=as_float, default=0.1)
    # A factory, not an instance: an array built at import would start JAX's backend then (fixing its device count
    # and dtype before the user's `jax.config`/`XLA_FLAGS` settings).
    solver: ActiveSetQP = eqx.field(default_factory=lambda: ActiveSetQP(relax_weight=1e6))

    def __check_init__(self):
        owner = "BacksteppingTVRQP"
        if not isinstance(self.model, StrictFeedbackModel):
            raise ValueError(f"{owner}.model must be a StrictFeedbackModel, got {type(self.model).__name__}.")
        check_controller_sizes(owner, reference=self.reference, outputs=1)
        n = self.model.num_dof
        for name, shape in (("gains", (2 * n - 1,)), ("widths", (2 * n,)), ("gain_rates", (2 * n,)), ("gain_leakage", (2 * n,))):
            if jnp.shape(getattr(self, name)) != shape:
                raise ValueError(f"{owner}.{name} must have shape {shape} for n = {n}, got {jnp.shape(getattr(self, name))}.")
        if self.networks is not None and self.networks.centres.shape[0::2] != (2 * n - 1, 2 * n):
            raise ValueError(
                f"{owner}.networks.centres must have shape ({2 * n - 1}, n_f, {2 * n}), got {self.networks.centres.shape}."
            )
        if self.cl_targets not in ("smoother", "kf_residual"):
            raise ValueError(f"{owner}.cl_targets must be 'smoother' or 'kf_residual', got {self.cl_targets!r}.")
        if not isinstance(self.target_lag, int) or self.target_lag < 1:
            raise ValueError(f"{owner}.target_lag must be an int >= 1, got {self.target_lag!r}.")
        if self.last_step not in ("exact", "literal"):
            raise ValueError(f"{owner}.last_step must be 'exact' or 'literal', got {self.last_step!r}.")
        if (
            not isinstance(self.capacity, int)
            or self.capacity < 1
            or not isinstance(self.record_every, int)
            or self.record_every < 1
        ):
            raise ValueError(
                f"{owner}.capacity and record_every must be ints >= 1, got {self.capacity!r}, {self.record_every!r}."
            )
        try:
            positive = (
                "gains",
                "clf_rate",
                "widths",
                "gain_rates",
                "gain_bound",
                "gain_tolerance",
                "adaptation_gain",
                "alpha_hdot",
                "alpha_h",
                "Kb0",
                "rho",
                "clf_slack_weight",
                "torque_slack_weight",
                "u_max",
                "dt",
            )
            for name in positive:
                if not bool(jnp.all(getattr(self, name) > 0)):
                    raise ValueError(f"{owner}.{name} must be > 0, got {getattr(self, name)}.")
            for name in ("gain_leakage", "leakage", "gain_init"):
                if not bool(jnp.all(getattr(self, name) >= 0)):
                    raise ValueError(f"{owner}.{name} must be >= 0, got {getattr(self, name)}.")
            if not float(self.gain_init) <= float(self.gain_bound):
                raise ValueError(
                    f"{owner}.gain_init must be <= gain_bound = {float(self.gain_bound)} (4.7), got {float(self.gain_init)}."
                )
            if not float(self.barrier_upper) > float(self.barrier_lower):
                raise ValueError(
                    f"{owner}.barrier_upper must be > barrier_lower = {float(self.barrier_lower)}, "
                    f"got {float(self.barrier_upper)}."
                )
            # Real negative roots of s^2 + alpha_hdot s + alpha_h (spec §8 [P]: forward invariance).
            if float(self.alpha_hdot) ** 2 < 4 * float(self.alpha_h):
                raise ValueError(
                    f"{owner}.alpha_hdot^2 must be >= 4 alpha_h (real CBF roots, spec §8), got "
                    f"{float(self.alpha_hdot)}^2 < 4 * {float(self.alpha_h)}."
                )
        except TypeError:  # traced gains (vmap/grad): checked where they are concrete
            pass

    # ------------------------------------------------------------------ sizes
    @property
    def num_dof(self) -> int:
        """$n$."""
        return self.model.num_dof

    @property
    def gain_ultimate_bound(self) -> Float[Array, ""]:
        r"""$k_{r,\max}\sqrt{1+\nu}$: the projection's invariant bound (Def. 16 (i))."""
        return self.gain_bound * jnp.sqrt(1.0 + self.gain_tolerance)

    def _num_features(self) -> int:
        return 1 if self.networks is None else self.networks.num_features

    # ------------------------------------------------------------------ the generated backstepping
    def _features(self, z):
        if self.networks is None:
            return jnp.zeros((2 * self.num_dof - 1, 1), z.dtype)
        return self.networks.features(z)

    def _estimate(self, s, z, theta):
        r"""$\hat f_s(z)$, $s = 2..2n$ (0 for $s = 1$ or without networks)."""
        if s < 2 or self.networks is None:
            return jnp.zeros((), z.dtype)
        return theta.weights[s - 2] @ self.networks.feature(s - 2, z)

    def _laws(self, z, t, theta, errors, moments, upto: int):
        r"""$\Lambda(z, t, \theta)$: (4.46) and (4.51) for the steps $s \le$ `upto`, zero for the others.

        The virtual input $z^d_{s+1}$ depends only on $k_{r,1..s}$ and $\hat P_{2..s}$, whose laws need $e_1..e_s$: so the
        recursion never needs the rate of a parameter from a later step (no circularity). `moments` $= (H_s, b_s)$ with
        $H_s = \sum_l\Phi_l\Phi_l^T$, $b_s = \sum_l\Phi_ly_l$ over the stack, so the CL sum of (4.51) is $b_s - H_s\hat P_s$.
        """
        m = 2 * self.num_dof
        steps = np.arange(1, m + 1)
        e = jnp.stack(errors + [jnp.zeros((), z.dtype)] * (m - len(errors)))
        y = e * jnp.tanh(e / self.widths)
        proj = jax.vmap(projection, in_axes=(0, 0, None, None))(theta.robust_gains, y, self.gain_bound, self.gain_tolerance)
        kr_rate = jnp.where(steps <= upto, self.gain_rates * (proj - self.gain_leakage * theta.robust_gains), 0.0)
        if self.networks is None:
            return AdaptiveParameters(kr_rate, jnp.zeros_like(theta.weights))
        H, b = moments
        rows = []
        for s in range(2, m + 1):
            if s > upto:
                rows.append(jnp.zeros_like(theta.weights[s - 2]))
                continue
            w = theta.weights[s - 2]
            phi = self.networks.feature(s - 2, z)
            rate = self.adaptation_gain * (phi * e[s - 1] + b[s - 2] - H[s - 2] @ w - self.leakage * w)
            rows.append(self._project_weight_rate(s - 2, w, rate))
        rates = jnp.stack(rows)
        if not self.weight_feedforward:  # ablation: z^d treats the weights as constants (their rates not fed forward)
            rates = jnp.zeros_like(rates)
        return AdaptiveParameters(kr_rate, rates)

    def _weight_bounds(self):
        k = 2 * self.num_dof - 1
        return jnp.broadcast_to(self.weight_bound, (k,))

    def _project_weight_rate(self, index, w, rate):
        r"""$\mathrm{Proj}(\hat P_s, \dot{\hat P}_s)$ (4.7) with the bound `weight_bound` (the repair), else the rate itself."""
        if self.weight_bound is None:
            return rate
        return projection(w, rate, self._weight_bounds()[index], self.weight_tolerance)

    def weight_step(self, weights, phi, e_net, moments):
        r"""One sample of (4.51) for every network: the linearly implicit step (spec §6), then the projection (4.7).

        With `weight_bound` set, the step's increment is projected as a rate, $\hat P^+ = \hat P + \Delta t\,
        \mathrm{Proj}(\hat P, (\hat P_{impl} - \hat P)/\Delta t)$, and the result is scaled radially back onto the
        invariant ball $\lVert\hat P
Vert \le \hat P_{max}\sqrt{1+
u}$ where a finite step would leave it (property (i)
        of Def. 16 holds for the continuous law; this is its sampled counterpart).
        """

        def implicit(w, f, e, info, b, bound):
            # (I + dt G (H + sigma I)) w+ = w + dt G (Phi e + sum Phi_l y_l): exact for the stiff CL part (spec §6).
            eye = jnp.eye(w.shape[0], dtype=w.dtype)
            rhs = w + self.dt * self.adaptation_gain * (f * e + b)
            w_new = jnp.linalg.solve(eye + self.dt * self.adaptation_gain * (info + self.leakage * eye), rhs)
            if self.weight_bound is None:
                return w_new
            w_new = w + self.dt * projection(w, (w_new - w) / self.dt, bound, self.weight_tolerance)
            radius = bound * jnp.sqrt(1.0 + self.weight_tolerance)
            norm = jnp.sqrt(jnp.sum(w_new**2))
            return w_new * jnp.minimum(1.0, radius / jnp.where(norm > 0, norm, 1.0))

        bounds = jnp.ones((weights.shape[0],), weights.dtype) if self.weight_bound is None else self._weight_bounds()
        return jax.vmap(implicit)(weights, phi, e_net, *moments, bounds)

    @staticmethod
    def cl_moments(stacks):
        r"""$(H_s, b_s)$ of every stack: $\sum_l\Phi_l\Phi_l^T$ and $\sum_l\Phi_ly_l$ over the stored points."""
        H = jax.vmap(lambda st: st.information())(stacks)
        b = jax.vmap(lambda st: jnp.einsum("mr,m->r", st.regressors[:, 0, :], jnp.where(st.mask, st.targets[:, 0], 0.0)))(stacks)
        return H, b

    def virtual_input_functions(self, moments, count: int | None = None):
        r"""`([z^d_1, ..., z^d_count], errors_upto)`, generated for this $n$ (spec §3.1–3.2); `count` defaults to $2n$.

        Each $z^d_{s+1}$ is a function `(z, t, theta) -> scalar` containing one JVP of $z^d_s$ (the exact $\dot z^d_{s,k}$);
        the nesting depth is $2n-1$ at the last step. `errors_upto(k)(z, t, theta)` returns $[e_1..e_k]$.
        """
        count = 2 * self.num_dof if count is None else count
        fns = [lambda z, t, th: self.reference.value(t)[0].astype(z.dtype)]

        def errors_upto(k):
            def errors(z, t, th):
                return [z[j] - fns[j](z, t, th) for j in range(k)]

            return errors

        for s in range(1, count):
            prev = fns[s - 1]

            def zd_next(z, t, th, s=s, prev=prev):
                e_s = z[s - 1] - prev(z, t, th)
                known_rate = self.known_rate(prev, z, t, th, moments, s - 1, jnp.zeros((), z.dtype))
                fk = self.model.known_functions(z)[s // 2 - 1] if s % 2 == 0 else 0.0
                return (
                    known_rate
                    - fk
                    - self._estimate(s, z, th)
                    - self.gains[s - 1] * e_s
                    - th.robust_gains[s - 1] * jnp.tanh(e_s / self.widths[s - 1])
                )

            fns.append(zd_next)
        return fns, errors_upto

    def known_rate(self, zd, z, t, theta, moments, upto, u_n):
        r"""$\dot z^d_{s,k}$ along $f_{nom}(z, u_n)$, $\partial_t$ and $\Lambda$ (one exact JVP, spec §3.2).

        `upto` is the last step whose parameters `zd` depends on: their laws need $e_1..e_{upto}$.
        """
        if upto == 0:
            errors = []
        else:
            errors = self.virtual_input_functions(moments, upto)[1](upto)(z, t, theta)
        rates = self._laws(z, t, theta, errors, moments, upto)
        tangent = (self.model.nominal_field(z, u_n), jnp.ones_like(t), rates)
        return jax.jvp(zd, (z, t, theta), tangent)[1]

    def unknown_rates(self, fns, z, t, theta, residual):
        r"""$\dot z^d_{s,u} = \sum_j \partial z^d_s/\partial z_{2j}\,r_j$ for $s = 1..2n$ (spec §3.2).

        $r$ is the acceleration residual $\ddot q - \ddot q_{nom}$ ($= f_{un} + d_m$).
        """
        tangent_z = jnp.stack([jnp.zeros_like(residual), residual], axis=-1).reshape(z.shape)
        zero_theta = jax.tree_util.tree_map(jnp.zeros_like, theta)
        return jnp.stack([jax.jvp(f, (z, t, theta), (tangent_z, jnp.zeros_like(t), zero_theta))[1] for f in fns])

    def residual_targets(self, fns, z, t, theta, residual):
        r"""Targets of (4.53) for the networks $s = 2..2n$.

        $[s$ even$]\,r_{s/2} - \dot z^d_{s,u}$ (spec §6), with $r$ the acceleration residual.
        """
        m = 2 * self.num_dof
        zd_u = self.unknown_rates(fns, z, t, theta, residual)
        own = jnp.stack([residual[s // 2 - 1] if s % 2 == 0 else jnp.zeros((), z.dtype) for s in range(2, m + 1)])
        return own - zd_u[1:]

    def target_offsets(self, fns, z, t, theta, moments, u_n, last_known_rate):
        r"""$\nu_{s}$ of (4.53) at this sample, $s = 2..2n$ (spec §6 table).

        $\nu_s = \dot z^d_{s,k} - z_{s+1} - [s\ \text{even}]\,f_{k,s/2}(z)$ for $s < 2n$ and
        $\nu_{2n} = \dot z^d_{2n,k}(u_n) - f_{k,n}(z) - b_0u_n$ at the applied $u_n$ (`last_known_rate` $= A_0 + \beta b_0u_n$).
        Then $\dot e_s + \nu_s$ is the step's lump plus its disturbance, $f_{un,\cdot} (+ d_m)$, exactly.
        """
        m = 2 * self.num_dof
        fk = self.model.known_functions(z)
        b0 = self.model.input_gain().astype(z.dtype)
        out = []
        for s in range(2, m):
            rate = self.known_rate(fns[s - 1], z, t, theta, moments, s - 1, jnp.zeros((), z.dtype))
            out.append(rate - z[s] - (fk[s // 2 - 1] if s % 2 == 0 else 0.0))
        out.append(last_known_rate - fk[-1] - b0 * u_n)
        return jnp.stack(out)

    def _target_smoother_update(self, pending_smoother, signals, start):
        k = signals.shape[0]
        jerk = jnp.broadcast_to(self.target_jerk, (k,))

        def one(q, st, y, go):
            return SignalSmoother(self.dt, q, self.target_noise_std, lag=self.target_lag).update(st, y, go)

        return jax.vmap(one)(jerk, pending_smoother, signals, start)

    def gain_step(self, gains, errors):
        r"""One sample of (4.46) for every $k_{ri}$: forward Euler, backward Euler where it would cross $k_{r,\max}$.

        With $y = e\tanh(e/a) \ge 0$ the projected law is $\dot k = l(y(1-g(k)) - \sigma k)$ once $g > 0$, which is stiff
        for large $y$: a forward-Euler step from below $k_{r,\max}$ can jump past $k_{r,\max}\sqrt{1+\nu}$ (it did for the
        $n = 3$ chain's first samples). There the backward-Euler step is used, the positive root of
        $k^+ = k + \Delta t\,l\big(y(1 - g(k^+)) - \sigma k^+\big)$, which never passes $k_{r,\max}\sqrt{1+\nu}$ (spec §15 [P]).
        """
        y = errors * jnp.tanh(errors / self.widths)
        K2 = self.gain_bound**2
        proj = jax.vmap(projection, in_axes=(0, 0, None, None))(gains, y, self.gain_bound, self.gain_tolerance)
        explicit = gains + self.dt * self.gain_rates * (proj - self.gain_leakage * gains)
        dly = self.dt * self.gain_rates * y
        a = dly / (self.gain_tolerance * K2)
        b = 1.0 + self.dt * self.gain_rates * self.gain_leakage
        c = -(gains + dly * (1.0 + 1.0 / self.gain_tolerance))
        safe_a = jnp.where(a > 0, a, 1.0)
        implicit = (-b + jnp.sqrt(b**2 - 4.0 * safe_a * c)) / (2.0 * safe_a)
        crossing = (y > 0) & (gains >= 0) & (explicit > self.gain_bound) & (a > 0)
        return jnp.where(crossing, implicit, explicit)

    # ------------------------------------------------------------------ one sample
    def init(self, t0, x0):
        r"""$k_{ri}(0)$, $\hat P_f(0) = 0$, empty stacks, KF at the first measurement."""
        n = self.num_dof
        m, dtype = 2 * n, x0.dtype
        theta = AdaptiveParameters(jnp.full((m,), self.gain_init, dtype), jnp.zeros((m - 1, self._num_features()), dtype))
        one = HistoryStack.empty(self.capacity, (1, self._num_features()), dtype)
        stacks = jax.tree_util.tree_map(lambda a: jnp.stack([a] * (m - 1)), one)
        q, qdot = x0[:n], x0[n:]
        zero = jnp.zeros((), dtype)
        # Broad prior: e_s(0) is not known before the first sample (recording starts later, after the filter settles).
        smoother = SignalSmoother(self.dt, 1.0, self.target_noise_std, lag=self.target_lag).init(zero, 10.0, 1e3)
        pending = PendingPoints(
            smoother=jax.tree_util.tree_map(lambda a: jnp.stack([a] * (m - 1)), smoother),
            features=jnp.zeros((m - 1, self._num_features()), dtype),
            offsets=jnp.zeros((m - 1,), dtype),
        )
        return (), BacksteppingState(
            theta=theta,
            filter=self.estimator.init(q, qdot),
            stacks=stacks,
            u_prev=zero,
            errors=jnp.zeros((m,), dtype),
            estimates=jnp.zeros((m - 1,), dtype),
            targets=jnp.zeros((m - 1,), dtype),
            pending=pending,
            smoothed_targets=jnp.zeros((m - 1,), dtype),
            finalised=jnp.zeros((m - 1,), bool),
            barrier_gain=jnp.zeros((2,), dtype),
            disturbance_estimate=zero,
            beta=zero,
        )

    def evaluate(self, t, z, theta, moments, disturbance_estimate):
        r"""Steps 3–5 of spec §10 at a sample: `(u, v, rho_r, status, errors, extras)` (pure; used by `sample` and tests)."""
        m = 2 * self.num_dof
        fns, errors_upto = self.virtual_input_functions(moments)
        errors = errors_upto(m)(z, t, theta)
        e_last = errors[-1]
        zero = jnp.zeros((), z.dtype)
        a0 = self.known_rate(fns[-1], z, t, theta, moments, m - 1, zero)
        # beta = d z^d_2n / d z_2n (spec §3.3): the coefficient of b0 u in the known rate.
        unit = jnp.zeros_like(z).at[-1].set(1.0)
        beta = jax.jvp(fns[-1], (z, t, theta), (unit, jnp.zeros_like(t), jax.tree_util.tree_map(jnp.zeros_like, theta)))[1]
        b0 = self.model.input_gain().astype(z.dtype)
        fkn = self.model.known_functions(z)[-1]
        f_hat_last = self._estimate(m, z, theta)
        c0 = a0 - fkn - f_hat_last
        if self.last_step == "exact":
            b_eff = b0 * (1.0 - beta)
        else:  # literal (4.34): u = (zdot_k(u=0) - f_kn - f_hat + v)/b0, the u-dependence of zdot^d_2n,k ignored
            b_eff = b0
        K2 = b0 / b_eff  # coefficient of v_opt in zdot_2n
        K1 = fkn + K2 * c0
        # TVRCLF (4.42)
        kr_last = theta.robust_gains[-1]
        phi0 = 0.5 * self.clf_rate * e_last**2 + kr_last * e_last * jnp.tanh(e_last / self.widths[-1])
        phi1 = e_last
        # TVRZCBF (4.62)-(4.63) on h1 = z_{2n-1} - lower, h2 = upper - z_{2n-1}
        h = jnp.stack([z[-2] - self.barrier_lower, self.barrier_upper - z[-2]])
        kb = kernel_barrier_gain(h, self.Kb0, self.rho)
        H1 = -(K1 + disturbance_estimate)
        one = jnp.ones((), z.dtype)
        rows_A = [jnp.stack([-one, zero, phi1])]
        rows_b = [-phi0]
        if self.enforce_barriers:
            rows_A += [jnp.stack([zero, zero, K2]), jnp.stack([zero, zero, -K2])]
            rows_b += [
                H1 - kb[1] - self.alpha_hdot * z[-1] + self.alpha_h * h[1],
                -H1 - kb[0] + self.alpha_hdot * z[-1] + self.alpha_h * h[0],
            ]
        # Torque bounds |u| <= u_max + rho_c, written in u = (c0 + v)/b_eff (valid for either sign of b_eff).
        rows_A += [jnp.stack([zero, -one, 1.0 / b_eff]), jnp.stack([zero, -one, -1.0 / b_eff])]
        rows_b += [self.u_max - c0 / b_eff, self.u_max + c0 / b_eff]
        weights = jnp.stack([self.clf_slack_weight, self.torque_slack_weight, one])
        sol = three_variable_qp(weights, jnp.stack(rows_A), jnp.stack(rows_b), self.solver)
        v = sol.z[2]
        u = (c0 + v) / b_eff
        extras = dict(h=h, kb=kb, beta=beta, a0=a0, c0=c0, b_eff=b_eff, phi0=phi0, fns=fns, last_known_rate=a0 + beta * b0 * u)
        return u, v, jnp.maximum(sol.z[0], 0.0), sol.status, errors, extras

    def sample(self, t, x, continuous, discrete):
        """Spec §10 steps 1–7."""
        del continuous
        n, m = self.num_dof, 2 * self.num_dof
        z = to_z(x)
        q, qdot = x[:n], x[n:]
        st = discrete
        kf = self.estimator.update(st.filter, q, qdot)
        qddot_hat = kf.mean[:, 2]
        # Acceleration residual r = qddot - qddot_nom(z, u_prev) (f_un + d_m of (4.4)), and D-hat (4.61).
        residual = qddot_hat - self.model.nominal_accelerations(z, st.u_prev)
        b0 = self.model.input_gain().astype(z.dtype)
        d_hat = qddot_hat[-1] - self.model.known_functions(z)[-1] - b0 * st.u_prev
        theta = st.theta
        moments = self.cl_moments(st.stacks)
        u, v, rho_r, status, errors, ex = self.evaluate(t, z, theta, moments, d_hat)
        # Laws (4.46), (4.51) with every e_i of this sample.
        kr = self.gain_step(theta.robust_gains, jnp.stack(errors))
        phi = self._features(z)
        if self.networks is not None:
            e_net = jnp.stack(errors[1:])
            weights = self.weight_step(theta.weights, phi, e_net, moments)
            targets = self.residual_targets(ex["fns"], z, t, theta, residual)
            due = jnp.abs(t / (self.dt * self.record_every) - jnp.round(t / (self.dt * self.record_every))) < 1e-6
            started = t > 2 * self.dt * self.record_every  # the KF acceleration has converged (broad prior at t0)
            if self.cl_targets == "kf_residual":

                def record(stacks):
                    return jax.vmap(lambda s, f, y: s.record(f, y, self.record_threshold, started)[0])(stacks, phi, targets)

                stacks = jax.lax.cond(due, record, lambda s: s, st.stacks)
                pending, smoothed_targets, finalised = st.pending, jnp.zeros_like(targets), jnp.zeros(targets.shape, bool)
            else:
                # (4.53): a candidate (Phi_l, nu_l) waits while the fixed-point smoother of e_s looks N_s samples ahead;
                # one pending candidate per network (a new one starts once the last is finalised).
                start = due & started & ~st.pending.smoother.active
                offsets_now = jax.lax.cond(
                    jnp.any(start),
                    lambda: self.target_offsets(ex["fns"], z, t, theta, moments, u, ex["last_known_rate"]),
                    lambda: jnp.zeros_like(targets),
                )
                features = jnp.where(start[:, None], phi, st.pending.features)
                offsets = jnp.where(start, offsets_now, st.pending.offsets)
                smoother, finalised, smoothed, _ = self._target_smoother_update(st.pending.smoother, e_net, start)
                smoothed_targets = jnp.where(finalised, smoothed[:, 1] + offsets, 0.0)

                def record(stacks):
                    return jax.vmap(lambda s, f, y, go: s.record(f, y, self.record_threshold, go)[0])(
                        stacks, features, smoothed_targets, finalised
                    )

                stacks = jax.lax.cond(jnp.any(finalised), record, lambda s: s, st.stacks)
                pending = PendingPoints(smoother, features, offsets)
        else:
            weights, stacks = theta.weights, st.stacks
            targets = jnp.zeros((m - 1,), z.dtype)
            pending, smoothed_targets, finalised = st.pending, jnp.zeros_like(targets), jnp.zeros(targets.shape, bool)
        estimates = jnp.einsum("kr,kr->k", theta.weights, phi) if self.networks is not None else jnp.zeros((m - 1,), z.dtype)
        new = BacksteppingState(
            theta=AdaptiveParameters(kr, weights),
            filter=kf,
            stacks=stacks,
            u_prev=u,
            errors=jnp.stack(errors),
            estimates=estimates,
            targets=targets,
            pending=pending,
            smoothed_targets=smoothed_targets,
            finalised=finalised,
            barrier_gain=ex["kb"],
            disturbance_estimate=d_hat,
            beta=ex["beta"],
        )
        z1d_dot = jax.jvp(lambda s: self.reference.value(s)[0], (t,), (jnp.ones_like(t),))[1]
        diag = Diagnostics(
            tracking_error=jnp.reshape(-errors[0], (1,)),
            tracking_error_rate=jnp.reshape(z1d_dot - z[1], (1,)),
            lyapunov=0.5 * errors[-1] ** 2,
            v_opt=jnp.reshape(v, (1,)),
            slack=rho_r,
            qp_status=_status_int(status),
            barrier=ex["h"],
            input_limit=jnp.reshape(self.u_max, (1,)).astype(z.dtype),
        )
        return jnp.reshape(u, (1,)), new, diag
