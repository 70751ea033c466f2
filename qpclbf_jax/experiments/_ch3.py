"""Chapter 3 registrations: foot-leg and crane plants, QP-IRCLF and its baselines, Tables 3.1–3.2, the sweep.

Runners:
- `ch3_table`: every variant once under one condition (1–4); writes the Table 3.1/3.2 column next to the
  thesis's numbers (`<name>_table.md`), the thesis-style figures and the claims.
- `ch3_sweep`: uncertainty × push grid for every variant, one vmapped call each; which members fall.
"""

import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._compile import filter_jit
from ..controllers._qp_irclf import QPIRCLF, RECORDING_RULES, U_LOOPS, error_state_clf
from ..controllers._qp_rclf import QPRCLF, AdaptiveQPRCLF
from ..estimators import ExactAccelerations, KinematicKalmanFilter
from ..laws._concurrent_learning import ConcurrentLearning
from ..laws._robust_gain import AdaptiveRobustGain
from ..plants._crane import HoistingCrane, OverheadCrane
from ..plants._foot_leg import FootLeg
from ..sim import GaussianNoise, RectangularPush, SumDisturbance, simulate
from ._build import (
    build_controller,
    build_disturbance,
    build_plant,
    build_reference,
    simulate_kwargs,
)
from ._claims import _claim, register_claims
from ._registry import (
    ControllerType,
    Field,
    PlantType,
    fail,
    register_controller,
    register_plant,
    register_runner,
)

# --------------------------------------------------------------------------------------------- plants
_FOOT_LEG_FIELDS = {
    "m_f": Field("number", 2.0, positive=True, doc="foot mass (kg)"),
    "m_l": Field("number", 36.0, positive=True, doc="leg mass (kg)"),
    "l_cm": Field("number", 0.5, positive=True, doc="ankle to leg CoM (m)"),
    "delta": Field("number", 0.2, positive=True, doc="ankle to foot tip (m)"),
    "k": Field("number", 5850.0, positive=True, doc="spring stiffness (N/m)"),
    "I_l": Field("number", 3.0, positive=True, doc="leg inertia about its CoM"),
    "I_f": Field("number", 3.0, positive=True, doc="foot inertia about the ankle"),
    "c_g": Field("number", 400.0, nonnegative=True, doc="ground damping (N s/m)"),
    "g": Field("number", 9.81, positive=True),
    "parameter_scale": Field("number", 1.0, positive=True, doc="all parameters but g multiplied by this (nominal = true/(1+Δ))"),
}
_CRANE_FIELDS = {
    "cart_mass": Field("number", 10.0, positive=True), "payload_mass": Field("number", 2.0, positive=True),
    "length": Field("number", 1.0, positive=True), "g": Field("number", 9.81, positive=True),
    "parameter_scale": Field("number", 1.0, positive=True, doc="masses and length multiplied by this"),
}


def _build_foot_leg(spec):
    plant = FootLeg(**{k: spec[k] for k in _FOOT_LEG_FIELDS if k != "parameter_scale"})
    return plant.scaled(spec["parameter_scale"]) if spec["parameter_scale"] != 1.0 else plant


def _build_crane(spec):
    plant = OverheadCrane(**{k: spec[k] for k in _CRANE_FIELDS if k != "parameter_scale"})
    return plant.scaled(spec["parameter_scale"]) if spec["parameter_scale"] != 1.0 else plant


_HOISTING_CRANE_FIELDS = {
    "cart_mass": Field("number", 10.0, positive=True), "payload_mass": Field("number", 2.0, positive=True),
    "hoist_mass": Field("number", 1.0, positive=True, doc="drum inertia / radius^2 (kg)"), "g": Field("number", 9.81, positive=True),
    "parameter_scale": Field("number", 1.0, positive=True, doc="every mass multiplied by this"),
}


def _build_hoisting_crane(spec):
    plant = HoistingCrane(**{k: spec[k] for k in _HOISTING_CRANE_FIELDS if k != "parameter_scale"})
    return plant.scaled(spec["parameter_scale"]) if spec["parameter_scale"] != 1.0 else plant


register_plant("foot_leg", PlantType(fields=_FOOT_LEG_FIELDS, build=_build_foot_leg, state_dim=6,
                                     perturb=lambda p, scale=1.0: p.scaled(scale), sweep_axes={"scale": 0.0}))
register_plant("crane", PlantType(fields=_CRANE_FIELDS, build=_build_crane, state_dim=4,
                                  perturb=lambda p, scale=1.0: p.scaled(scale), sweep_axes={"scale": 0.0}))
register_plant("hoisting_crane", PlantType(fields=_HOISTING_CRANE_FIELDS, build=_build_hoisting_crane, state_dim=6,
                                           perturb=lambda p, scale=1.0: p.scaled(scale), sweep_axes={"scale": 0.0}))

# --------------------------------------------------------------------------------------------- controllers
_COMMON = {
    "Q": Field("spd", [[1.0, 0.0], [0.0, 1.0]], doc="CARE weight (2 n_a square)"),
    "decay_rate": Field("number", 1.0, positive=True, doc="alpha_Q of (3.25)"),
    "slack_weight": Field("number", 10.0, positive=True, doc="l_rclf of (3.41)"),
    "bound_slack_weight": Field("number", 1.0, positive=True, doc="l_cont of (3.41)"),
    "u_min": Field("number", None, doc="lower input bound (every active input)"),
    "u_max": Field("number", None, doc="upper input bound (every active input)"),
    "kf_jerk": Field("number", 100.0, positive=True, doc="white-jerk intensity q_j (spec §9 #14)"),
    "kf_position_std": Field("number", 1e-4, positive=True), "kf_velocity_std": Field("number", 1e-3, positive=True),
    "kf_lag": Field("int", 50, positive=True, doc="fixed-point smoother lag N_s"),
}
_LEARNING = {
    "eta1": Field("vector", None, nonnegative=True, doc="eta_1 diagonal"),
    "eta2": Field("vector", None, nonnegative=True, doc="eta_2 diagonal"),
    "capacity": Field("int", 31, positive=True), "record_every": Field("int", 10, positive=True),
    "record_threshold": Field("number", 0.1, positive=True, doc="relative novelty threshold"),
    "recording": Field("string", "novelty", choices=RECORDING_RULES,
                       doc="'novelty' (Remark 16 as written) or 'prediction_error' (also reject points the current estimate does not predict)"),
    "record_outlier_factor": Field("number", 4.0, positive=True, doc="kappa of 'prediction_error': pass if |error| <= kappa x running RMS"),
    "record_scale_rate": Field("number", 0.05, positive=True, doc="lambda of the running error scale of 'prediction_error' (<= 1)"),
}
_U_LOOP = {"u_loop": Field("string", "previous", choices=U_LOOPS,
                           doc="'previous': U = diag(u_{k-1}) (spec §9 #20); 'exact': solve the U algebraic loop (spec §4.1)"),
           "record_start": Field("number", 0.0, nonnegative=True, doc="no recording candidate before this time (s)")}
_GAIN = {"Kr0": Field("number", 1.0, positive=True), "Kr_init": Field("number", 1.0, nonnegative=True),
         "Kr_max": Field("number", 3.0, positive=True), "Kr_nu": Field("number", 0.1, positive=True)}


def _check(where, spec):
    for name in ("u_min", "u_max"):
        if spec[name] is None:
            fail(f"{where}.{name}", "required (vector)")
    if not spec["u_min"] < spec["u_max"]:
        fail(f"{where}.u_max", f"expected u_min < u_max componentwise, got {spec['u_min']} and {spec['u_max']}")
    if "Kr_init" in spec and spec["Kr_init"] > spec["Kr_max"]:
        fail(f"{where}.Kr_init", f"expected Kr(0) <= Kr_max = {spec['Kr_max']} (3.36), got {spec['Kr_init']}")
    for name in ("eta1", "eta2"):
        if name in spec and spec[name] is None:
            fail(f"{where}.{name}", "required (vector)")
    if "record_scale_rate" in spec and not spec["record_scale_rate"] <= 1.0:
        fail(f"{where}.record_scale_rate", f"expected a value in (0, 1], got {spec['record_scale_rate']}")


def _common(spec, model, reference):
    na = model.num_active
    return dict(reference=reference, model=model, clf=error_state_clf(jnp.asarray(spec["Q"]), spec["decay_rate"], na),
                estimator=KinematicKalmanFilter(spec["sample_period"], spec["kf_jerk"], spec["kf_position_std"], spec["kf_velocity_std"],
                                                lag=spec["kf_lag"]),
                u_min=jnp.full((na,), spec["u_min"]), u_max=jnp.full((na,), spec["u_max"]), slack_weight=spec["slack_weight"],
                bound_slack_weight=spec["bound_slack_weight"], dt=spec["sample_period"])


def _learning(spec):
    return dict(learning=ConcurrentLearning(jnp.asarray(spec["eta1"]), jnp.asarray(spec["eta2"])), capacity=spec["capacity"],
                record_every=spec["record_every"], record_threshold=spec["record_threshold"], recording=spec["recording"],
                record_outlier_factor=spec["record_outlier_factor"], record_scale_rate=spec["record_scale_rate"])


register_controller("qp_irclf", ControllerType(
    fields={**_COMMON, **_LEARNING, **_GAIN, **_U_LOOP}, check=_check,
    build=lambda spec, model, reference: QPIRCLF(**_common(spec, model, reference), **_learning(spec), u_loop=spec["u_loop"],
                                                 record_start=spec["record_start"],
                                                 robust_gain=AdaptiveRobustGain(spec["Kr0"], spec["Kr_init"], spec["Kr_max"], spec["Kr_nu"])),
))
register_controller("adaptive_qp_rclf", ControllerType(
    fields={**_COMMON, **_LEARNING, "robust_gain": Field("number", 1.0, nonnegative=True)}, check=_check,
    build=lambda spec, model, reference: AdaptiveQPRCLF(**_common(spec, model, reference), **_learning(spec),
                                                        robust_gain=spec["robust_gain"]),
))
register_controller("qp_rclf", ControllerType(
    fields={**_COMMON, "robust_gain": Field("number", 1.0, nonnegative=True)}, check=_check,
    build=lambda spec, model, reference: QPRCLF(**_common(spec, model, reference), robust_gain=spec["robust_gain"]),
))


# --------------------------------------------------------------------------------------------- analysis
def measurement_noise(plant, position_std=1e-4, velocity_std=1e-3, dt=1e-3, seed=0):
    r"""White noise on $[q, \dot q]$ (spec §9 #14, #28)."""
    n = plant.num_dof
    return GaussianNoise(jax.random.PRNGKey(seed), jnp.asarray([position_std] * n + [velocity_std] * n), dt)


def true_xi(plant, b0, xs, us):
    r"""$\xi = \Psi\Upsilon$ with the true accelerations (no disturbance) and parameters, at each saved sample."""
    n = plant.num_dof
    upsilon = plant.augmented_parameters(b0)

    def one(x, u):
        q, qd = x[:n], x[n:]
        qdd = plant.accelerations(q, qd, u, jnp.zeros((n,), x.dtype))
        return plant.augmented_regressor(q, qd, qdd, u) @ upsilon

    return jax.vmap(one)(xs, us)


def run_metrics(plant, model, traj, kind: str, fall_after: float = 0.5) -> dict:
    """The Table 3.1/3.2 rows of one run (spec §7.1 Metrics); jittable (used inside the vmapped sweep)."""
    m = traj.metrics
    n = plant.num_dof
    xs, us, ts = traj.xs, traj.us, traj.ts
    out = {"RMSEt": m.rmse[0] + m.rmse_rate[0], "umax": m.peak_u[0], "RMSu": m.rms_u[0], "diverged": traj.diverged,
           "lost": m.lost, "peak_tracking_error": m.peak_tracking_error,
           "peak_u": jnp.max(m.peak_u)}  # `peak_u`: every input, for the generic input-bound claim
    # The generic columns of `format_table` (first component), so the sweep's output prints like the others.
    out.update({f: jnp.ravel(getattr(m, f))[0] for f in ("rmse", "rmse_rate", "rms_u", "barrier_violation", "relaxed_fraction")})
    b0 = model.control_map(jnp.zeros((n,), xs.dtype))
    xi = true_xi(plant, b0, xs, us)
    xi_hat = traj.discrete_states.v_ad
    out["RMSExi"] = jnp.sqrt(jnp.mean(jnp.sum((xi - xi_hat) ** 2, axis=-1))) if kind != "none" else jnp.nan
    # Against what the controller can know: ξ on its own accelerations, Ψ̂Υ (true Υ, the KF's q̈̂ and the U it used), so
    # that only the parameter error Ψ̂Υ̃ (ε_Υ of (3.19)) is left, not the KF's acceleration error inside Ψ̂.
    xi_known = jnp.einsum("sap,p->sa", traj.discrete_states.regressor, plant.augmented_parameters(b0))
    out["RMSExi_known"] = jnp.sqrt(jnp.mean(jnp.sum((xi_known - xi_hat) ** 2, axis=-1))) if kind != "none" else jnp.nan
    if isinstance(plant, FootLeg):
        F = jax.vmap(plant.spring_forces)(xs[:, :n], xs[:, n:])
        late = (ts > fall_after)[:, None]
        out.update(Fsr_max=F[:, 0].max(), Fsl_max=F[:, 1].max(), Fsr_min=F[:, 0].min(), Fsl_min=F[:, 1].min(),
                   Fsr_min_late=jnp.where(late[:, 0], F[:, 0], jnp.inf).min(),
                   Fsl_min_late=jnp.where(late[:, 0], F[:, 1], jnp.inf).min())
        out["fell"] = jnp.minimum(out["Fsr_min_late"], out["Fsl_min_late"]) < 0
        out["lost"] = m.lost | out["fell"]  # a fall is the foot-leg's way of losing the task
    else:
        out["theta_max"] = jnp.abs(xs[:, 0]).max()
    return out


_KIND = {"qp_irclf": "augmented", "adaptive_qp_rclf": "physical", "qp_rclf": "none"}


def _noise(scenario, plant):
    exp = scenario.experiment
    if not exp.get("measurement_noise", True):
        return None
    return measurement_noise(plant, exp.get("noise_position_std", 1e-4), exp.get("noise_velocity_std", 1e-3),
                             scenario.simulation["dt"], exp.get("noise_seed", 0))


TABLE_ROWS = {"foot_leg": ["RMSEt", "umax", "RMSu", "Fsr_max", "Fsl_max", "Fsr_min", "Fsl_min", "Fsr_min_late", "Fsl_min_late", "RMSExi",
                           "RMSExi_known"],
              "crane": ["RMSEt", "umax", "RMSu", "RMSExi", "RMSExi_known", "theta_max"],
              "hoisting_crane": ["rmse_a1", "rmse_a2", "tail_error_a1", "tail_error_a2", "peak_u_a1", "peak_u_a2", "RMSExi",
                                 "RMSExi_known", "theta_max", "l_min"]}


# Column of `[thesis.table]` rows ([proposed, adaptive, baseline]) that a variant of each type is compared with.
_THESIS_COLUMN = {"qp_irclf": 0, "adaptive_qp_rclf": 1, "qp_rclf": 2}


def format_ch3_table(scenario, results) -> str:
    """Markdown table: ours next to the thesis's (`[thesis.table]`: row -> [proposed, adaptive, baseline]).

    Each variant is set beside the thesis's column of its controller type, so a second variant of one type (e.g.
    the proposed controller with the literal recording rule) sits next to the same thesis numbers.
    """
    rows = TABLE_ROWS[scenario.plant["type"]]
    thesis = scenario.thesis.get("table", {})
    labels = list(results)
    types = {v["label"]: v["type"] for v in scenario.variants}
    head = "| metric | " + " | ".join(f"{lbl} (ours / thesis)" for lbl in labels) + " |"
    lines = [f"### {scenario.title} ({scenario.figure})", "", head, "|" + "---|" * (len(labels) + 1)]
    for row in rows:
        cells = []
        for lbl in labels:
            ours = float(results[lbl][row])
            column = thesis.get(row)
            th = column[_THESIS_COLUMN[types[lbl]]] if column is not None and lbl in types else None
            cells.append(f"{ours:.4g} / {'-' if th is None else th}")
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


@register_runner("ch3_table")
def run_table(scenario, out_dir: Path, progress):
    """Every variant once under one condition; Table 3.1/3.2 column, figures (Figs. 3.3–3.4, 3.6)."""
    plant, model = build_plant(scenario.plant), build_plant(scenario.model)
    reference = build_reference(scenario.reference)
    disturbance = build_disturbance(scenario.disturbances)
    kwargs = simulate_kwargs(scenario.simulation)
    x0 = jnp.asarray(scenario.simulation["x0"])
    noise = _noise(scenario, plant)
    results, trajectories, timings = {}, {}, {}
    exact_check = scenario.experiment.get("exact_acceleration_check", False)
    proposed = next((v for v in scenario.variants if v["type"] == "qp_irclf"), None)

    def build(variant, oracle_enabled=0.0):
        controller = build_controller(variant, model, reference, scenario.simulation["dt"])
        if exact_check and variant is proposed:
            # The oracle rides along switched off (the filter's accelerations bit for bit), so that the exact-acceleration
            # rerun changes a leaf only and reuses this compiled simulation.
            controller = with_acceleration_oracle(controller, plant, oracle_enabled)
        return controller

    for i, variant in enumerate(scenario.variants):
        controller = build(variant)
        progress(f"variant {i + 1}/{len(scenario.variants)} '{variant['label']}': simulating (compiling first)...")
        start = time.perf_counter()
        traj = simulate(plant, controller, x0, disturbance=disturbance, measurement_noise=noise, **kwargs)
        jax.block_until_ready(traj)
        timings[variant["label"]] = {"seconds_including_compile": time.perf_counter() - start}
        metrics = jax.tree_util.tree_map(np.asarray, run_metrics(plant, model, traj, _KIND[variant["type"]],
                                                                 scenario.experiment.get("fall_after", 0.5)))
        std = {f: np.asarray(getattr(traj.metrics, f)).reshape(-1)[0] for f in
               ("rmse", "rmse_rate", "rms_u", "peak_u", "barrier_violation", "relaxed_fraction", "saturation_fraction")}
        final = traj.final_controller_state[1]
        results[variant["label"]] = {**std, **metrics, "estimate_final": np.asarray(final.estimate),
                                     "Kr_final": float(final.robust_gain), "Kr_max_reached": float(np.max(traj.discrete_states.robust_gain)),
                                     "Kr_mid": float(gain_at(traj.ts, traj.discrete_states.robust_gain, 0.5 * scenario.simulation["t_final"])),
                                     "stack_count": int(final.stack.count), "stack_sigma_min": float(final.stack.sigma_min()),
                                     **coordinate_metrics(plant, traj)}
        trajectories[variant["label"]] = traj
        progress(f"  done in {timings[variant['label']]['seconds_including_compile']:.1f} s")
    figures = plot_ch3(scenario, plant, model, reference, trajectories, out_dir)
    extra = quasi_static_figure(scenario, plant, out_dir) if isinstance(plant, FootLeg) else {}
    figures += extra.pop("figures", [])
    if plant.num_active > 1:  # `plot_ch3` draws the first active coordinate only
        figures.append(plot_active_coordinates(scenario, plant, reference, trajectories, out_dir))
    table = format_ch3_table(scenario, results)
    (out_dir / f"{scenario.name}_table.md").write_text(table + "\n")
    progress("\n" + table)
    upsilon = np.asarray(plant.augmented_parameters(model.control_map(jnp.zeros((plant.num_dof,)))))
    output = {"results": results, "timings": timings, "figures": [*figures, f"{scenario.name}_table.md"],
              "true_upsilon": upsilon, "loop_gain": float(plant.loop_gain(jnp.zeros((plant.num_dof,)))[0, 0]), **extra}
    factor = scenario.experiment.get("decay_rate_check_factor", 0.0)
    if factor > 0 and proposed is not None:
        # Remark 19: the proposed controller once more at factor x alpha_Q, all else equal. Only a leaf of the
        # controller changes, so the compiled simulation is reused: the cost is one run, no compile.
        rate = factor * proposed["decay_rate"]
        label = f"{proposed['label']} at alpha_Q = {rate:g}"
        progress(f"Remark 19 check: '{label}': simulating...")
        start = time.perf_counter()
        controller = build_controller({**proposed, "decay_rate": rate}, model, reference, scenario.simulation["dt"])
        if exact_check:
            controller = with_acceleration_oracle(controller, plant, 0.0)
        trajectories[label] = jax.block_until_ready(simulate(plant, controller, x0, disturbance=disturbance, measurement_noise=noise,
                                                             **kwargs))
        timings[label] = {"seconds_including_compile": time.perf_counter() - start}
        output["decay_rate_check"] = {"base": proposed["label"], "check": label, "decay_rates": [proposed["decay_rate"], rate]}
    if exact_check and proposed is not None:
        # Theorem 4 / Remark 18: the proposed controller once more with the true plant's accelerations (an oracle) and
        # noise-free measurements, all else equal. The noise keeps its structure with a zero std and the oracle is
        # switched on by a leaf, so the compiled simulation is reused: one run, no compile.
        label = f"{proposed['label']}, exact accelerations (oracle), no noise"
        progress(f"Theorem 4 check: '{label}': simulating...")
        start = time.perf_counter()
        quiet = None if noise is None else eqx.tree_at(lambda n: n.std, noise, jnp.zeros_like(noise.std))
        trajectories[label] = jax.block_until_ready(simulate(plant, build(proposed, 1.0), x0, disturbance=disturbance,
                                                             measurement_noise=quiet, **kwargs))
        timings[label] = {"seconds_including_compile": time.perf_counter() - start}
        output["exact_acceleration_check"] = {"base": proposed["label"], "check": label}
    # The saved trajectories, for the theorem checks of the claims (not written to the JSON).
    output["trajectories"] = trajectories
    return output


def with_acceleration_oracle(controller, plant, enabled):
    """`controller` with the ORACLE `estimators.ExactAccelerations(plant, enabled)` attached (Theorem 4 checks only)."""
    return eqx.tree_at(lambda c: c.acceleration_oracle, controller, ExactAccelerations(plant, enabled), is_leaf=lambda x: x is None)


def plot_ch3(scenario, plant, model, reference, trajectories, out_dir: Path) -> list[str]:
    """Thesis-style figures of Figs. 3.3, 3.4 and 3.6.

    Fig. 3.3 / 3.6: states, quasi-static trajectories, phase portrait, torque; Fig. 3.4: K_r with its bound
    (3.36), ξ vs ξ̂.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    n, l = plant.num_dof, plant.num_passive
    foot = isinstance(plant, FootLeg)
    fig, axs = plt.subplots(3, 2, figsize=(12, 10))
    axs = axs.ravel()
    ts0 = np.asarray(next(iter(trajectories.values())).ts)
    ref = np.asarray(jax.vmap(lambda t: reference.value(t))(jnp.asarray(ts0)))[:, 0]
    if foot:
        y_e, th_e, _, _ = plant.quasi_static_equilibrium(jnp.asarray(ref))
        axs[0].plot(ts0, np.asarray(th_e), "k--", lw=1, label="θ quasi-static")
        axs[0].axhline(float(y_e[0]), color="gray", ls="--", lw=1, label="y quasi-static")
    axs[1].plot(ts0, ref, "k--", lw=1, label="reference")
    b0 = model.control_map(jnp.zeros((n,)))
    for label, traj in trajectories.items():
        ts, xs, us = np.asarray(traj.ts), np.asarray(traj.xs), np.asarray(traj.us)
        for j in range(l):
            axs[0].plot(ts, xs[:, j], lw=0.8, label=f"{label}: q_u[{j}]")
        axs[1].plot(ts, xs[:, l], lw=0.8, label=label)
        axs[2].plot(xs[:, l], xs[:, n + l], lw=0.5, label=label)
        axs[3].plot(ts, us[:, 0], lw=0.5, label=label)
        ds = traj.discrete_states
        axs[4].plot(ts, np.asarray(ds.robust_gain), label=label)
        if not np.allclose(np.asarray(ds.v_ad), 0.0):
            xi = np.asarray(true_xi(plant, b0, traj.xs, traj.us))[:, 0]
            axs[5].plot(ts, xi, "k", lw=0.5)
            axs[5].plot(ts, np.asarray(ds.v_ad)[:, 0], lw=0.5, label=f"{label}: ξ̂ (v_ad)")
    for v in scenario.variants:
        if v["type"] == "qp_irclf":
            axs[4].axhline(v["Kr_max"] * np.sqrt(1 + v["Kr_nu"]), color="r", ls=":", label="Kr_max sqrt(1+ν)")
        axs[3].axhline(v["u_max"], color="r", ls=":", lw=0.8)
        axs[3].axhline(v["u_min"], color="r", ls=":", lw=0.8)
    titles = ["passive states" + (" (y, θ) and quasi-static" if foot else " (θ)"), "active coordinate vs reference",
              "phase portrait (q_a, q̇_a)", "input u", "robust gain K_r", "ξ (black) vs ξ̂"]
    for ax, title in zip(axs, titles):
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, loc="upper right")
    fig.suptitle(f"{scenario.title} ({scenario.figure})")
    fig.tight_layout()
    path = out_dir / f"{scenario.name}_trajectories.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    names = [path.name]
    if foot:
        fig, ax = plt.subplots(figsize=(9, 4))
        for label, traj in trajectories.items():
            xs = traj.xs
            F = np.asarray(jax.vmap(plant.spring_forces)(xs[:, :n], xs[:, n:]))
            ax.plot(np.asarray(traj.ts), F[:, 0], lw=0.6, label=f"{label}: F_sr")
            ax.plot(np.asarray(traj.ts), F[:, 1], lw=0.6, ls="--", label=f"{label}: F_sl")
        ax.axhline(0.0, color="r", lw=1)
        ax.set_xlabel("t (s)")
        ax.set_ylabel("spring force (N); < 0 = fall")
        ax.legend(fontsize=6)
        fig.tight_layout()
        path = out_dir / f"{scenario.name}_forces.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        names.append(path.name)
    return names


# --------------------------------------------------------------------------------------------- several active coordinates
def coordinate_metrics(plant, traj) -> dict:
    r"""Per active coordinate `i` (1-based): `rmse_a<i>` (over the metrics window), `peak_u_a<i>`, `tail_error_a<i>`.

    `tail_error_a<i>` is $\max |e_i|$ over the second half of the saved run (the window of the n_a > 1 tracking
    claim); `q_min` / `q_max` are the extremes of every coordinate (e.g. the rope length of the hoisting crane).
    """
    ts = np.asarray(traj.ts)
    e = np.abs(np.asarray(traj.diagnostics.tracking_error)).reshape(ts.shape[0], -1)
    tail = ts >= 0.5 * ts[-1]
    q = np.asarray(traj.xs)[:, : plant.num_dof]
    out = {"q_min": q.min(axis=0), "q_max": q.max(axis=0)}
    for i in range(plant.num_active):
        out[f"rmse_a{i + 1}"] = float(np.ravel(traj.metrics.rmse)[i])
        out[f"peak_u_a{i + 1}"] = float(np.ravel(traj.metrics.peak_u)[i])
        out[f"tail_error_a{i + 1}"] = float(e[tail, i].max())
    if isinstance(plant, HoistingCrane):
        out["l_min"] = float(q[:, 2].min())
    return out


def plot_active_coordinates(scenario, plant, reference, trajectories, out_dir: Path) -> str:
    """Every active coordinate against its reference, its tracking error and its input (one row each), plus q_u."""
    from ._plots import plot_active_tracking

    path = out_dir / f"{scenario.name}_active_coordinates.png"
    names = {HoistingCrane: (["swing angle theta (rad)"], ["cart x (m)", "rope length l (m)"], ["cart force u_x (N)", "hoist force u_l (N)"])}
    n, l = plant.num_dof, plant.num_passive
    passive, active, inputs = names.get(type(plant), ([f"q_u[{j}]" for j in range(l)], [f"q_a[{i}]" for i in range(n - l)],
                                                      [f"u[{i}]" for i in range(n - l)]))
    plot_active_tracking(f"{scenario.title} ({scenario.figure})", plant, reference, trajectories, scenario.variants,
                         (passive, active, inputs), path)
    return path.name


# Tracking claim of the n_a > 1 example ([proposals] tracking_bound / swing_bound of its scenario).
ACTIVE_TRACKING_BOUND = 0.05
SWING_BOUND = np.pi / 4
ROPE_MIN = 0.5


def multi_active_claims(scenario, output, tag: str) -> list:
    """Claims of a Ch.3 run with n_a > 1: per-coordinate tracking, the passive swing and rope bounded, better than the baseline."""
    prop, _, base = _labels(scenario)
    res = output["results"]
    na = sum(1 for key in res[prop] if key.startswith("tail_error_a"))
    claims = [_claim(f"{tag}: the plant has more than one actuated coordinate (n_a = {na})", na > 1,
                     f"{na} active coordinates tracked", kind="construction")]
    tails = [res[prop][f"tail_error_a{i + 1}"] for i in range(na)]
    claims.append(_claim(f"{tag}: '{prop}' keeps every active coordinate within {ACTIVE_TRACKING_BOUND:g} of its reference over "
                         f"the second half (max |e_i|, t >= T/2)", max(tails) <= ACTIVE_TRACKING_BOUND,
                         ", ".join(f"max |e_{i + 1}| = {t:.4g}" for i, t in enumerate(tails))))
    if base is not None:
        ours = [res[prop][f"rmse_a{i + 1}"] for i in range(na)]
        theirs = [res[base][f"rmse_a{i + 1}"] for i in range(na)]
        claims.append(_claim(f"{tag}: '{prop}' tracks every active coordinate better (RMS e_i) than '{base}'",
                             all(a < b for a, b in zip(ours, theirs, strict=True)),
                             "; ".join(f"e_{i + 1}: {a:.4g} vs {b:.4g}" for i, (a, b) in enumerate(zip(ours, theirs, strict=True)))))
    for v in scenario.variants:
        r = res[v["label"]]
        if "l_min" in r:
            claims.append(_claim(f"{tag}: '{v['label']}' keeps the payload below the trolley and its swing bounded "
                                 f"(|theta| <= pi/4, l >= {ROPE_MIN:g} m)", r["theta_max"] <= SWING_BOUND and r["l_min"] >= ROPE_MIN,
                                 f"max |theta| = {r['theta_max']:.4g} rad, min l = {r['l_min']:.4g} m"))
    return claims


@register_claims("ch3-hoisting-crane-two-inputs")
def _hoisting_crane_claims(scenario, output):
    tag = "n_a = 2"
    return multi_active_claims(scenario, output, tag) + _gain_claims(scenario, output, tag) + _stack_claims(scenario, output, tag)


# --------------------------------------------------------------------------------------------- quasi-static equilibria
def quasi_static_branch(plant, q_active: jnp.ndarray, q_passive_start: jnp.ndarray, iterations: int = 20):
    r"""Quasi-static equilibria (3.64): the roots $q_u$ of $\Phi_u(q_u, q_a) = 0$ at $\dot q = 0$ along a path of $q_a$.

    Newton's method on the passive rows of the plant's own $\Phi = \nabla\mathcal V - F_{nc}$ (its Jacobian by
    `jax.jacfwd`), a fixed number of steps per point (vmappable, no `while_loop`), continued along `q_active`:
    each point starts from the previous root, so the branch through `q_passive_start` is followed and not a
    neighbouring one. Nothing of the foot-leg's closed form (3.64)–(3.65) is used, so it checks that form.

    Args:
        plant: An `AbstractUnderactuatedPlant`.
        q_active: Active positions, shape `(k, n_a)`, ordered along the path (e.g. outward from 0).
        q_passive_start: Passive positions near the first root, shape `(l,)`.
        iterations: Newton steps per point (static).

    Returns:
        `(q_u, residual, stiffness)`: roots `(k, l)`, $\lVert\Phi_u\rVert$ at them `(k,)`, and the eigenvalues of
        $\partial\Phi_u/\partial q_u$ `(k, l)` (all > 0: a stable equilibrium of the passive coordinates).
    """
    l = plant.num_passive

    def phi_u(q_u, q_a):
        q = jnp.concatenate([q_u, q_a])
        return plant.generalized_forces(q, jnp.zeros_like(q))[:l]

    def newton(q_u, q_a):
        def step(q_u, _):
            return q_u - jnp.linalg.solve(jax.jacfwd(phi_u)(q_u, q_a), phi_u(q_u, q_a)), None

        return jax.lax.scan(step, q_u, None, length=iterations)[0]

    def along(q_u, q_a):
        root = newton(q_u, q_a)
        return root, root

    roots = jax.lax.scan(along, q_passive_start, q_active)[1]
    residual = jax.vmap(lambda r, a: jnp.linalg.norm(phi_u(r, a)))(roots, q_active)
    # ∂Φ_u/∂q_u is the passive block of the Hessian of V (minus ∂F_nc/∂q_u, zero at rest): symmetric.
    stiffness = jax.vmap(lambda r, a: jnp.linalg.eigvalsh(jax.jacfwd(phi_u)(r, a)))(roots, q_active)
    return roots, residual, stiffness


def _foot_leg_quasi_static(plant, alpha_max, num):
    """Both halves of the foot-leg's QSE branch, outward from alpha = 0, in one vmapped call."""
    half = jnp.linspace(0.0, alpha_max, num)
    paths = jnp.stack([half, -half])[:, :, None]  # (2 directions, num, n_a = 1)
    start = jnp.zeros((plant.num_passive,), half.dtype)
    roots, residual, stiffness = jax.vmap(lambda p: quasi_static_branch(plant, p, start))(paths)
    q = jnp.concatenate([roots, paths], axis=-1)
    forces = jax.vmap(jax.vmap(lambda q: plant.spring_forces(q, jnp.zeros_like(q))))(q)
    return paths[..., 0], roots, residual, stiffness, forces


_foot_leg_quasi_static_call = filter_jit(_foot_leg_quasi_static)


def _first_crossing(alpha, margin):
    """|alpha| at the first zero crossing of `margin` (> 0 inside) along one half-branch, by linear interpolation."""
    outside = np.flatnonzero(margin < 0)
    if outside.size == 0:
        return float("nan")  # no crossing within the computed interval
    i = outside[0]
    if i == 0:
        return 0.0
    a0, a1, m0, m1 = alpha[i - 1], alpha[i], margin[i - 1], margin[i]
    return float(abs(a0 + (a1 - a0) * m0 / (m0 - m1)))


def foot_leg_stabilisation_range(plant, alpha_max: float = 0.4, num: int = 801) -> dict:
    r"""The QSE curves of Fig. 3.2 and the stabilisation range (3.64)–(3.65), by `quasi_static_branch`.

    The range is where both quasi-static spring forces push, $\min(F_{sre}, F_{sle}) \ge 0$; its ends are the
    first sign changes along each half of the branch, linearly interpolated (grid step `alpha_max / (num - 1)`).

    Returns:
        A dict of numpy arrays sorted by $\alpha_0$ (`alpha`, `y_e`, `theta_e`, `F_sre`, `F_sle`, `residual`,
        `stiffness_min`) and the range ends `alpha_low`, `alpha_high` (nan: no end within `alpha_max`).
    """
    paths, roots, residual, stiffness, forces = (np.asarray(a) for a in _foot_leg_quasi_static_call(plant, float(alpha_max), int(num)))
    ends = [_first_crossing(paths[d], forces[d].min(axis=-1)) for d in range(2)]
    order = np.argsort(np.concatenate([paths[1][::-1], paths[0][1:]]))

    def joined(a):  # negative half reversed, then the positive half without its repeated alpha = 0
        return np.concatenate([a[1][::-1], a[0][1:]])[order]

    return {"alpha": joined(paths), "y_e": joined(roots[..., 0]), "theta_e": joined(roots[..., 1]),
            "F_sre": joined(forces[..., 0]), "F_sle": joined(forces[..., 1]), "residual": joined(residual),
            "stiffness_min": joined(stiffness.min(axis=-1)), "alpha_low": -ends[1], "alpha_high": ends[0]}


# The thesis's stabilisation range, read off Fig. 3.2 (§3.5), and the reading precision of a figure's axis.
THESIS_STABILISATION_RANGE = 0.27
FIGURE_READING_TOLERANCE = 0.005


def quasi_static_figure(scenario, plant, out_dir: Path) -> dict:
    """Fig. 3.2 of the true foot-leg plant (`<name>_fig3_2_quasi_static.png`) and its numbers for the claims."""
    from ._plots import plot_quasi_static

    qse = foot_leg_stabilisation_range(plant)
    amplitude = float(np.max(np.abs(scenario.reference.get("amplitude", [0.0]))))
    path = out_dir / f"{scenario.name}_fig3_2_quasi_static.png"
    plot_quasi_static(scenario.title, qse, amplitude, path)
    summary = {"alpha_low": qse["alpha_low"], "alpha_high": qse["alpha_high"], "reference_amplitude": amplitude,
               "closed_form_alpha_star": float(plant.stabilisation_range()), "max_residual": float(qse["residual"].max()),
               "min_stiffness": float(qse["stiffness_min"].min())}
    return {"figures": [path.name], "quasi_static": summary}


def quasi_static_claims(scenario, output, tag: str) -> list:
    """Fig. 3.2 / (3.64)–(3.65): our stabilisation range against the thesis's ±0.27 rad, and the reference inside it."""
    q = output.get("quasi_static")
    if q is None:
        return []
    low, high, amp = q["alpha_low"], q["alpha_high"], q["reference_amplitude"]
    off = max(abs(high - THESIS_STABILISATION_RANGE), abs(low + THESIS_STABILISATION_RANGE))
    rng = f"ours [{low:.4f}, {high:.4f}] rad (Newton on Phi_u = 0; the closed form of spec §7.1 gives ±{q['closed_form_alpha_star']:.4f})"
    return [
        _claim(f"{tag}: the quasi-static stabilisation range (3.64)–(3.65) is the thesis's alpha in [-0.27, +0.27] rad "
               f"(Fig. 3.2, read to ±{FIGURE_READING_TOLERANCE:g} rad)", bool(np.isfinite(off) and off <= FIGURE_READING_TOLERANCE),
               f"{rng}; largest difference {off:.4f} rad"),
        _claim(f"{tag}: the reference amplitude A = {amp:g} rad (§3.5) lies inside the computed stabilisation range",
               bool(low <= -amp and amp <= high), f"{rng}; margin {min(high - amp, -amp - low):.4f} rad"),
        _claim(f"{tag}: the QSE branch solves Phi_u = 0 and is stable (dPhi_u/dq_u positive definite) along the whole computed branch, |alpha_0| <= 0.4 rad",
               q["max_residual"] <= 1e-8 and q["min_stiffness"] > 0,
               f"max |Phi_u| = {q['max_residual']:.2g}, min eigenvalue of dPhi_u/dq_u = {q['min_stiffness']:.4g}", kind="construction"),
    ]


# --------------------------------------------------------------------------------------------- sweep
def sweep_members(plant, controller, x0, reference_model, uncertainties, pushes, *, t_final, dt, push_start=(30.0, 60.0),
                  push_duration=0.1, noise=None, save_every=10, kind="augmented"):
    r"""Outcomes over the uncertainty × push grid, one vmapped call (flattened members).

    Member $(\Delta, P)$: the plant is fixed (true values); the controller's model is `reference_model.scaled(1/(1+Δ))`;
    pushes $+P$ and $-P$ N·m on the active coordinate at `push_start` (spec §9 #11).
    """
    D, P = jnp.meshgrid(jnp.asarray(uncertainties), jnp.asarray(pushes), indexing="ij")
    out = _sweep_call(plant, controller, x0, reference_model, D.reshape(-1), P.reshape(-1), noise, float(t_final), float(dt),
                      tuple(float(s) for s in push_start), float(push_duration), int(save_every), kind)
    return jax.tree_util.tree_map(lambda a: a.reshape(D.shape), out)


def _sweep_members_impl(plant, controller, x0, reference_model, deltas, pushes, noise, t_final, dt, push_start, push_duration,
                        save_every, kind):
    member = sweep_member(plant, controller, x0, reference_model, noise=noise, t_final=t_final, dt=dt, push_start=push_start,
                          push_duration=push_duration, save_every=save_every, kind=kind)
    return jax.vmap(member)(deltas, pushes)


def sweep_member(plant, controller, x0, reference_model, *, t_final, dt, push_start=(30.0, 60.0), push_duration=0.1,
                 noise=None, save_every=10, kind="augmented"):
    """One member of `sweep_members` as a function `(delta, push) -> outcomes` (for `vmap` or `sweep.sharded_map`)."""
    n, l = plant.num_dof, plant.num_passive

    def member(delta, push):
        model = reference_model.scaled(1.0 / (1.0 + delta))
        ctrl = _replace_model(controller, model)
        mag = jnp.zeros((n,)).at[l].set(push)
        dist = SumDisturbance((RectangularPush(mag, push_start[0], push_duration), RectangularPush(-mag, push_start[1], push_duration)))
        traj = simulate(plant, ctrl, x0, t_final=t_final, dt=dt, disturbance=dist, measurement_noise=noise, save_every=save_every)
        return run_metrics(plant, model, traj, kind)

    return member


# Module-level jit (python scalars, strings and tuples are static): a repeated call with the same shapes reuses
# the compiled sweep instead of retracing a fresh closure.
_sweep_call = filter_jit(_sweep_members_impl)


def _replace_model(controller, model):
    import equinox as eqx

    return eqx.tree_at(lambda c: c.model, controller, model)


@register_runner("ch3_sweep")
def run_sweep(scenario, out_dir: Path, progress):
    """Uncertainty (0–100 %) × push magnitude for every variant: where each one makes the foot-leg fall."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    exp = scenario.experiment
    plant = build_plant(scenario.plant)
    reference = build_reference(scenario.reference)
    unc = np.asarray(exp.get("uncertainty", np.linspace(0.0, 1.0, 11).tolist()), float)
    pushes = np.asarray(exp.get("push", np.linspace(0.0, 60.0, 10).tolist()), float)
    sim = scenario.simulation
    if sim["t_final"] <= 5.0:  # `--quick` (horizon <= 5 s): first, middle, last value of each axis, as `quick_version`
        unc, pushes = (a if a.size <= 3 else a[[0, a.size // 2, -1]] for a in (unc, pushes))
    x0 = jnp.asarray(sim["x0"])
    noise = _noise(scenario, plant)
    results, timings = {}, {}
    for variant in scenario.variants:
        controller = build_controller(variant, plant, reference, sim["dt"])
        size = unc.size * pushes.size
        progress(f"'{variant['label']}': {size} members x {round(sim['t_final'] / sim['dt'])} steps, one vmapped call...")
        start = time.perf_counter()
        out = sweep_members(plant, controller, x0, plant, unc, pushes, t_final=sim["t_final"], dt=sim["dt"],
                            push_duration=exp.get("push_duration", 0.1), noise=noise, save_every=sim["save_every"],
                            kind=_KIND[variant["type"]])
        out = jax.tree_util.tree_map(np.asarray, out)
        elapsed = time.perf_counter() - start
        steps = size * round(sim["t_final"] / sim["dt"])
        timings[variant["label"]] = {"seconds_including_compile": elapsed, "sim_steps_per_second": steps / elapsed}
        results[variant["label"]] = out
        progress(f"  {elapsed:.1f} s; {int(out['fell'].sum())} of {size} members fall")
    fig, axs = plt.subplots(1, len(results), figsize=(5 * len(results), 4), squeeze=False)
    for ax, (label, out) in zip(axs[0], results.items()):
        fmin = np.minimum(out["Fsr_min_late"], out["Fsl_min_late"])
        im = ax.pcolormesh(pushes, 100 * unc, fmin, cmap="RdYlGn", vmin=-150, vmax=150, shading="nearest")
        ax.contour(pushes, 100 * unc, fmin, levels=[0.0], colors="k")
        ax.set_title(f"{label}: min spring force (N)")
        ax.set_xlabel("push magnitude (N·m)")
        ax.set_ylabel("uncertainty (%)")
    fig.colorbar(im, ax=axs[0].tolist())
    path = out_dir / f"{scenario.name}_falls.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return {"axes": {"uncertainty": unc.tolist(), "push": pushes.tolist()}, "results": results, "timings": timings,
            "figures": [path.name]}


# --------------------------------------------------------------------------------------------- claims
def gain_at(ts, gains, t):
    """$K_r$ at the saved sample nearest to `t`."""
    ts, gains = np.asarray(ts), np.asarray(gains)
    return gains[int(np.argmin(np.abs(ts - t)))]


# "No drift" (property (iv) of §3.4.2 C) as a finding: over the second half of the run, K_r moves by at most this
# fraction of its projection bound K_r,max sqrt(1 + nu) (3.36).
DRIFT_TOLERANCE = 0.02


def pushes_in_window(scenario) -> int:
    """Number of `push` disturbances that start inside the run's horizon (0: a push claim is not tested)."""
    t_final = scenario.simulation["t_final"]
    return sum(1 for d in scenario.disturbances if d["type"] == "push" and d["start"] < t_final)


def _labels(scenario):
    by_type = {}
    for v in scenario.variants:
        by_type.setdefault(v["type"], v["label"])
    return by_type.get("qp_irclf"), by_type.get("adaptive_qp_rclf"), by_type.get("qp_rclf")


def _best_claims(scenario, output, tag, needs_push=False):
    prop, adap, base = _labels(scenario)
    res = output["results"]
    untested = needs_push and pushes_in_window(scenario) == 0
    note = " (no push inside the horizon: not tested)" if untested else ""
    claims = []
    for key, name in (("RMSEt", "tracking RMSEt"), ("umax", "peak torque umax"), ("RMSu", "RMS torque RMSu")):
        ours = {lbl: float(res[lbl][key]) for lbl in (prop, adap, base)}
        held = None if untested else ours[prop] < min(ours[adap], ours[base])
        claims.append(_claim(f"{tag}: the proposed QP-IRCLF is best on {name}", held,
                             ", ".join(f"{k} {v:.4g}" for k, v in ours.items()) + note))
    xi_p, xi_a = float(res[prop]["RMSExi"]), float(res[adap]["RMSExi"])
    claims.append(_claim(f"{tag}: the proposed controller estimates the augmented dynamics better (RMSEξ) than the adaptive QP-RCLF",
                         None if untested else xi_p < xi_a, f"{xi_p:.4g} vs {xi_a:.4g} ({100 * (1 - xi_p / xi_a):.0f} % better)" + note))
    return claims


def _fall_claims(scenario, output, tag, falls, needs_push=False):
    """One claim per variant: falls or not as Table 3.1 says for its controller type (`falls`: proposed, adaptive, baseline).

    Every variant is checked, so the proposed controller with the literal recording rule keeps its own row.
    """
    res = output["results"]
    expected_by_type = dict(zip(("qp_irclf", "adaptive_qp_rclf", "qp_rclf"), falls))
    untested = needs_push and pushes_in_window(scenario) == 0
    claims = []
    for v in scenario.variants:
        lbl, expected = v["label"], expected_by_type[v["type"]]
        fmin = min(float(res[lbl]["Fsr_min_late"]), float(res[lbl]["Fsl_min_late"]))
        fell = fmin < 0
        claims.append(_claim(f"{tag}: '{lbl}' {'falls' if expected else 'does not fall'} (min spring force over t > 0.5 s "
                             f"{'<' if expected else '>='} 0), as in Table 3.1", None if untested else fell == expected,
                             f"min F = {fmin:.1f} N" + (" (no push inside the horizon: not tested)" if untested else "")))
    return claims


def drift_claim(label, Kr_mid, Kr_end, bound, t_mid, t_end, tag):
    """Property (iv) "no drift" of the adaptive K_r as a finding: |K_r(t_end) − K_r(t_mid)| <= DRIFT_TOLERANCE x bound."""
    change = Kr_end - Kr_mid
    tol = DRIFT_TOLERANCE * bound
    saturated = " (at the projection bound)" if Kr_end >= 0.99 * bound else ""
    return _claim(f"{tag}: '{label}' K_r does not drift (§3.4.2 C (iv)): |K_r(t_end) − K_r(t_mid)| <= "
                  f"{100 * DRIFT_TOLERANCE:g} % of Kr_max sqrt(1+nu)", abs(change) <= tol,
                  f"K_r({t_mid:g} s) = {Kr_mid:.4f}, K_r({t_end:g} s) = {Kr_end:.4f}: change {change:+.4f}, tolerance {tol:.4f}, "
                  f"bound {bound:.4f}{saturated}")


def _gain_claims(scenario, output, tag):
    claims = []
    t_end = scenario.simulation["t_final"]
    for v in scenario.variants:
        if v["type"] != "qp_irclf":
            continue
        r = output["results"][v["label"]]
        bound = v["Kr_max"] * np.sqrt(1 + v["Kr_nu"])
        kmax = r["Kr_max_reached"]
        claims.append(_claim(f"{tag}: '{v['label']}' K_r(t) <= Kr_max sqrt(1+nu) = {bound:.4f} (3.36)", kmax <= bound,
                             f"max K_r = {kmax:.4f}", kind="construction"))
        claims.append(drift_claim(v["label"], float(r["Kr_mid"]), float(r["Kr_final"]), bound, 0.5 * t_end, t_end, tag))
    return claims


def _stack_claims(scenario, output, tag):
    """The stack fills (Remark 16: rank r + n_a needs m >= (r + n_a)/n_a points) for every learning variant."""
    claims = []
    for v in scenario.variants:
        if v["type"] == "qp_rclf":
            continue
        r = output["results"][v["label"]]
        claims.append(_claim(f"{tag}: '{v['label']}' fills its history stack and it reaches full rank (Remark 16)",
                             r["stack_count"] == v["capacity"] and r["stack_sigma_min"] > 0,
                             f"{r['stack_count']} of {v['capacity']} points, sigma_min {r['stack_sigma_min']:.3g}"))
    return claims


def irclf_bound_inputs(traj, upsilon, capacity):
    r"""What Theorems 3–4 need from one saved QP-IRCLF run, in NumPy (no compile).

    Returns a dict of time series: `ts`, `zeta_norm` ($\lVert\zeta\rVert$), `upsilon_error` ($\lVert\tilde\Upsilon\rVert$),
    `eps_b` ($\lVert\sum_i\tilde\Psi_i^T\varepsilon_{\Psi i}\rVert = \lVert H_s\Upsilon - b_s\rVert$, since
    $\varepsilon_{\Psi i} = \tilde\Psi_i\Upsilon - T_i$ by (3.40) and $\hat\varepsilon_{\Upsilon i} = \tilde\Psi_i\tilde\Upsilon - \varepsilon_{\Psi i}$),
    `lam_H1` ($\lambda_{\min}(H_1)$, $H_1 = 2H_s$), `full` (stack at capacity) and `full_rank` ($H_s \succ 0$), and `slack_active`.
    """
    ds = traj.discrete_states
    upsilon = np.asarray(upsilon, float)
    regressors = np.asarray(ds.stack.regressors) * np.asarray(ds.stack.mask)[..., None, None]
    H_s = np.einsum("tmqr,tmqs->trs", regressors, regressors)
    b_s = np.einsum("tmqr,tmq->tr", regressors, np.asarray(ds.stack.targets))
    lam = np.linalg.eigvalsh(H_s)
    diag = traj.diagnostics
    zeta = np.concatenate([np.asarray(diag.tracking_error), np.asarray(diag.tracking_error_rate)], axis=1)
    return {"ts": np.asarray(traj.ts), "zeta_norm": np.linalg.norm(zeta, axis=1),
            "upsilon_error": np.linalg.norm(np.asarray(ds.estimate) - upsilon, axis=1),
            "eps_b": np.linalg.norm(np.einsum("trs,s->tr", H_s, upsilon) - b_s, axis=1), "lam_H1": 2.0 * lam[:, 0],
            "full": np.asarray(ds.stack.mask).sum(axis=1) >= capacity,
            "full_rank": lam[:, 0] > 1e-8 * np.maximum(lam[:, -1], 1e-300),
            "slack_active": np.asarray(diag.slack) > 1e-12}


def irclf_theorem3_claims(label, inputs, *, alpha_q, lam_min_P, eta1, eta2, tag, notes=()):
    r"""Theorem 3's ultimate set (3.53)–(3.54) on a run (`inputs` of `irclf_bound_inputs`): two claims and the radii.

    The constants are the run's over the window where the stack is full (else where $H_s \succ 0$, the recording
    policy's rank condition): $\varepsilon_b = \max\lVert H_s\Upsilon - b_s\rVert$, $\lambda_{\min}(H_1) = \min$, and
    $\bar{\dot\Upsilon} = 0$ (constant plant parameters), so $\mathcal C = 2\varepsilon_b$. The theorem gives a finite
    entry time but no value: the check is "enters and stays" within the window. Returns `(claims, radii)`, radii
    None when the window is empty.
    """
    from ..certificates._ultimate_bounds import irclf_constant, irclf_ultimate_radii
    from ._claims import enters_and_stays

    window = inputs["full"] if np.any(inputs["full"]) else inputs["full_rank"]
    which = "stack full" if np.any(inputs["full"]) else "H_s > 0 (stack not full)"
    titles = (f"{tag}: '{label}' Theorem 3 (3.53)–(3.54): ‖ζ‖ enters and stays in B_ζ = C/(2 sqrt(α_Q λmin(P) λmin(H1)))",
              f"{tag}: '{label}' Theorem 3 (3.53)–(3.54): ‖Υ̃‖ enters and stays in B_Υ̃ = C/λmin(H1)")
    if not np.any(window):
        return [_claim(t, None, "H_s never positive definite: the theorem's rank hypothesis is not met in this run") for t in titles], None
    ts = inputs["ts"]
    eps_b = float(np.max(inputs["eps_b"][window]))
    lam_H1 = float(np.min(inputs["lam_H1"][window]))
    c = float(irclf_constant(eps_b, 0.0, 0.0))
    b_zeta, b_ups = (float(x) for x in irclf_ultimate_radii(c, alpha_q, lam_min_P, lam_H1))
    eta_same = np.allclose(np.asarray(eta1, float), np.asarray(eta2, float))
    hyp = [f"η1 = η2 (= 2η): {'yes' if eta_same else f'NO (η1 = {list(eta1)}, η2 = {list(eta2)})'}",
           f"PWMNC (QP slack inactive): RCLF slack active at {np.mean(inputs['slack_active'][window]):.1%} of the window's samples",
           *notes]
    constants = (f"constants from the run over t >= {float(ts[np.argmax(window)]):.3g} s ({which}): ε_b = max ‖Σ Ψ̃_iᵀ ε_Ψi‖ = {eps_b:.3g} "
                 f"(estimated: ε_Ψi = Ψ̃_i Υ − T_i with the true Υ), dΥ/dt = 0 (constant parameters), C = 2 ε_b = {c:.3g}, "
                 f"λmin(H1) = {lam_H1:.3g}, α_Q = {alpha_q:g}, λmin(P) = {lam_min_P:.3g}")
    claims = []
    for title, norm, radius in ((titles[0], inputs["zeta_norm"], b_zeta), (titles[1], inputs["upsilon_error"], b_ups)):
        held, detail = enters_and_stays(ts[window], norm[window], radius)
        claims.append(_claim(title, held, f"radius {radius:.3g}; {detail}; max over the window {float(np.max(norm[window])):.3g}, "
                                          f"final {float(norm[-1]):.3g}; {constants}; hypotheses: " + "; ".join(hyp)))
    return claims, {"B_zeta": b_zeta, "B_upsilon": b_ups, "C": c, "lam_H1": lam_H1}


# Theorem 4's "(ζ, Υ̃) → 0" on a finite run: the window after the stack is full is cut into this many equal parts, and
# the largest norm of each part must fall, part after part, and by this factor from the first part to the last.
CONVERGENCE_SEGMENTS = 4
CONVERGENCE_FACTOR = 10.0


def segment_maxima(ts, norm, window, segments=CONVERGENCE_SEGMENTS):
    """Max of `norm` over each of `segments` equal time slices of the samples in `window` (NaN for an empty slice)."""
    t = np.asarray(ts)[window]
    x = np.asarray(norm)[window]
    edges = np.linspace(t[0], t[-1], segments + 1)
    parts = np.clip(np.searchsorted(edges, t, side="right") - 1, 0, segments - 1)
    return np.array([np.max(x[parts == k]) if np.any(parts == k) else np.nan for k in range(segments)])


def irclf_theorem4_claim(label, inputs, tag, note=""):
    r"""Theorem 4 (exact accelerations, constant $\Delta B$): $(\zeta, \tilde\Upsilon) \to 0$, checked on a finite run.

    A run can only show that the norms keep falling: an ultimately bounded trajectory (Theorem 3, $\mathcal C > 0$) sits
    at a constant size inside its set, a converging one does not. Over the window where the stack is full (the rank
    hypothesis; else where $H_s \succ 0$), cut into `CONVERGENCE_SEGMENTS` equal parts, held iff for both $\lVert\zeta\rVert$
    and $\lVert\tilde\Upsilon\rVert$ every part's max is below the previous part's and the last part's max is at most
    1/`CONVERGENCE_FACTOR` of the first part's (the tolerance is the run's own early size). A plateau, a late rise or a
    non-finite run is NOT held. `inputs` as `irclf_bound_inputs`.
    """
    title = (f"{tag}: '{label}' Theorem 4: with exact accelerations and constant ΔB, (ζ, Υ̃) → 0: over the window after the "
             f"stack is full, max ‖ζ‖ and max ‖Υ̃‖ fall in each of {CONVERGENCE_SEGMENTS} equal parts and by >= "
             f"{CONVERGENCE_FACTOR:g}x from the first to the last")
    window = inputs["full"] if np.any(inputs["full"]) else inputs["full_rank"]
    if np.sum(window) < 2 * CONVERGENCE_SEGMENTS:
        return _claim(title, None, "H_s never positive definite (or too few samples after): the theorem's rank hypothesis is not met")
    ts = inputs["ts"]
    parts, verdicts = [], []
    for name, norm in (("‖ζ‖", inputs["zeta_norm"]), ("‖Υ̃‖", inputs["upsilon_error"])):
        m = segment_maxima(ts, norm, window)
        ok = bool(np.all(np.isfinite(m)) and np.all(np.diff(m) < 0) and m[-1] <= m[0] / CONVERGENCE_FACTOR)
        verdicts.append(ok)
        parts.append(f"{name} part maxima " + " → ".join(f"{x:.3g}" for x in m) + f" (first/last {m[0] / m[-1]:.3g}x)")
    detail = (f"window t >= {float(ts[np.argmax(window)]):.3g} s ({'stack full' if np.any(inputs['full']) else 'H_s > 0'}); "
              + "; ".join(parts) + f"; final ‖ζ‖ = {float(inputs['zeta_norm'][-1]):.3g}, ‖Υ̃‖ = {float(inputs['upsilon_error'][-1]):.3g}; "
              f"ε_b = max ‖H_sΥ − b_s‖ = {float(np.max(inputs['eps_b'][window])):.3g} (0 for exact points)" + note)
    return _claim(title, all(verdicts), detail)


def remark18_claims(tag, base_label, check_label, base, check):
    r"""Remark 18: the ultimate bounds scale with $\varepsilon_\Psi$: smaller $B_\zeta$ and late $\lVert\zeta\rVert$ with exact accelerations.

    `base` / `check`: the radii dicts of `_theorem_claims` (`B_zeta`, `C`, `lam_H1`, `late_max`) of the run with the
    filter's accelerations and of the one with exact accelerations, each with its own constants.
    """
    pair = (f"'{base_label}' (Kalman-filter accelerations, measurement noise on) → '{check_label}' (ε_Ψ = 0; the noise, which "
            "enters through the filter's ε_Ψ and directly through the measured ζ, is off too); dΔB/dt = 0 in every run (ΔB constant)")
    return [
        _claim(f"{tag}: Remark 18: the ultimate bound B_ζ of Theorem 3 is smaller with exact accelerations (ε_Ψ → 0), each run's "
               "own constants", check["B_zeta"] < base["B_zeta"],
               f"B_ζ {base['B_zeta']:.3g} → {check['B_zeta']:.3g} (C = 2 ε_b {base['C']:.3g} → {check['C']:.3g}, λmin(H1) "
               f"{base['lam_H1']:.3g} → {check['lam_H1']:.3g}); {pair}"),
        _claim(f"{tag}: Remark 18: the tracking error's ultimate size is smaller with exact accelerations: max ‖ζ‖ over the "
               "second half of the run", check["late_max"] < base["late_max"],
               f"{base['late_max']:.4g} → {check['late_max']:.4g}; {pair}"),
    ]


def _theorem_claims(scenario, output, tag):
    """Theorems 3–4 for every proposed variant, and Remarks 18–19 where the run has the α_Q / exact-acceleration checks."""
    claims, radii = [], {}
    trajectories = output.get("trajectories", {})
    if not trajectories or "true_upsilon" not in output:  # a result without its trajectories: nothing to bound
        return []
    upsilon = output["true_upsilon"]
    pushed = pushes_in_window(scenario) > 0
    by_label = {v["label"]: v for v in scenario.variants}
    check = output.get("decay_rate_check")
    exact = output.get("exact_acceleration_check")
    runs = [(v["label"], v, v["decay_rate"]) for v in scenario.variants if v["type"] == "qp_irclf"]
    if check is not None:
        runs.append((check["check"], by_label[check["base"]], check["decay_rates"][1]))
    if exact is not None:
        runs.append((exact["check"], by_label[exact["base"]], by_label[exact["base"]]["decay_rate"]))
    for label, v, rate in runs:
        if label not in trajectories:
            continue
        inputs = irclf_bound_inputs(trajectories[label], upsilon, v["capacity"])
        P = np.asarray(error_state_clf(jnp.asarray(v["Q"], float), rate, np.shape(v["Q"])[0] // 2).P)
        notes = ["Assumption 5: K*_r = 2(ε̄_Ψ + Δu + d̄ + Δ_f) must exist within the projection bound; with a push inside the horizon "
                 "d̄ is the push (not checked: ε̄_Ψ, Δ_f unknown)"] if pushed else []
        cl, radii[label] = irclf_theorem3_claims(label, inputs, alpha_q=rate, lam_min_P=float(np.linalg.eigvalsh(P)[0]),
                                                 eta1=v["eta1"], eta2=v["eta2"], tag=tag, notes=notes)
        if radii[label] is not None:
            radii[label]["late_max"] = _late_max(inputs)
        if exact is not None and label == exact["check"]:
            claims.append(irclf_theorem4_claim(label, inputs, tag))
            continue  # the exact-acceleration run enters the Theorem 4 and Remark 18 claims only
        if check is not None and label == check["check"]:
            continue  # the α_Q check run enters the Remark 19 claims only
        claims += cl
        if exact is not None:
            continue  # Theorem 4 is checked on the exact-acceleration rerun
        claims.append(_claim(f"{tag}: '{label}' Theorem 4: with exact accelerations and constant ΔB, (ζ, Υ̃) → 0", None,
                             f"hypothesis not met: the accelerations are Kalman-filter / smoother estimates (ε_b up to "
                             f"{float(np.max(inputs['eps_b'])):.3g}, 0 if exact); ΔB is constant (yes); for the record ‖ζ(T)‖ = "
                             f"{float(inputs['zeta_norm'][-1]):.3g}, ‖Υ̃(T)‖ = {float(inputs['upsilon_error'][-1]):.3g}"))
    if check is not None and radii.get(check["base"]) and radii.get(check["check"]):
        a, b = radii[check["base"]], radii[check["check"]]
        r1, r2 = check["decay_rates"]
        claims.append(_claim(f"{tag}: Remark 19: the ultimate bound B_ζ of Theorem 3 decreases as α_Q grows ({r1:g} → {r2:g}), "
                             "each run's own constants", b["B_zeta"] < a["B_zeta"],
                             f"B_ζ {a['B_zeta']:.3g} → {b['B_zeta']:.3g} (C {a['C']:.3g} → {b['C']:.3g}, λmin(H1) {a['lam_H1']:.3g} → "
                             f"{b['lam_H1']:.3g}; the formula alone scales as 1/sqrt(α_Q))"))
        claims.append(_claim(f"{tag}: Remark 19: the tracking error's ultimate size decreases as α_Q grows ({r1:g} → {r2:g}): "
                             "max ‖ζ‖ over the second half of the run", b["late_max"] < a["late_max"],
                             f"{a['late_max']:.4g} → {b['late_max']:.4g}"))
        if exact is None:
            claims.append(_claim(f"{tag}: Remark 18: the ultimate bounds scale with the acceleration-estimation error ε_Ψ and dΔB/dt", None,
                                 "no run pair differs in ε_Ψ alone here (ΔB is constant in every run, so dΔB/dt = 0; the "
                                 "exact-acceleration pair is Condition 1's `exact_acceleration_check`); "
                                 f"on this run C = 2 ε_b = {a['C']:.3g} carries ε_Ψ, and both radii are linear in C by (3.54)"))
    if exact is not None and radii.get(exact["base"]) and radii.get(exact["check"]):
        claims += remark18_claims(tag, exact["base"], exact["check"], radii[exact["base"]], radii[exact["check"]])
    return claims


def _late_max(inputs):
    ts = inputs["ts"]
    return float(np.max(inputs["zeta_norm"][ts >= 0.5 * ts[-1]]))


@register_claims("ch3-c1-foot-leg")
def _c1(scenario, output):
    return (_best_claims(scenario, output, "Condition 1") + _fall_claims(scenario, output, "Condition 1", (False, False, True))
            + _gain_claims(scenario, output, "Condition 1") + _stack_claims(scenario, output, "Condition 1")
            + _theorem_claims(scenario, output, "Condition 1") + quasi_static_claims(scenario, output, "Condition 1"))


@register_claims("ch3-c2-foot-leg-push")
def _c2(scenario, output):
    return (_best_claims(scenario, output, "Condition 2", needs_push=True)
            + _fall_claims(scenario, output, "Condition 2", (False, True, True), needs_push=True)
            + _gain_claims(scenario, output, "Condition 2") + _theorem_claims(scenario, output, "Condition 2"))


@register_claims("ch3-c3-crane")
def _c3(scenario, output):
    return (_best_claims(scenario, output, "Condition 3") + _gain_claims(scenario, output, "Condition 3")
            + _theorem_claims(scenario, output, "Condition 3"))


@register_claims("ch3-c4-crane-push")
def _c4(scenario, output):
    return (_best_claims(scenario, output, "Condition 4", needs_push=True) + _gain_claims(scenario, output, "Condition 4")
            + _theorem_claims(scenario, output, "Condition 4"))


@register_claims("ch3-sweep-foot-leg")
def _sweep_claims(scenario, output):
    prop, adap, base = _labels(scenario)
    res = output["results"]
    f = {lbl: float(np.mean(res[lbl]["fell"])) for lbl in (prop, adap, base)}
    return [_claim("sweep: the proposed controller falls in the fewest members", f[prop] <= min(f[adap], f[base]),
                   ", ".join(f"{k}: {100 * v:.0f} % fall" for k, v in f.items()))]
