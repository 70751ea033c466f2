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
from ..controllers._backstepping import BacksteppingTVRQP, StrictFeedbackModel, random_networks, to_z
from ..controllers._qp_clbf_fl import QPCLBFFL
from ..estimators import KinematicKalmanFilter
from ..plants._flexible_joint import FlexibleJoint
from ..sim import simulate
from ..sim._signals import AbstractDisturbance
from ._build import build_controller, build_disturbance, build_plant, build_reference, simulate_kwargs
from ._claims import _claim, register_claims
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
    return claims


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
