"""Chapter 4 registrations: the flexible-joint plant, the proposed controller and the QP-CLBF/FL baseline, Table 4.1, the sweep.

Runners:
- `ch4_table`: every variant once (§4.7); Table 4.1 next to the thesis's numbers (`<name>_table.md`), Figs. 4.1–4.4-style
  panels and the claims.
- `ch4_sweep`: disturbance amplitude x parameter error, both controllers, one vmapped call each.
"""

import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._compile import jit
from ..certificates import rapid_exponential_clf
from ..certificates._convergence_bounds import backstepping_cascade
from ..controllers._backstepping import BacksteppingTVRQP, StrictFeedbackModel, random_networks, to_z
from ..controllers._qp_clbf_fl import QPCLBFFL
from ..estimators import KinematicKalmanFilter
from ..plants._flexible_joint import FlexibleJoint
from ..sim import simulate
from ..sim._signals import AbstractDisturbance
from ._build import build_controller, build_disturbance, build_plant, build_reference, simulate_kwargs
from ._claims import _claim, enters_and_stays, register_claims
from ._registry import ControllerType, Field, PlantType, fail, register_controller, register_plant, register_runner

SAFE_BOUND = 2 * np.pi / 5
THESIS_TABLE_4_1 = {
    "Proposed": {"rms_e1": 0.026, "rms_u2": 133.0, "z3_max": 1.250},
    "Baseline": {"rms_e1": 0.078, "rms_u2": 2000.0, "z3_max": 1.780},
}

# --------------------------------------------------------------------------------------------- plant
_FJ_FIELDS = {
    "I": Field("number", 1.0, positive=True, doc="link inertia (kg m^2), spec §15 #1"),
    "J": Field("number", 1.0, positive=True, doc="motor inertia (kg m^2)"),
    "MgL": Field("number", 9.81, nonnegative=True, doc="gravity torque amplitude (N m), spec §15 #2"),
    "K": Field("number", 15.0, positive=True, doc="spring stiffness (N m/rad), spec §15 #3"),
    "parameter_scale": Field("number", 1.0, positive=True, doc="every parameter multiplied by this (nominal = true/1.4: 1/1.4)"),
}


def _build_fj(spec):
    plant = FlexibleJoint(inertias=(spec["I"], spec["J"]), stiffness=(spec["K"],), gravity_torque=spec["MgL"])
    return plant.scaled(spec["parameter_scale"]) if spec["parameter_scale"] != 1.0 else plant


register_plant(
    "flexible_joint",
    PlantType(
        fields=_FJ_FIELDS, build=_build_fj, state_dim=4, perturb=lambda p, scale=1.0: p.scaled(scale), sweep_axes={"scale": 0.0}
    ),
)

# --------------------------------------------------------------------------------------------- controllers
_CBF = {
    "barrier_bound": Field("number", SAFE_BOUND, positive=True, doc="|q_n| <= bound (rad); 2 pi/5 in §4.7"),
    "alpha_hdot": Field("number", 20.0, positive=True, doc="CBF coefficient of h-dot (spec §15 #16)"),
    "alpha_h": Field("number", 100.0, positive=True, doc="CBF coefficient of h"),
    "u_max": Field("number", 1000.0, positive=True, doc="torque bound (N m), never saturating (spec §15 #19)"),
    "torque_slack_weight": Field("number", 1e4, positive=True, doc="sigma_c"),
    "enforce_barriers": Field("bool", True),
}
_PROPOSED = {
    **_CBF,
    "gains": Field("vector", [20.0, 20.0, 20.0], positive=True, doc="k_1..k_{2n-1} (spec §15 #5)"),
    "clf_rate": Field("number", 40.0, positive=True, doc="lambda of the TVRCLF (spec §15 #6)"),
    "widths": Field("vector", [1.0, 1.0, 1.0, 1.0], positive=True, doc="a_1..a_2n (spec §15 #7)"),
    "gain_rates": Field("vector", [5.0, 5.0, 5.0, 5.0], positive=True, doc="l_i of (4.46)"),
    "gain_leakage": Field("vector", [0.01, 0.01, 0.01, 0.01], nonnegative=True, doc="sigma_i of (4.46)"),
    "gain_bound": Field("number", 50.0, positive=True, doc="k_r,max"),
    "gain_tolerance": Field("number", 0.1, positive=True),
    "gain_init": Field("number", 0.0, nonnegative=True),
    "networks": Field("bool", True, doc="RBF networks on (false: f-hat = 0, robust gains only)"),
    "num_nodes": Field("int", 25, positive=True),
    "node_width": Field("number", 1.0, positive=True),
    "node_bias": Field("number", 1.0, positive=True),
    "network_seed": Field("int", 0, nonnegative=True),
    "half_widths": Field("vector", [1.2, 3.0, 1.26, 6.0], positive=True, doc="RBF box half-widths per z entry (spec §15 #11)"),
    "adaptation_gain": Field("number", 10.0, positive=True, doc="Gamma_f^-1 (scalar)"),
    "leakage": Field("number", 1e-3, nonnegative=True, doc="sigma_f"),
    "capacity": Field("int", 30, positive=True),
    "record_every": Field("int", 10, positive=True),
    "record_threshold": Field("number", 0.1, positive=True),
    "Kb0": Field("number", 2.0, positive=True, doc="kernel barrier gain (4.63)"),
    "rho": Field("number", 0.05, positive=True),
    "clf_slack_weight": Field("number", 100.0, positive=True, doc="sigma_r"),
    "last_step": Field("string", "exact", choices=("exact", "literal")),
    "cl_targets": Field("string", "smoother", choices=("smoother", "kf_residual"), doc="(4.53) fixed-point smoother, or the KF residual"),
    "target_jerk": Field("vector", [100.0, 100.0, 100.0], positive=True, doc="q_j of the e_s smoothers, one per network (spec §15 #15)"),
    "target_noise_std": Field("number", 1e-4, positive=True, doc="sigma_e of the e_s smoothers"),
    "target_lag": Field("int", 50, positive=True, doc="N_s, smoother look-ahead (samples)"),
    "weight_feedforward": Field("bool", True, doc="feed the weights' rates forward into z^d (spec §3.2); false: an ablation"),
    "weight_bound": Field("vector", [], positive=True, doc="repair: ||P_s|| bounded by the projection (4.7), one per network; [] = none"),
    "weight_tolerance": Field("number", 0.1, positive=True, doc="nu of the weights' projection"),
    "kf_jerk": Field("number", 100.0, positive=True),
    "kf_position_std": Field("number", 1e-4, positive=True),
    "kf_velocity_std": Field("number", 1e-3, positive=True),
}
_BASELINE = {
    **_CBF,
    "epsilon": Field("number", 0.1, positive=True, doc="RES-CLF epsilon (spec §12)"),
    "clf_slack_weight": Field("number", 1e4, positive=True, doc="p_delta"),
}


def _check_cbf(where, spec):
    if 4 * spec["alpha_h"] > spec["alpha_hdot"] ** 2:
        fail(
            f"{where}.alpha_h",
            f"expected alpha_h <= alpha_hdot^2/4 = {spec['alpha_hdot'] ** 2 / 4} (real CBF roots, spec §8), "
            f"got {spec['alpha_h']}",
        )
    if spec.get("gain_init", 0.0) > spec.get("gain_bound", np.inf):
        fail(f"{where}.gain_init", f"expected <= gain_bound = {spec['gain_bound']}, got {spec['gain_init']}")


def build_proposed(spec, model, reference):
    """`BacksteppingTVRQP` from a validated `[controller]` table (`model` is the nominal plant)."""
    n = model.num_dof
    for name, length in (
        ("gains", 2 * n - 1),
        ("widths", 2 * n),
        ("gain_rates", 2 * n),
        ("gain_leakage", 2 * n),
        ("half_widths", 2 * n),
    ):
        if len(spec[name]) != length:
            fail(f"controller.{name}", f"expected {length} numbers for n = {n}, got {len(spec[name])}")
    if len(spec["target_jerk"]) != 2 * n - 1:
        fail("controller.target_jerk", f"expected {2 * n - 1} numbers (one per network) for n = {n}, got {len(spec['target_jerk'])}")
    if spec["weight_bound"] and len(spec["weight_bound"]) != 2 * n - 1:
        fail("controller.weight_bound", f"expected [] or {2 * n - 1} numbers (one per network) for n = {n}, got {len(spec['weight_bound'])}")
    dt = spec["sample_period"]
    nets = (
        random_networks(
            jax.random.PRNGKey(spec["network_seed"]),
            n,
            spec["num_nodes"],
            spec["half_widths"],
            spec["node_width"],
            spec["node_bias"],
        )
        if spec["networks"]
        else None
    )
    b = spec["barrier_bound"]
    return BacksteppingTVRQP(
        reference=reference,
        model=StrictFeedbackModel(model),
        networks=nets,
        estimator=KinematicKalmanFilter(dt, spec["kf_jerk"], spec["kf_position_std"], spec["kf_velocity_std"], lag=1),
        gains=jnp.asarray(spec["gains"]),
        clf_rate=spec["clf_rate"],
        widths=jnp.asarray(spec["widths"]),
        gain_rates=jnp.asarray(spec["gain_rates"]),
        gain_leakage=jnp.asarray(spec["gain_leakage"]),
        gain_bound=spec["gain_bound"],
        gain_tolerance=spec["gain_tolerance"],
        gain_init=spec["gain_init"],
        adaptation_gain=spec["adaptation_gain"],
        leakage=spec["leakage"],
        barrier_lower=-b,
        barrier_upper=b,
        alpha_hdot=spec["alpha_hdot"],
        alpha_h=spec["alpha_h"],
        Kb0=spec["Kb0"],
        rho=spec["rho"],
        clf_slack_weight=spec["clf_slack_weight"],
        torque_slack_weight=spec["torque_slack_weight"],
        u_max=spec["u_max"],
        dt=dt,
        capacity=spec["capacity"],
        record_every=spec["record_every"],
        record_threshold=spec["record_threshold"],
        enforce_barriers=spec["enforce_barriers"],
        last_step=spec["last_step"],
        cl_targets=spec["cl_targets"],
        target_jerk=jnp.asarray(spec["target_jerk"]),
        target_noise_std=spec["target_noise_std"],
        target_lag=spec["target_lag"],
        weight_feedforward=spec["weight_feedforward"],
        weight_bound=jnp.asarray(spec["weight_bound"]) if spec["weight_bound"] else None,
        weight_tolerance=spec["weight_tolerance"],
    )


def build_baseline(spec, model, reference):
    """`QPCLBFFL` from a validated `[controller]` table."""
    m = 2 * model.num_dof
    b = spec["barrier_bound"]
    return QPCLBFFL(
        reference=reference,
        model=StrictFeedbackModel(model),
        clf=rapid_exponential_clf(jnp.eye(m), spec["epsilon"]),
        clf_slack_weight=spec["clf_slack_weight"],
        torque_slack_weight=spec["torque_slack_weight"],
        u_max=spec["u_max"],
        barrier_lower=-b,
        barrier_upper=b,
        alpha_hdot=spec["alpha_hdot"],
        alpha_h=spec["alpha_h"],
        enforce_barriers=spec["enforce_barriers"],
    )


register_controller("backstepping_tvr_qp", ControllerType(fields=_PROPOSED, build=build_proposed, check=_check_cbf))
register_controller("qp_clbf_fl", ControllerType(fields=_BASELINE, build=build_baseline, check=_check_cbf))


# --------------------------------------------------------------------------------------------- analysis
class ScaledDisturbance(AbstractDisturbance):
    """`scale * base(t)`: the disturbance-amplitude axis of the sweep (offset, sinusoid and noise alike)."""

    base: AbstractDisturbance
    scale: jax.Array

    def __call__(self, t):
        """Scaled disturbance."""
        return self.scale * self.base(t)


def table_metrics(traj, bound=SAFE_BOUND):
    """Table 4.1's metrics (jittable): RMS e1, RMS u2, |z3|max (from the saved samples and the exact peak violation)."""
    n = traj.xs.shape[-1] // 2
    qn = traj.xs[:, n - 1]
    z3_max = jnp.where(traj.metrics.barrier_violation > 0, bound + traj.metrics.barrier_violation, jnp.max(jnp.abs(qn)))
    return {
        "rms_e1": traj.metrics.rmse[0],
        "rms_u2": traj.metrics.rms_u[0],
        "z3_max": z3_max,
        "violation": jnp.maximum(z3_max - bound, 0.0),
        "diverged": traj.diverged,
        "lost": traj.metrics.lost,
        "peak_tracking_error": traj.metrics.peak_tracking_error,
        "peak_u": traj.metrics.peak_u[0],
        "rmse_rate": traj.metrics.rmse_rate[0],
        "relaxed_fraction": traj.metrics.relaxed_fraction,
    }


def true_lumps(controller: BacksteppingTVRQP, plant, disturbance, traj):
    r"""The true $f_{un}$ lumps of steps $s = 2..2n$ at the saved samples (the CL targets with the true acceleration residual)."""
    n = plant.num_dof

    def one(t, x, u, disc):
        z = to_z(x)
        d = jnp.zeros((n,), x.dtype) if disturbance is None else disturbance(t).astype(x.dtype)
        qddot = plant.accelerations(x[:n], x[n:], u, d)
        residual = qddot - controller.model.nominal_accelerations(z, u[0])
        fns, _ = controller.virtual_input_functions(controller.cl_moments(disc.stacks))
        return controller.residual_targets(fns, z, t, disc.theta, residual)

    return jit(jax.vmap(one))(traj.ts, traj.xs, traj.us, traj.discrete_states)


def collocated_disturbance(model: StrictFeedbackModel, plant, disturbance, traj):
    r"""$D = \ddot q_n - f_{k,n}(z) - b_0u_n$ at the saved samples: the true lumped disturbance of the collocated step (4.57).

    The true plant's acceleration (with $d(t)$) against the nominal model's, at the applied torque; the $D$ of Lemma 2
    and Theorem 5 that $\hat D$ (4.61) estimates.
    """
    n = plant.num_dof

    def one(t, x, u):
        d = jnp.zeros((n,), x.dtype) if disturbance is None else disturbance(t).astype(x.dtype)
        qddot = plant.accelerations(x[:n], x[n:], u, d)
        return qddot[-1] - model.known_functions(to_z(x))[-1] - model.input_gain().astype(x.dtype) * u[0]

    return jit(jax.vmap(one))(traj.ts, traj.xs, traj.us)


def theorem6_bounds(controller: BacksteppingTVRQP, traj, lumps, state_part, kappa_split=0.5):
    r"""Theorem 6's $\kappa_i$, $E_i$, $B_i$ (4.77)–(4.116) and the envelope (4.81) along one run, JSON-ready.

    What the thesis does not give is estimated from the run (and said so in the claims): the ideal weights $P_s$ are the
    least-squares fit of $\Phi_s(z(t))^TP_s$ to the lump's state part (the lump with $d = 0$) over the saved samples
    (truncated SVD, relative cut-off 1e-8); $\bar\varepsilon_{f,s} + \bar d_s$ is the largest $|$lump $- \Phi_s^TP_s|$ (the
    whole lump, with its disturbance part: what the network cannot represent); $\lambda_{min}(H_s)$ is the final stack's.
    Without networks $P = 0$ and $\bar\varepsilon + \bar d$ is the largest $|$lump$|$.
    """
    ds = traj.discrete_states
    ts = np.asarray(traj.ts)
    errors, gains = np.asarray(ds.errors), np.asarray(ds.theta.robust_gains)
    lumps = np.asarray(lumps)
    finite = np.all(np.isfinite(lumps), axis=1) & np.all(np.isfinite(errors), axis=1)
    common = dict(error_gains=np.asarray(controller.gains), clf_rate=float(controller.clf_rate), widths=np.asarray(controller.widths),
                  gain_rates=np.asarray(controller.gain_rates), gain_leakage=np.asarray(controller.gain_leakage),
                  kappa_split=kappa_split)
    out = {}
    if controller.networks is not None:
        phi = np.asarray(jit(jax.vmap(controller.networks.features))(to_z(traj.xs)))  # (T, k, nf1)
        ideal, lumped = [], []
        for s in range(lumps.shape[1]):  # 2n-1 small least-squares fits, one per network
            P = np.linalg.lstsq(phi[finite, s], np.asarray(state_part)[finite, s], rcond=1e-8)[0]
            ideal.append(P)
            lumped.append(float(np.max(np.abs(lumps[finite, s] - phi[finite, s] @ P))))
        ideal = np.stack(ideal)
        weight_errors = np.linalg.norm(np.asarray(ds.theta.weights) - ideal[None], axis=-1)  # (T, k)
        final_stacks = jax.tree_util.tree_map(lambda a: a[-1], ds.stacks)
        info = np.asarray(jax.vmap(lambda st: st.information())(final_stacks))
        eig = np.linalg.eigvalsh(info)
        info_min = np.maximum(eig[:, 0], 0.0)
        gamma = 1.0 / float(controller.adaptation_gain)  # V_i carries Gamma; the law (4.51) multiplies by Gamma^-1
        cascade = backstepping_cascade(ts[finite], errors[finite], gains[finite], lumped_bounds=lumped, gamma=gamma,
                                       weight_leakage=float(controller.leakage), information_min=info_min,
                                       weight_errors=weight_errors[finite], ideal_weight_norms=np.linalg.norm(ideal, axis=-1),
                                       **common)
        out.update(ideal_weight_norm=np.linalg.norm(ideal, axis=-1).tolist(), information_min=info_min.tolist(),
                   information_max=eig[:, -1].tolist(), stack_count=np.sum(np.asarray(final_stacks.mask), axis=-1).tolist())  # per network
    else:
        lumped = [float(np.max(np.abs(lumps[finite, s]))) for s in range(lumps.shape[1])]
        cascade = backstepping_cascade(ts[finite], errors[finite], gains[finite], lumped_bounds=lumped, **common)
    c = {k: np.asarray(v) for k, v in cascade.items()}
    abs_e = np.abs(errors[finite]).T  # (2n, T)
    out.update(
        steps=list(range(1, errors.shape[1] + 1)), kappa_split=kappa_split, networks=controller.networks is not None,
        lumped_bound=lumped, kappa=c["kappa"].tolist(), ideal_gain=c["ideal_gain"].tolist(), xi0=c["xi0"].tolist(),
        drive_max=np.max(c["drive"], axis=1).tolist(), bound_sup=c["bound_sup"].tolist(),
        settling_time=c["settling_time"].tolist(), max_abs_error=np.max(abs_e, axis=1).tolist(),
        final_abs_error=abs_e[:, -1].tolist(), gain_bound=float(controller.gain_bound), finite_samples=int(finite.sum()),
        samples=int(finite.size), horizon=float(ts[-1]),
    )
    out.update(theorem6_verdicts(ts[finite], abs_e, c))
    return out


def theorem6_verdicts(t, abs_errors, cascade) -> dict:
    """Per step: |e_i| inside the envelope (4.81) at every sample, and inside B_i(t) (4.84) after t* (or eventually).

    The verdicts need the whole series (enter and stay), so they are decided where the series is and kept as numbers.
    `abs_errors` is `(2n, T)`; `cascade` is `backstepping_cascade`'s output.
    """
    t = np.asarray(t, float)
    abs_errors = np.asarray(abs_errors, float)
    envelope, bounds = [], []
    for j in range(abs_errors.shape[0]):
        envelope.append(enters_and_stays(t, abs_errors[j], np.asarray(cascade["envelope"][j]), t_enter=float(t[0])))
        t_enter = float(cascade["settling_time"][j])
        bounds.append(enters_and_stays(t, abs_errors[j], np.asarray(cascade["bound"][j]),
                                       t_enter=t_enter if t_enter <= t[-1] else None))
    return {"envelope_held": [h for h, _ in envelope], "envelope_detail": [d for _, d in envelope],
            "envelope_ratio_max": np.max(abs_errors / np.asarray(cascade["envelope"]), axis=1).tolist(),
            "bound_held": [h for h, _ in bounds], "bound_detail": [d for _, d in bounds],
            "bound_min": np.min(np.asarray(cascade["bound"]), axis=1).tolist()}


def _to_numpy(metrics):
    import dataclasses

    out = {}
    for f in dataclasses.fields(metrics):
        value = np.asarray(getattr(metrics, f.name))
        out[f.name] = value.reshape(-1)[0] if value.size == 1 else value
    return out


_LUMP_AXES = (  # (thesis name, unit) of the lump learned at step s = 2, 3, 4 of the flexible joint (spec §3.4)
    ("$f_{un,1} + d_{m1}$", "rad/s$^2$"),
    ("$f_{un,3}$", "rad/s"),
    ("$f_{un,4} + d_{m2}$", "rad/s$^2$"),
)


def _lump_axis(j):
    if j < len(_LUMP_AXES):
        return _LUMP_AXES[j]
    return (f"lump of step {j + 2}", "")


def _plot_case(scenario, reference, runs, path_prefix: Path):
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    files = []
    labels = list(runs)
    colours = {lbl: f"C{i}" for i, lbl in enumerate(labels)}  # one colour per controller in every figure
    prop = [lbl for lbl in labels if runs[lbl]["kind"] == "proposed"]
    base = [lbl for lbl in labels if runs[lbl]["kind"] == "baseline"]
    learned = [lbl for lbl in prop if runs[lbl]["lumps"] is not None]
    if learned:
        k = runs[learned[0]]["lumps"].shape[1]
        fig, axs = plt.subplots(k, 1, figsize=(10, 2.8 * k + 0.8), sharex=True, constrained_layout=True)
        for j, ax in enumerate(np.atleast_1d(axs)):
            name, unit = _lump_axis(j)
            lims = []
            for lbl in learned:
                r = runs[lbl]
                lump, est = r["lumps"][:, j], r["estimates"][:, j]
                ax.plot(r["ts"], lump, color=colours[lbl], lw=0.5, alpha=0.35, label=f"{lbl}: true lump (with d)")
                ax.plot(r["ts"], est, color=colours[lbl], lw=1.2, label=f"{lbl}: RBF estimate")
                finite = np.abs(lump[np.isfinite(lump)])
                lims.append(1.3 * np.percentile(finite, 99.0) if finite.size else 1.0)
            lim = min(lims)  # the tightest controller's scale: a run whose lumps blow up is clipped (peaks in the JSON)
            ax.set_ylim(-lim, lim)
            ax.set_ylabel(f"{name} ({unit})")
            ax.set_title(f"step {j + 2}", fontsize=8, loc="left")
            ax.grid(alpha=0.3)
        np.atleast_1d(axs)[0].legend(fontsize=7, loc="upper right", ncol=2)
        np.atleast_1d(axs)[-1].set_xlabel("t (s)")
        fig.suptitle("Fig. 4.1 (ours): unknown lumps and their RBF estimates, flexible joint", fontsize=10)
        files.append(_save(fig, path_prefix, "fig4_1_estimates"))
    if prop:
        fig, axs = plt.subplots(1, 3, figsize=(15, 4.2), constrained_layout=True)
        ts0 = runs[prop[0]]["ts"]
        zd = np.asarray(jax.vmap(lambda t: reference.value(t)[0])(jnp.asarray(ts0)))
        axs[0].plot(ts0, zd, "k--", lw=1.0, label="$z_1^d$")
        styles = ("-", "--", ":", "-.")
        for i, lbl in enumerate(prop):
            r = runs[lbl]
            axs[0].plot(r["ts"], r["xs"][:, 0], color=colours[lbl], lw=0.8, label=lbl)
            axs[1].plot(r["xs"][:, 0], r["xs"][:, 1], color=colours[lbl], lw=0.5, label=lbl)  # (z1, z2) = (q1, q1-dot)
            for j in range(r["kr"].shape[1]):
                axs[2].plot(r["ts"], r["kr"][:, j], color=colours[lbl], ls=styles[j % 4], lw=0.8,
                            label=f"$k_{{r{j + 1}}}$ ({lbl})" if i == 0 or j == 0 else None)
        axs[0].set_ylim(-1.5, 1.5)
        axs[0].set(xlabel="t (s)", ylabel="$z_1 = q_1$ (rad)", title="tracking")
        axs[1].set(xlabel="$z_1$ (rad)", ylabel="$z_2$ (rad/s)", title="phase portrait", xlim=(-1.5, 1.5), ylim=(-4, 4))
        axs[2].set(xlabel="t (s)", ylabel="robust gains $k_{ri}$", title="robust gains (line style: i = 1..4)")
        for ax in axs:
            ax.legend(fontsize=6)
            ax.grid(alpha=0.3)
        fig.suptitle("Fig. 4.2 (ours): tracking, phase portrait and robust gains", fontsize=10)
        files.append(_save(fig, path_prefix, "fig4_2_tracking_gains"))
        fig, axs = plt.subplots(2, 1, figsize=(10, 6), sharex=True, constrained_layout=True)
        for lbl in prop:
            r = runs[lbl]
            axs[0].plot(r["ts"], r["h"][:, 0], color=colours[lbl], lw=0.8, label=f"$h_1$ ({lbl})")
            axs[0].plot(r["ts"], r["h"][:, 1], color=colours[lbl], lw=0.8, ls="--", label=f"$h_2$ ({lbl})")
            axs[1].plot(r["ts"], r["kb"][:, 0], color=colours[lbl], lw=0.8, label=f"$K_b(h_1)$ ({lbl})")
            axs[1].plot(r["ts"], r["kb"][:, 1], color=colours[lbl], lw=0.8, ls="--", label=f"$K_b(h_2)$ ({lbl})")
        axs[0].axhline(0.0, color="k", lw=0.6)
        axs[0].set_ylim(-0.5, 2.0 * SAFE_BOUND + 0.2)
        axs[0].set_ylabel("$h_i$ (rad)")
        axs[1].set_ylabel("$K_b$ (rad/s$^2$)")
        for ax in axs:
            ax.legend(fontsize=6, ncol=2)
            ax.grid(alpha=0.3)
        axs[1].set_xlabel("t (s)")
        fig.suptitle("Fig. 4.3 (ours): barrier functions and kernel barrier gains", fontsize=10)
        files.append(_save(fig, path_prefix, "fig4_3_barriers"))
    fig, axs = plt.subplots(2, 1, figsize=(10, 6.5), sharex=True, constrained_layout=True)
    for lbl in prop + base:
        r = runs[lbl]
        axs[0].plot(r["ts"], r["e1"], color=colours[lbl], lw=0.8, label=lbl)
        axs[1].plot(r["ts"], r["xs"][:, -2], color=colours[lbl], lw=0.8, label=lbl)  # z_{2n-1} = q_n
    for s in (1, -1):
        axs[1].axhline(s * SAFE_BOUND, color="r", ls="--", lw=0.8)
    # Fixed limits around the safe set, so a run that loses the loop does not flatten the others (its peak is in the title).
    axs[0].set_ylim(-1.0, 1.0)
    axs[1].set_ylim(-2.0, 2.0)
    peaks = ", ".join(f"{lbl}: {np.max(np.abs(runs[lbl]['xs'][:, -2])):.3g}" for lbl in prop + base)
    axs[1].set_title(f"|z3|max (rad): {peaks}", fontsize=7)
    axs[0].set_ylabel("$e_1$ (rad)")
    axs[1].set_ylabel("$z_3 = q_2$ (rad)")
    axs[1].set_xlabel("t (s)")
    for ax in axs:
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    fig.suptitle("Fig. 4.4 (ours): link tracking error and motor angle against the safe set", fontsize=10)
    files.append(_save(fig, path_prefix, "fig4_4_comparison"))
    return files


def _save(fig, prefix: Path, tag):
    import matplotlib.pyplot as plt

    path = prefix.parent / f"{prefix.name}_{tag}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path.name


def _kind(variant):
    return "proposed" if variant["type"] == "backstepping_tvr_qp" else "baseline"


@register_runner("ch4_table")
def run_table(scenario, out_dir: Path, progress):
    """Every variant once on the true plant; Table 4.1 next to the thesis, Figs. 4.1–4.4, per-run diagnostics."""
    plant, model = build_plant(scenario.plant), build_plant(scenario.model)
    reference = build_reference(scenario.reference)
    disturbance = build_disturbance(scenario.disturbances)
    kwargs = simulate_kwargs(scenario.simulation)
    x0 = jnp.asarray(scenario.simulation["x0"])
    results, timings, runs = {}, {}, {}
    for i, variant in enumerate(scenario.variants):
        controller = build_controller(variant, model, reference, kwargs["dt"])
        progress(f"run {i + 1}/{len(scenario.variants)} '{variant['label']}': simulating...")
        start = time.perf_counter()
        traj = simulate(plant, controller, x0, disturbance=disturbance, **kwargs)
        jax.block_until_ready(traj)
        timings[variant["label"]] = {"seconds_including_compile": time.perf_counter() - start}
        table = {k: float(v) for k, v in table_metrics(traj).items() if k in ("rms_e1", "rms_u2", "z3_max", "violation")}
        h = np.asarray(traj.diagnostics.barrier)
        res = {
            **_to_numpy(traj.metrics),
            **table,
            "min_h": float(h.min()) if h.size else float("nan"),
            "relaxed_samples": int(np.sum(np.asarray(traj.diagnostics.qp_status) != 0)),
            "type": variant["type"],
        }
        run = {
            "kind": _kind(variant),
            "ts": np.asarray(traj.ts),
            "xs": np.asarray(to_z(traj.xs)),
            "e1": -np.asarray(traj.diagnostics.tracking_error)[:, 0],
            "lumps": None,
        }
        if run["kind"] == "proposed":
            ds = traj.discrete_states
            kr = np.asarray(ds.theta.robust_gains)
            res.update(
                kr_max_reached=float(kr.max()),
                kr_bound=float(controller.gain_ultimate_bound),
                kr_final=kr[-1].tolist(),
                beta_range=[float(np.min(ds.beta)), float(np.max(ds.beta))],
                kr_fraction_at_bound=np.mean(kr >= 0.99 * float(controller.gain_bound), axis=0).tolist(),
            )
            # Why a gain sits at its bound: (4.46) settles where mean(e tanh(e/a)) = sigma k, so a mean drive above
            # sigma k_r,max holds k_ri at the projection bound.
            errs = np.asarray(ds.errors)
            drive = errs * np.tanh(errs / np.asarray(controller.widths))
            res.update(
                error_rms=np.sqrt(np.nanmean(errs**2, axis=0)).tolist(),
                gain_drive_mean=np.nanmean(drive, axis=0).tolist(),
                gain_leak_at_bound=(np.asarray(controller.gain_leakage) * float(controller.gain_bound)).tolist(),
            )
            run.update(kr=kr, h=h, kb=np.asarray(ds.barrier_gain))
            if controller.networks is not None:
                progress("  true unknown functions at the saved samples (for Fig. 4.1)...")
                lumps = np.asarray(true_lumps(controller, plant, disturbance, traj))
                # The part of each lump that is a function of the state: the same lump with d = 0 along the same run.
                # The rest, gain(z, theta) x d_m(t), is what no network of z can represent (spec §16 item 11).
                state_part = np.asarray(true_lumps(controller, plant, None, traj))
                est = np.asarray(ds.estimates)
                half = lumps.shape[0] // 4
                err = np.abs(est - lumps)
                weights = np.asarray(ds.theta.weights)

                def rms(a, axis=0):
                    a = np.where(np.isfinite(a), a, np.nan)
                    return np.sqrt(np.nanmean(a**2, axis=axis)).tolist()

                res.update(
                    estimate_rms_error_first_quarter=rms(err[:half]),
                    estimate_rms_error_last_quarter=rms(err[-half:]),
                    lump_rms=rms(lumps),
                    lump_state_part_rms=rms(state_part),
                    lump_disturbance_part_rms=rms(lumps - state_part),
                    estimate_rms=rms(est),
                    estimate_error_vs_state_part_rms=rms(est - state_part),
                    weight_norm_max=np.max(np.linalg.norm(weights, axis=-1), axis=0).tolist(),
                    weight_norm_final=np.linalg.norm(weights[-1], axis=-1).tolist(),
                    weight_bound=None if controller.weight_bound is None else np.broadcast_to(
                        np.asarray(controller.weight_bound), (weights.shape[1],)).tolist(),
                    weight_ultimate_bound=None if controller.weight_bound is None else (np.broadcast_to(
                        np.asarray(controller.weight_bound), (weights.shape[1],)) * np.sqrt(1 + float(controller.weight_tolerance))).tolist(),
                )
                run.update(lumps=lumps, estimates=est)
                # Theorem 6 is stated for the controller with the networks' law (4.51); without networks it is not
                # evaluated (its lumps would cost one more compile of the nested JVPs).
                start = time.perf_counter()
                res["theorem6"] = theorem6_bounds(controller, traj, lumps, state_part)
                timings[variant["label"]]["theorem6_seconds"] = time.perf_counter() - start
            D = np.asarray(collocated_disturbance(controller.model, plant, disturbance, traj))
            eps_D = D - np.asarray(ds.disturbance_estimate)
            res["remark25"] = {"max_abs_D": float(np.nanmax(np.abs(D))), "max_abs_D_error": float(np.nanmax(np.abs(eps_D))),
                               "Kb0": float(controller.Kb0), "alpha_h": float(controller.alpha_h)}
        else:  # the plain ZCBF of the baseline: Lemma 2 / Remark 26 with K_cons = 0
            D = np.asarray(collocated_disturbance(controller.model, plant, disturbance, traj))
            res["lemma2"] = {"max_abs_D": float(np.nanmax(np.abs(D))), "alpha_h": float(controller.alpha_h),
                             "alpha_hdot": float(controller.alpha_hdot), "constant_gain": 0.0}
        runs[variant["label"]] = run
        results[variant["label"]] = res
        progress(f"  RMS e1 {table['rms_e1']:.4g} rad, RMS u2 {table['rms_u2']:.4g} N m, |z3|max {table['z3_max']:.4g} rad")
    figures = _plot_case(scenario, reference, runs, out_dir / scenario.name)
    lines = [
        f"# {scenario.title}: Table 4.1 regenerated (ours) next to the thesis",
        "",
        "| Controller | RMSe1 (rad) ours | thesis | RMSu2 (N.m) ours | thesis | abs z3 max (rad) ours | thesis |",
        "|---|---|---|---|---|---|---|",
    ]
    for v in scenario.variants:
        r = results[v["label"]]
        t = THESIS_TABLE_4_1["Proposed" if _kind(v) == "proposed" else "Baseline"]
        lines.append(
            f"| {v['label']} | {r['rms_e1']:.4f} | {t['rms_e1']} | {r['rms_u2']:.4g} | {t['rms_u2']:g} | "
            f"{r['z3_max']:.4f} | {t['z3_max']} |"
        )
    lines += ["", f"Safe set: abs(z3) <= 2 pi/5 = {SAFE_BOUND:.4f} rad; horizon {scenario.simulation['t_final']} s."]
    (out_dir / f"{scenario.name}_table.md").write_text("\n".join(lines) + "\n")
    return {"results": results, "timings": timings, "figures": figures, "table_4_1_thesis": THESIS_TABLE_4_1}


# --------------------------------------------------------------------------------------------- sweep
def sweep_members(plant, controller, x0, disturbance, parameter_errors, disturbance_scales, *, t_final, dt, save_every):
    r"""One vmapped call over the grid (nominal = true/(1+$\Delta$)) x (disturbance scale); Table 4.1 metrics per member."""
    de, ds = np.meshgrid(np.asarray(parameter_errors, float), np.asarray(disturbance_scales, float), indexing="ij")
    nominal0 = controller.model.plant

    def member(delta, scale):
        nominal = nominal0.scaled(1.0 / (1.0 + delta))
        ctrl = eqx.tree_at(lambda c: c.model.plant, controller, nominal)
        dist = ScaledDisturbance(disturbance, scale)
        traj = simulate(plant, ctrl, x0, t_final=t_final, dt=dt, disturbance=dist, save_every=save_every)
        return table_metrics(traj)

    out = jit(jax.vmap(member))(jnp.asarray(de.ravel()), jnp.asarray(ds.ravel()))
    return {k: np.asarray(v).reshape(de.shape) for k, v in out.items()}


@register_runner("ch4_sweep")
def run_sweep(scenario, out_dir: Path, progress):
    """`[experiment]`: `parameter_error` (list, nominal = true/(1+value)) and `disturbance_scale` (list)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    exp = scenario.experiment
    for key in ("parameter_error", "disturbance_scale"):
        values = exp.get(key)
        if not isinstance(values, list) or not values or not all(isinstance(v, (int, float)) and v >= 0 for v in values):
            fail(f"experiment.{key}", f"expected a non-empty list of numbers >= 0, got {values!r}")
    errs, scales = np.asarray(exp["parameter_error"], float), np.asarray(exp["disturbance_scale"], float)
    sim = scenario.simulation
    if sim["t_final"] <= 5.0:  # --quick: first, middle, last value of each axis
        errs, scales = (a if a.size <= 3 else a[[0, a.size // 2, -1]] for a in (errs, scales))
    plant = build_plant(scenario.plant)
    nominal = build_plant(scenario.model)
    reference = build_reference(scenario.reference)
    disturbance = build_disturbance(scenario.disturbances)
    x0 = jnp.asarray(sim["x0"])
    results, timings = {}, {}
    for variant in scenario.variants:
        controller = build_controller(variant, nominal, reference, sim["dt"])
        size = errs.size * scales.size
        progress(f"'{variant['label']}': {size} members x {round(sim['t_final'] / sim['dt'])} steps, one vmapped call...")
        start = time.perf_counter()
        out = sweep_members(
            plant, controller, x0, disturbance, errs, scales, t_final=sim["t_final"], dt=sim["dt"], save_every=sim["save_every"]
        )
        elapsed = time.perf_counter() - start
        steps = size * round(sim["t_final"] / sim["dt"])
        timings[variant["label"]] = {"seconds_including_compile": elapsed, "sim_steps_per_second": steps / elapsed}
        out["rmse"], out["rms_u"], out["barrier_violation"] = out["rms_e1"], out["rms_u2"], out["violation"]
        results[variant["label"]] = out
        progress(f"  {elapsed:.1f} s; {int(np.sum(out['violation'] > 1e-6))} of {size} members leave the safe set")
    fig, axs = plt.subplots(2, len(results), figsize=(5 * len(results), 8), squeeze=False)
    for j, (label, out) in enumerate(results.items()):
        for i, (key, name) in enumerate(
            (("violation", "safety violation max(|z3| - 2π/5, 0) (rad)"), ("rms_e1", "RMS e1 (rad)"))
        ):
            ax = axs[i, j]
            im = ax.pcolormesh(scales, 100 * errs, out[key], shading="nearest", cmap="viridis")
            fig.colorbar(im, ax=ax)
            ax.set_title(f"{label}\n{name}", fontsize=8)
            ax.set_xlabel("disturbance scale")
            ax.set_ylabel("parameter error Δ (%)  [nominal = true/(1+Δ)]")
    fig.tight_layout()
    path = out_dir / f"{scenario.name}_grid.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return {
        "axes": {"parameter_error": errs.tolist(), "disturbance_scale": scales.tolist()},
        "results": results,
        "timings": timings,
        "figures": [path.name],
    }


# --------------------------------------------------------------------------------------------- claims
def _labels(scenario):
    prop = next(v["label"] for v in scenario.variants if _kind(v) == "proposed")
    base = next(v["label"] for v in scenario.variants if _kind(v) == "baseline")
    return prop, base


@register_claims("ch4-flexible-joint")
def _table_claims(scenario, output):
    base = next(v["label"] for v in scenario.variants if _kind(v) == "baseline")
    b = output["results"][base]
    claims = []
    for prop in (v["label"] for v in scenario.variants if _kind(v) == "proposed"):
        p = output["results"][prop]
        tag = f"'{prop}'"
        claims += [
            _claim(
                f"§4.7: {tag} tracks better than QP-CLBF/FL (RMS e1)",
                p["rms_e1"] < b["rms_e1"],
                f"{p['rms_e1']:.4g} vs {b['rms_e1']:.4g} rad ({100 * (1 - p['rms_e1'] / b['rms_e1']):.0f} % better; thesis 67 %)",
            ),
            _claim(
                f"§4.7: {tag} needs less torque than QP-CLBF/FL (RMS u2)",
                p["rms_u2"] < b["rms_u2"],
                f"{p['rms_u2']:.4g} vs {b['rms_u2']:.4g} N m (thesis 93 % lower: 133 vs 2000)",
            ),
            _claim(
                f"§4.7: the baseline leaves the safe set |z3| <= 2π/5 while {tag} does not",
                b["z3_max"] > SAFE_BOUND and p["z3_max"] <= SAFE_BOUND,
                f"|z3|max {p['z3_max']:.4f} vs baseline {b['z3_max']:.4f}, bound {SAFE_BOUND:.4f} (thesis 1.250 / 1.780, "
                f"baseline violation 42 %; ours {100 * max(b['z3_max'] - SAFE_BOUND, 0) / SAFE_BOUND:.1f} %)",
            ),
            _claim(
                f"Theorem 5: h1, h2 >= -1e-6 at every sample under the TVRZCBF, {tag}",
                p["min_h"] >= -1e-6 and p["barrier_violation"] <= 1e-6,
                f"min h = {p['min_h']:.3g}, peak violation {p['barrier_violation']:.3g}",
            ),
            _claim(
                f"Def. 16 (i): every k_ri <= k_r,max sqrt(1+nu), {tag}",
                p["kr_max_reached"] <= p["kr_bound"] * (1 + 1e-9),
                f"max k_r = {p['kr_max_reached']:.4f}, bound {p['kr_bound']:.4f}",
            ),
            _claim(
                f"Table 4.1 magnitude: {tag} RMS e1 within a factor 2 of the thesis's 0.026 rad",
                0.013 <= p["rms_e1"] <= 0.052,
                f"{p['rms_e1']:.4f} rad",
            ),
            _claim(
                f"spec §3.3: the exact last step stays regular, b_eff = b0 (1 - beta) never changes sign, {tag}",
                p["beta_range"][1] < 1.0 or p["beta_range"][0] > 1.0,
                f"beta in [{p['beta_range'][0]:.3g}, {p['beta_range'][1]:.3g}]",
            ),
        ]
        if p.get("weight_bound") is not None:
            claims.append(
                _claim(
                    f"repair (4.7) on the weights: every ||P_s|| <= P_max,s sqrt(1+nu), {tag}",
                    bool(np.all(np.asarray(p["weight_norm_max"]) <= np.asarray(p["weight_ultimate_bound"]) * (1 + 1e-9))),
                    f"max ||P_s|| {np.round(p['weight_norm_max'], 3).tolist()}, bounds {np.round(p['weight_ultimate_bound'], 3).tolist()}",
                    kind="construction",
                )
            )
        if "theorem6" in p:
            claims += _theorem6_claims(tag, p["theorem6"])
        elif "remark25" in p:
            claims.append(_claim(f"Theorem 6's bounds (4.77)-(4.116), {tag}", None,
                                 "not evaluated without networks: the theorem is stated with the weight law (4.51)"))
        if "remark25" in p:
            claims.append(_remark25_claim(tag, p))
        if "estimate_rms_error_last_quarter" in p:
            first, last = np.asarray(p["estimate_rms_error_first_quarter"]), np.asarray(p["estimate_rms_error_last_quarter"])
            claims.append(
                _claim(
                    f"Fig. 4.1: {tag}'s RBF estimates identify the unknown lumps (RMS error, last quarter < first, every step)",
                    bool(np.all(last < first)),
                    f"first quarter {np.round(first, 3).tolist()}, last {np.round(last, 3).tolist()}, "
                    f"lump RMS {np.round(p['lump_rms'], 3).tolist()}",
                )
            )
    if "lemma2" in b:
        claims.append(_lemma2_claim(base, b))
    return claims


def _fmt(values, digits=3):
    return "[" + ", ".join(f"{v:.{digits}g}" for v in values) + "]"


def _theorem6_claims(tag, t6):
    """Theorem 6 on one run: the envelope (4.81) at every sample, the bounds B_i (4.84), and two of its hypotheses."""
    steps = t6["steps"]
    estimated = ("estimated from the run (the thesis gives neither): eps_f + d-bar = max|lump - Phi^T P| with P the "
                 "least-squares fit of the lump's state part" if t6["networks"] else
                 "estimated from the run (the thesis gives neither): eps_f + d-bar = max|lump| (no networks, P = 0)")
    per_step = "; ".join(f"i={i}: kappa {k:.3g}, E-bar {e:.3g}, max|e| {m:.3g}, max |e|/envelope {r:.2g}"
                         for i, k, e, m, r in zip(steps, t6["kappa"], t6["drive_max"], t6["max_abs_error"],
                                                  t6["envelope_ratio_max"], strict=True))
    lost = "" if t6["finite_samples"] == t6["samples"] else f" (only the {t6['finite_samples']} of {t6['samples']} samples before the run diverged)"
    claims = [_claim(
        f"Theorem 6, (4.81)/(4.92)/(4.100)/(4.108)/(4.115): every |e_i(t)| <= sqrt(c_max/c_min) ||xi_i(0)|| exp(-kappa_i t/2) "
        f"+ sqrt(2 E-bar_i/(kappa_i c_min)) at every sample, i = 1..{steps[-1]}, {tag}",
        all(h is True for h in t6["envelope_held"]),
        f"{per_step}{lost}. kappa_i of (4.79)/(4.90)/(4.99)/(4.107)/(4.114) with the run's gains; E-bar_i = the largest "
        f"E_i(t) of (4.77)/(4.89)/(4.98)/(4.103)/(4.107)/(4.114) along the run; {estimated} "
        f"({_fmt(t6['lumped_bound'])} for steps 2..{steps[-1]}); the ideal gains k* of (4.69) chain B_{{i+1}}",
    )]
    bound_txt = "; ".join(f"i={i}: t* {ts:.3g} s, B in [{lo:.3g}, {hi:.3g}], {d}"
                          for i, ts, lo, hi, d in zip(steps, t6["settling_time"], t6["bound_min"], t6["bound_sup"],
                                                      t6["bound_detail"], strict=True))
    held = t6["bound_held"]
    claims.append(_claim(
        f"Theorem 6, (4.84)/(4.94)/(4.102)/(4.110)/(4.116): every |e_i| is inside B_i(t) after the time t* the envelope (4.81) "
        f"implies (or, when t* is past the horizon {t6['horizon']:.3g} s, enters and stays), {tag}",
        None if any(h is None for h in held) else all(held),
        f"{bound_txt}. kappa_i2 = {t6['kappa_split']:g} kappa_i (the thesis leaves the split of (4.82) free); the same run "
        f"estimates as the envelope",
    ))
    kmax = t6["gain_bound"]
    over = [i for i, k in zip(steps, t6["ideal_gain"], strict=True) if k > kmax]
    claims.append(_claim(
        f"Theorem 6's hypothesis (the projection step of (4.75)-(4.113) needs k*_i inside Def. 16's set) and §4.7's "
        f"'k_ri fluctuate around their true values (4.68)': every ideal gain k*_i <= k_r,max = {kmax:g}, {tag}",
        not over,
        f"k* of (4.69) with the run's estimates: {_fmt(t6['ideal_gain'])} for i = 1..{steps[-1]} "
        f"({'above k_r,max at i = ' + str(over) if over else 'all inside'}); {estimated}",
    ))
    if t6["networks"]:
        info = np.asarray(t6["information_min"])
        claims.append(_claim(
            f"Theorem 6's hypothesis H_s = sum_l Phi_l Phi_l^T > 0 (the stack at full rank n_f + 1, Remark 24): "
            f"lambda_min(H_s) > 1e-12 lambda_max(H_s) at the end, every network, {tag}",
            bool(np.all(info > 1e-12 * np.asarray(t6["information_max"]))),
            f"lambda_min(H_s) {_fmt(info)}, lambda_max {_fmt(t6['information_max'])}, stored points {t6['stack_count']} "
            f"(steps 2..{steps[-1]})",
        ))
    return claims


def _approached(p, margin=0.1):
    """Whether z_{2n-1} came within `margin` x the bound of the barrier (else a barrier claim is not tested)."""
    return p["min_h"] <= margin * SAFE_BOUND


def _remark25_claim(tag, p):
    r = p["remark25"]
    unknown_bound = r["max_abs_D_error"] > r["Kb0"]  # Theorem 5's K_b >= eps_D-bar fails: Remark 25's regime
    tested = unknown_bound and _approached(p)
    return _claim(
        f"Remark 25: the TVRZCBF keeps |z3| <= 2π/5 with D unknown, even where Theorem 5's K_b >= eps_D-bar fails "
        f"(K_b0 = {r['Kb0']:g} below the run's max|D - D-hat|), {tag}",
        (p["min_h"] >= -1e-6) if tested else None,
        ("" if tested else ("max|D - D-hat| <= K_b0: Theorem 5 alone covers the run; " if not unknown_bound
                            else "the barrier was never approached (min h > 10 % of the bound); "))
        + f"max|D - D-hat| = {r['max_abs_D_error']:.3g}, max|D| = {r['max_abs_D']:.3g}, min h = {p['min_h']:.3g}",
    )


def _lemma2_claim(label, b):
    """Lemma 2 (Remark 26 with K_cons = 0): the plain ZCBF's violation of h is bounded by its disturbance."""
    r = b["lemma2"]
    # (4.60): h'' + a1 h' + a2 h >= -(|D|inf - K_cons); with real roots p1 p2 = a2 and h(0), h'(0) + p h(0) >= 0 the two
    # first-order comparisons give h >= -(|D|inf - K_cons)/a2 (derived; the thesis states the bound on h'' + a1 h' + a2 h).
    bound = max(r["max_abs_D"] - r["constant_gain"], 0.0) / r["alpha_h"]
    violation = max(-b["min_h"], 0.0)
    return _claim(
        f"Lemma 2 / Remark 26 (constant robust gain K_cons = {r['constant_gain']:g}, the plain ZCBF of '{label}'): "
        f"the violation max(-h) <= (||D||inf - K_cons)/alpha_h",
        violation <= bound,
        f"violation {violation:.3g} rad <= bound {bound:.3g} rad (||D||inf = {r['max_abs_D']:.3g} along the run, "
        f"alpha_h = {r['alpha_h']:g}); the bound on h is derived from (4.60) with the real CBF roots",
    )


@register_claims("ch4-sweep-flexible-joint")
def _sweep_claims(scenario, output):
    prop, base = _labels(scenario)
    p, b = output["results"][prop], output["results"][base]
    vp, vb = np.asarray(p["violation"]), np.asarray(b["violation"])
    return [
        _claim(
            "sweep: the proposed controller stays in the safe set in at least as many members as the baseline",
            np.sum(vp <= 1e-6) >= np.sum(vb <= 1e-6),
            f"safe members: proposed {int(np.sum(vp <= 1e-6))}, baseline {int(np.sum(vb <= 1e-6))} of {vp.size}",
        ),
        _claim(
            "sweep: the proposed controller tracks better (median RMS e1 over the grid)",
            np.nanmedian(p["rms_e1"]) < np.nanmedian(b["rms_e1"]),
            f"{np.nanmedian(p['rms_e1']):.4g} vs {np.nanmedian(b['rms_e1']):.4g} rad",
        ),
    ]
