"""Chapter 5 registrations: plants, controllers, runners and claims.

The mass-damper and the underwater vehicle, the FCL QP-CLBF (5.39), the smoother-CL baseline
(Remark 33), the case runner (Figs. 5.1–5.4) and the sweep runner.
"""

import dataclasses
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._compile import jit
from ..certificates import quadratic_clf
from ..certificates._convergence_bounds import fcl_rate, filtered_regressor_gram
from ..controllers._base import AbstractController
from ..controllers._smoother_cl_qp_clbf import SmootherCLQPCLBF
from ..controllers._fcl_qp_clbf import (
    FCLQPCLBF,
    ParameterErrorBound,
    estimates_from_theta,
    lyapunov_w,
    theorem7_rate,
    theta_from_estimates,
)
from ..estimators import KinematicKalmanFilter
from ..laws._filtered_cl import FilteredConcurrentLearning, adaptation_gain
from ..plants._mass_damper import MassDamper
from ..plants._underwater_vehicle import UnderwaterVehicle
from ..sim import GaussianNoise, simulate
from ._build import build_plant, build_reference, simulate_kwargs
from ._claims import _claim, register_claims
from ._registry import (
    CONTROLLERS,
    ControllerType,
    Field,
    PlantType,
    fail,
    register_controller,
    register_plant,
    register_runner,
)

register_plant("mass_damper", PlantType(
    fields={"mass": Field("number", 7.0, positive=True, doc="m (kg), Table 5.1"),
            "f0": Field("number", 0.1, positive=True, doc="f0 (N)"),
            "f1": Field("number", 5.0, positive=True, doc="f1 (N s/m)"),
            "f2": Field("number", 0.25, positive=True, doc="f2 (N s^2/m^2)")},
    build=lambda s: MassDamper(mass=s["mass"], f0=s["f0"], f1=s["f1"], f2=s["f2"]),
    state_dim=1,
))
register_plant("underwater_vehicle", PlantType(
    fields={"mass": Field("number", 7.0, positive=True, doc="m (kg), Table 5.1"),
            "drag": Field("number", 3.0, positive=True, doc="drag c (N s^2/m^2)")},
    build=lambda s: UnderwaterVehicle(mass=s["mass"], drag=s["drag"]),
    state_dim=2,
))

CH5_FIELDS = {
    "Q": Field("spd", None, doc="CARE weight (n x n); default I_n"),
    "eta": Field("number", 1.0, positive=True, doc="CLF rate eta of (5.18)"),
    "adaptation_gain": Field("number", 1.0, positive=True, doc="Gamma = gain * I"),
    "filter_constant": Field("number", 2.0, positive=True, doc="c_f of c_f/(s + c_f)"),
    "capacity": Field("int", 10, positive=True, doc="history-stack size m"),
    "threshold": Field("number", 0.05, nonnegative=True, doc="epsilon_p of (5.37)"),
    "u_max": Field("number", 20.0, positive=True, doc="input bound (N)"),
    "barrier_lower": Field("number", -0.7),
    "barrier_upper": Field("number", 0.7),
    "barrier_gains": Field("vector", None, positive=True, doc="K of (5.25), length n"),
    "enforce_barriers": Field("bool", False, doc="add the eZCBF rows (Cases 2, 4)"),
    "a0": Field("vector", None, doc="initial physical estimate a(0)"),
    "b0": Field("number", 1.0, nonzero=True, doc="initial physical estimate b(0)"),
    "clf_relaxation": Field("string", "limit", choices=("limit", "slack"), doc="l -> inf clip, or a finite slack weight"),
    "slack_weight": Field("number", 1e6, positive=True, doc="l when clf_relaxation = 'slack'"),
    "noise_std": Field("vector", [], nonnegative=True, doc="sensor noise std per state (empty: none)"),
    "noise_seed": Field("int", 0, nonnegative=True),
    "noise_period": Field("number", 1e-3, positive=True, doc="noise hold period (the control period)"),
    "record_period": Field("number", 0.0, nonnegative=True, doc="offer stack candidates every this many s (0: every sample)"),
    "robust_ezcbf": Field("bool", False, doc="beyond the thesis: tighten the eZCBF rows by a bound on D(Theta-tilde) (5.27)"),
    "robust_theta_lower": Field("vector", [], doc="robust eZCBF: optional prior box on Theta = [1/b; a/b], lower corner (empty: off)"),
    "robust_theta_upper": Field("vector", [], doc="robust eZCBF: upper corner of the prior box"),
    "robust_use_stack": Field("bool", True, doc="robust eZCBF: also bound |Theta-tilde| by |delta|/sigma_min(Z) from the FCL stack"),
}
CL_FIELDS = {**{k: v for k, v in CH5_FIELDS.items() if k not in ("filter_constant", "record_period")},
             "smoother_dt": Field("number", 1e-3, positive=True, doc="smoother period when no control period is given (runners pass dt)"),
             "smoother_lag": Field("int", 20, positive=True, doc="fixed-point smoother look-ahead L"),
             "smoother_jerk": Field("number", 10.0, positive=True, doc="white-jerk intensity q_j")}


def _check_ch5(where, spec):
    if spec["a0"] is None:
        fail(f"{where}.a0", "required (vector): the initial physical estimate a(0)")
    if not spec["barrier_upper"] > spec["barrier_lower"]:
        fail(f"{where}.barrier_upper", f"expected > barrier_lower = {spec['barrier_lower']}, got {spec['barrier_upper']}")


def _common(spec, model, reference, law_kwargs):
    n = model.order
    r = model.regressor(jnp.zeros((n,))).shape[0]
    if len(spec["a0"]) != r:
        fail("controller.a0", f"expected {r} numbers for this plant's basis, got {len(spec['a0'])}")
    Q = jnp.eye(n) if spec["Q"] is None else jnp.asarray(spec["Q"])
    if Q.shape != (n, n):
        fail("controller.Q", f"expected a {n}x{n} matrix for this plant, got {Q.shape}")
    gains = spec["barrier_gains"] or ([10.0] if n == 1 else [10.0, 25.0][:n] if n == 2 else None)
    if gains is None or len(gains) != n:
        fail("controller.barrier_gains", f"expected {n} gains (relative degree n)")
    noise = None
    if spec["noise_std"]:
        if len(spec["noise_std"]) != n:
            fail("controller.noise_std", f"expected {n} numbers (one per state), got {len(spec['noise_std'])}")
        noise = GaussianNoise(jax.random.PRNGKey(spec["noise_seed"]), jnp.asarray(spec["noise_std"]), spec["noise_period"])
    law = FilteredConcurrentLearning(gamma=adaptation_gain(spec["adaptation_gain"], r + 1), threshold=spec["threshold"],
                                     capacity=spec["capacity"], **law_kwargs)
    return dict(reference=reference, model=model, clf=quadratic_clf(Q, spec["eta"]), law=law,
                theta0=theta_from_estimates(jnp.asarray(spec["a0"]), spec["b0"]), u_max=spec["u_max"],
                slack_weight=float("inf") if spec["clf_relaxation"] == "limit" else spec["slack_weight"],
                barrier_lower=spec["barrier_lower"], barrier_upper=spec["barrier_upper"],
                barrier_gains=jnp.asarray(gains), enforce_barriers=spec["enforce_barriers"], measurement_noise=noise)


def build_fcl(spec, model, reference):
    """`FCLQPCLBF` from a validated `[controller]` table."""
    common = _common(spec, model, reference, {"filter_constant": spec["filter_constant"]})
    margin = None
    lower, upper = spec["robust_theta_lower"], spec["robust_theta_upper"]
    if spec["robust_ezcbf"] and not (lower or upper):
        margin = ParameterErrorBound(use_stack=True)
    elif lower or upper:
        p = common["law"].num_parameters
        for name, value in (("robust_theta_lower", lower), ("robust_theta_upper", upper)):
            if len(value) != p:
                fail(f"controller.{name}", f"expected {p} numbers (the prior box on Theta = [1/b; a/b]), got {len(value)}")
        if not all(hi >= lo for lo, hi in zip(lower, upper, strict=True)):
            fail("controller.robust_theta_upper", f"expected >= robust_theta_lower = {lower}, got {upper}")
        if not lower[0] * upper[0] > 0:
            fail("controller.robust_theta_lower", f"the range of Theta_1 = 1/b must exclude 0, got [{lower[0]}, {upper[0]}]")
        margin = ParameterErrorBound(jnp.asarray(lower), jnp.asarray(upper), use_stack=spec["robust_use_stack"])
        if not spec["robust_ezcbf"]:
            fail("controller.robust_ezcbf", "must be true when a prior box (robust_theta_lower/upper) is given")
    return FCLQPCLBF(**common, record_period=spec["record_period"], robust_margin=margin)


def build_cl(spec, model, reference):
    """`SmootherCLQPCLBF` from a validated `[controller]` table."""
    std = spec["noise_std"] or [1e-3, 1e-3]
    smoother = KinematicKalmanFilter(dt=spec.get("sample_period", spec["smoother_dt"]), jerk_intensity=spec["smoother_jerk"],
                                     position_std=max(std[0], 1e-3), velocity_std=max(std[-1], 1e-3), lag=spec["smoother_lag"])
    return SmootherCLQPCLBF(**_common(spec, model, reference, {}), smoother=smoother)


register_controller("fcl_qp_clbf", ControllerType(fields=CH5_FIELDS, build=build_fcl, check=_check_ch5))
register_controller("cl_qp_clbf", ControllerType(fields=CL_FIELDS, build=build_cl, check=_check_ch5))


class HeldEstimate(AbstractController):
    r"""A Chapter 5 adaptive controller with its adaptation switched off: $\dot{\hat\Theta} = 0$, $\hat\Theta \equiv \hat\Theta(0)$.

    The spec's non-adaptive comparator (ch5 spec §9 [P], not in the thesis): "the same QP (5.39) with $\Gamma = 0$".
    Everything else is the wrapped controller's (its QP, rows, filters and stack, which no longer act on $u$),
    so the comparison isolates the adaptation. Written as a wrapper because the FCL law requires $\Gamma \succ 0$.

    Attributes:
        controller: The adaptive controller whose estimate is held (an `FCLQPCLBF`).
    """

    controller: FCLQPCLBF

    def init(self, t0, x0):
        r"""The wrapped controller's initial states ($\hat\Theta(0)$, filters, empty stack)."""
        return self.controller.init(t0, x0)

    def sample(self, t, x, continuous, discrete):
        """The wrapped controller's QP at the held estimate."""
        return self.controller.sample(t, x, continuous, discrete)

    def rate(self, t, x, u, continuous, discrete):
        r"""The wrapped rates with $\dot{\hat\Theta} = 0$ (the filters still run, as the wrapped controller's)."""
        rate = self.controller.rate(t, x, u, continuous, discrete)
        return eqx.tree_at(lambda r: r.theta_hat, rate, jnp.zeros_like(rate.theta_hat))


def build_held_estimate(spec, model, reference):
    """`HeldEstimate` of the FCL QP-CLBF built from the same table (its Γ never acts: any SPD value builds the law)."""
    return HeldEstimate(build_fcl({**spec, "adaptation_gain": 1.0}, model, reference))


register_controller("held_estimate_qp_clbf", ControllerType(
    fields={k: v for k, v in CH5_FIELDS.items() if k != "adaptation_gain"}, build=build_held_estimate, check=_check_ch5))


def _metrics_to_numpy(metrics):
    out = {}
    for f in dataclasses.fields(metrics):
        value = np.asarray(getattr(metrics, f.name))
        out[f.name] = value.reshape(-1)[0] if value.size == 1 else value
    return out


# --- analysis ----------------------------------------------------------------------------------
def settle_time(ts, values, tol):
    """First saved time after which `values` stays below `tol` (nan if it never does)."""
    values = np.asarray(values)
    above = np.nonzero(~(values < tol))[0]
    if above.size == 0:
        return float(ts[0])
    if above[-1] + 1 >= len(ts):
        return float("nan")
    return float(ts[above[-1] + 1])


def reference_rate(plant, controller, ts) -> dict:
    r"""$\beta$ of (5.48) from quantities independent of the run's stack (spec §7), or {} for a law without $Y_f$.

    $\lvert b\rvert$ and $\Theta$ are the plant's true (Table 5.1) values, $P$, $\eta$, $\Gamma$ the controller's, and the
    excitation $ZZ^T$ is modelled from the reference: $Y_f$ (5.32) along $X = X_d(t)$ (perfect tracking) on a 1 ms grid
    over the run's horizon, and $ZZ^T \approx m\cdot\mathrm{mean}_t(Y_fY_f^T)$ with $m$ the stack's capacity (m points spread
    over the horizon; [P]: the thesis gives no value for $ZZ^T$).
    """
    law = getattr(controller, "law", None)
    if not hasattr(law, "filter_constant"):
        return {}
    n = plant.order
    grid = jnp.linspace(float(ts[0]), float(ts[-1]), int(round((float(ts[-1]) - float(ts[0])) / 1e-3)) + 1)
    Xd = jax.vmap(lambda t: jnp.stack([d[0] for d in controller.reference.derivatives(t, n)[:n]]))(grid)
    gram, _ = filtered_regressor_gram(grid, Xd, plant.regressor, law.filter_constant)
    model_gram = law.capacity * gram
    abs_b = jnp.abs(plant.b)
    beta = fcl_rate(controller.clf.rate, controller.clf.P, abs_b, law.gamma, model_gram)
    return {"beta_theorem7_reference": float(beta),
            "reference_gram_eigenvalues": np.linalg.eigvalsh(np.asarray(model_gram)).tolist(),
            "beta_theorem7_reference_terms": {
                "eta_lambda_min_P": float(controller.clf.rate * np.linalg.eigvalsh(np.atleast_2d(np.asarray(controller.clf.P)))[0]),
                "lambda_min_H": float(2 * abs_b * np.linalg.eigvalsh(np.asarray(model_gram))[0])}}


def analyse_case(plant, controller, traj):
    """The §10.3 metrics of one run, plus the Theorem 7 checks (W, log-W rate, beta)."""
    ts = np.asarray(traj.ts)
    cont = traj.controller_states
    theta_hat = np.asarray(cont.theta_hat if hasattr(cont, "theta_hat") else cont)
    theta = np.asarray(plant.theta)
    a_hat, b_hat = (np.asarray(v) for v in estimates_from_theta(theta_hat))
    a_err = np.max(np.abs(a_hat - np.asarray(plant.a)), axis=1)
    b_err = np.abs(b_hat - float(plant.b))
    rel = np.linalg.norm(theta_hat - theta, axis=1) / np.linalg.norm(theta)
    W, W_dot = (np.asarray(v) for v in lyapunov_w(plant, controller, traj))
    stacks = traj.discrete_states if hasattr(traj.discrete_states, "mask") else traj.discrete_states.stack
    ranks = np.asarray(jax.vmap(lambda s: s.rank())(stacks))
    p = theta.shape[0]
    full = np.nonzero(ranks >= p)[0]
    t_rank = float(ts[full[0]]) if full.size else float("nan")
    final_stack = jax.tree_util.tree_map(lambda leaf: leaf[-1], stacks)
    beta = float(theorem7_rate(plant, controller, final_stack))
    # Exponential rate of W from a least-squares fit of log W over [t_rank, T] (where W > 1e-14).
    sel = (ts >= (t_rank if np.isfinite(t_rank) else ts[-1])) & (W > 1e-14)
    rate = float(-np.polyfit(ts[sel], np.log(W[sel]), 1)[0]) if sel.sum() > 2 else float("nan")
    beta_ref = reference_rate(plant, controller, ts)
    xs, us = np.asarray(traj.xs), np.asarray(traj.us)
    err = np.max(np.stack([a_err, b_err]), axis=0)
    h = np.asarray(traj.diagnostics.barrier)
    dW = np.diff(W)
    return {
        "param_error_final": float(rel[-1]), "a_error_final": float(a_err[-1]), "b_error_final": float(b_err[-1]),
        "theta_hat_final": theta_hat[-1].tolist(), "a_hat_final": a_hat[-1].tolist(), "b_hat_final": float(b_hat[-1]),
        "time_rel_error_below_1pct": settle_time(ts, rel, 0.01),
        "time_ab_error_below_1e-3": settle_time(ts, err, 1e-3),
        "W0": float(W[0]), "W_final": float(W[-1]), "max_W_increase": float(dW.max()),
        "max_W_increase_relative": float(np.max(dW / np.maximum(W[:-1], 1e-300))),
        "max_W_increase_above_floor": float(np.max(dW[W[:-1] > 1e-6 * W[0]], initial=-np.inf)),
        "max_W_dot": float(W_dot.max()), "log_W_rate": rate, "beta_theorem7_final_stack": beta, **beta_ref,
        "time_full_rank": t_rank, "max_abs_u": float(np.abs(us).max()),
        "min_h": h.min(axis=0).tolist() if h.size else [],
        "time_min_h": float(ts[np.argmin(h.min(axis=1))]) if h.size else float("nan"),
        "tracking_rms": float(np.sqrt(np.mean(np.asarray(traj.diagnostics.tracking_error) ** 2))),
        "tracking_rms_last_10s": float(np.sqrt(np.mean(np.asarray(traj.diagnostics.tracking_error)[ts >= ts[-1] - 10] ** 2))),
        "_series": {"ts": ts, "xs": xs, "us": us, "v_opt": np.asarray(traj.diagnostics.v_opt)[:, 0], "W": W, "W_dot": W_dot,
                    "a_hat": a_hat, "b_hat": b_hat, "h": h, "rel": rel},
    }


def analyse_held_estimate(plant, controller, traj):
    """The §10.3 metrics that exist without adaptation (no W: Γ = 0), for the `HeldEstimate` comparator.

    There is deliberately no `param_error_final`: the thesis's convergence claims (`_case_claims`) read that key,
    and the comparator's estimate does not move by design; `estimate_change` (max |Θ̂(t) − Θ̂(0)|) says so instead.
    """
    ts = np.asarray(traj.ts)
    theta_hat = np.asarray(traj.controller_states.theta_hat)
    theta = np.asarray(plant.theta)
    a_hat, b_hat = (np.asarray(v) for v in estimates_from_theta(theta_hat))
    rel = np.linalg.norm(theta_hat - theta, axis=1) / np.linalg.norm(theta)
    h = np.asarray(traj.diagnostics.barrier)
    e = np.asarray(traj.diagnostics.tracking_error)
    nan = np.full(ts.shape, np.nan)
    return {
        "estimate_change": float(np.max(np.abs(theta_hat - np.asarray(controller.controller.theta0)[None]))),
        "param_error_held": float(rel[-1]), "theta_hat_final": theta_hat[-1].tolist(), "a_hat_final": a_hat[-1].tolist(),
        "b_hat_final": float(b_hat[-1]), "max_abs_u": float(np.abs(np.asarray(traj.us)).max()),
        "min_h": h.min(axis=0).tolist() if h.size else [],
        "time_min_h": float(ts[np.argmin(h.min(axis=1))]) if h.size else float("nan"),
        "tracking_rms": float(np.sqrt(np.mean(e**2))), "tracking_rms_last_10s": float(np.sqrt(np.mean(e[ts >= ts[-1] - 10] ** 2))),
        "_series": {"ts": ts, "xs": np.asarray(traj.xs), "us": np.asarray(traj.us), "v_opt": np.asarray(traj.diagnostics.v_opt)[:, 0],
                    "W": nan, "W_dot": nan, "a_hat": a_hat, "b_hat": b_hat, "h": h, "rel": rel},
    }


def min_h_second_half(series) -> float:
    r"""$\min_j \min_{t \ge T/2} h_j$ (nan without barrier rows): where the loop sits once FCL has learned."""
    h, ts = series["h"], series["ts"]
    return float(h[ts >= 0.5 * ts[-1]].min()) if h.size else float("nan")


def comparator_claims(barriers: bool):
    """Claims on the spec's non-adaptive comparator (§9 [P]) against the FCL QP-CLBF run in the same control mode."""

    def claims(scenario, output):
        res = output["results"]
        out = []
        for label, r in res.items():
            if "estimate_change" not in r:
                continue
            fcl_label, fcl = next(((k, v) for k, v in res.items() if "param_error_final" in v and v["control"] == r["control"]),
                                  (None, None))
            out.append(_claim(f"'{label}': the estimate stays at its initial guess (Gamma = 0)", r["estimate_change"] == 0.0,
                              f"max |Theta_hat(t) - Theta_hat(0)| = {r['estimate_change']:.3g}, relative parameter error held at "
                              f"{r['param_error_held']:.3g}", kind="construction"))
            if fcl is None:
                continue
            if not barriers:
                out.append(_claim(f"(5.20) spec §9 comparator: without adaptation the tracking is only UUB; '{fcl_label}' tracks better "
                                  f"than '{label}' over the last 10 s (RMS e)", fcl["tracking_rms_last_10s"] < r["tracking_rms_last_10s"],
                                  f"{fcl['tracking_rms_last_10s']:.3g} vs {r['tracking_rms_last_10s']:.3g} "
                                  f"(whole run {fcl['tracking_rms']:.3g} vs {r['tracking_rms']:.3g})"))
            else:
                ours, theirs = abs(fcl["min_h_second_half"]), abs(r["min_h_second_half"])
                out.append(_claim(f"(5.27) spec §9 comparator: with Theta_tilde held the eZCBF rows leave a barrier offset; at its closest "
                                  f"approach over the second half '{label}' sits farther from the boundary h = 0 (|min h|) than '{fcl_label}'",
                                  theirs > ours, f"|min h| over t >= T/2: {theirs:.3g} (min h = {r['min_h_second_half']:.3g}) vs "
                                  f"{ours:.3g} (min h = {fcl['min_h_second_half']:.3g})"))
        return out

    return claims


def plot_case(scenario, plant, reference, series: dict, path):
    """Figures like 5.1–5.4: tracking, a-hat and b-hat with true values, u and v_opt, W and W-dot, h1 and h2."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    n_rows = 5
    fig, axs = plt.subplots(n_rows, 1, figsize=(9, 14), sharex=True)
    first = next(iter(series.values()))
    ts = first["ts"]
    x_d = np.asarray(jax.vmap(lambda t: reference.value(t)[0])(jnp.asarray(ts)))
    axs[0].plot(ts, x_d, "k--", label="$x_d$")
    a_true, b_true = np.asarray(plant.a), float(plant.b)
    for j, a in enumerate(a_true):
        axs[1].axhline(a, color=f"C{j}", ls=":", lw=0.8)
    axs[1].axhline(b_true, color="k", ls=":", lw=0.8)
    for label, s in series.items():
        axs[0].plot(ts, s["xs"][:, 0], label=f"x ({label})")
        for j in range(s["a_hat"].shape[1]):
            axs[1].plot(ts, s["a_hat"][:, j], color=f"C{j}", label=f"$\\hat a_{j + 1}$ ({label})")
        axs[1].plot(ts, s["b_hat"], "k", label=f"$\\hat b$ ({label})")
        axs[2].plot(ts, s["us"][:, 0], label=f"u ({label})")
        axs[2].plot(ts, s["v_opt"], lw=0.8, label=f"$v_{{opt}}$ ({label})")
        axs[3].semilogy(ts, np.maximum(s["W"], 1e-16), label=f"W ({label})")
        axs[3].semilogy(ts, np.maximum(-s["W_dot"], 1e-16), ls="--", label=f"$-\\dot W$ ({label})")
        if s["h"].size:
            axs[4].plot(ts, s["h"][:, 0], label=f"$h_1$ ({label})")
            axs[4].plot(ts, s["h"][:, 1], label=f"$h_2$ ({label})")
    axs[4].axhline(0.0, color="k", lw=0.6)
    variant = scenario.variants[0]
    axs[2].axhline(variant["u_max"], color="r", ls=":", lw=0.8)
    axs[2].axhline(-variant["u_max"], color="r", ls=":", lw=0.8)
    names = ["$X_1$ vs $x_d$", "$\\hat a$, $\\hat b$ (dotted: true)", "u (N), $v_{opt}$", "W, $-\\dot W$", "$h_1, h_2$ (enforced only)"]
    for ax, name in zip(axs, names, strict=True):
        ax.set_ylabel(name)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=6, loc="upper right")
        ax.grid(alpha=0.3)
    axs[-1].set_xlabel("t (s)")
    fig.suptitle(f"{scenario.title} ({scenario.figure})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _build_controller(spec, model, reference, dt):
    return CONTROLLERS[spec["type"]].build({**spec, "sample_period": dt}, model, reference)


@register_runner("ch5_case")
def run_case(scenario, out_dir: Path, progress):
    """Each variant once on the true plant, with the Chapter 5 analysis and Figs. 5.1–5.4-style panels.

    `[experiment] also_continuous = true` reruns every variant with `control = "continuous"` (the
    continuous-time feedback of the thesis's proofs), labelled `<label> (continuous)`.
    """
    plant, model = build_plant(scenario.plant), build_plant(scenario.model)
    reference = build_reference(scenario.reference)
    kwargs = simulate_kwargs(scenario.simulation)
    x0 = jnp.asarray(scenario.simulation["x0"])
    modes = [kwargs["control"]]
    if scenario.experiment.get("also_continuous", False) and kwargs["control"] != "continuous":
        modes.append("continuous")
    results, series, timings = {}, {}, {}
    runs = [(v, m) for m in modes for v in scenario.variants]
    for i, (variant, mode) in enumerate(runs):
        label = variant["label"] if mode == kwargs["control"] else f"{variant['label']} ({mode})"
        controller = _build_controller(variant, model, reference, kwargs["dt"])
        progress(f"run {i + 1}/{len(runs)} '{label}': simulating ({mode} control)...")
        start = time.perf_counter()
        traj = simulate(plant, controller, x0, **{**kwargs, "control": mode})
        jax.block_until_ready(traj)
        timings[label] = {"seconds_including_compile": time.perf_counter() - start}
        analysis = (analyse_held_estimate if isinstance(controller, HeldEstimate) else analyse_case)(plant, controller, traj)
        series[label] = analysis.pop("_series")
        results[label] = {**_metrics_to_numpy(traj.metrics), **analysis, "control": mode,
                          "min_h_second_half": min_h_second_half(series[label])}
    path = out_dir / f"{scenario.name}_trajectories.png"
    plot_case(scenario, plant, reference, series, path)
    return {"results": results, "timings": timings, "figures": [path.name]}


@register_runner("ch5_sweep")
def run_sweep(scenario, out_dir: Path, progress):
    """One vmapped call over initial guesses (a(0), b(0)) x noise seeds; distribution of convergence times.

    `[experiment]`: `a0_scale` and `b0_scale` (lists of multipliers of the true a, b), `seeds` (int),
    `noise_std` (per-state sensor noise), `tolerance` (relative parameter error defining convergence).
    """
    exp = scenario.experiment
    for key in ("a0_scale", "b0_scale", "seeds", "noise_std", "tolerance"):
        if key not in exp:
            fail(f"experiment.{key}", "required for runner 'ch5_sweep'")
    plant, model = build_plant(scenario.plant), build_plant(scenario.model)
    reference = build_reference(scenario.reference)
    kwargs = simulate_kwargs(scenario.simulation)
    x0 = jnp.asarray(scenario.simulation["x0"])
    variant = scenario.variants[0]
    controller0 = _build_controller(variant, model, reference, kwargs["dt"])
    a_scale, b_scale = np.asarray(exp["a0_scale"], float), np.asarray(exp["b0_scale"], float)
    seeds = int(exp["seeds"])
    if scenario.simulation["t_final"] <= 5.0:  # `--quick` (horizon <= 5 s): a 2 x 2 x 2 smoke grid
        a_scale, b_scale, seeds = a_scale[[0, -1]], b_scale[[0, -1]], min(seeds, 2)
    A, B, S = np.meshgrid(a_scale, b_scale, np.arange(seeds), indexing="ij")
    members = A.size
    a_true, b_true = np.asarray(plant.a), float(plant.b)
    std = jnp.asarray(exp["noise_std"], float)
    period = kwargs["dt"]

    def member(a_s, b_s, seed):
        theta0 = theta_from_estimates(a_s * jnp.asarray(a_true), b_s * b_true)
        noise = GaussianNoise(jax.random.PRNGKey(seed), std, period)
        ctrl = eqx.tree_at(lambda c: (c.theta0, c.measurement_noise), controller0, (theta0, noise),
                           is_leaf=lambda x: x is None)
        traj = simulate(plant, ctrl, x0, **kwargs)
        cont = traj.controller_states
        theta_hat = cont.theta_hat if hasattr(cont, "theta_hat") else cont
        rel = jnp.linalg.norm(theta_hat - plant.theta[None], axis=1) / jnp.linalg.norm(plant.theta)
        return rel, traj.metrics

    progress(f"{members} members ({len(a_scale)} a0 x {len(b_scale)} b0 x {seeds} seeds) in one vmapped call...")
    start = time.perf_counter()
    rel, metrics = jit(jax.vmap(member))(jnp.asarray(A.ravel()), jnp.asarray(B.ravel()),
                                                      jnp.asarray(S.ravel(), jnp.int32))
    jax.block_until_ready(rel)
    elapsed = time.perf_counter() - start
    steps = round(scenario.simulation["t_final"] / scenario.simulation["dt"])
    progress(f"  done in {elapsed:.1f} s ({members * steps / elapsed:,.0f} sim-steps/s incl. compile)")
    ts = np.arange(rel.shape[1]) * kwargs["dt"] * kwargs["save_every"]
    rel = np.asarray(rel)
    tol = float(exp["tolerance"])
    times = np.asarray([settle_time(ts, r, tol) for r in rel])
    final = rel[:, -1]
    path = out_dir / f"{scenario.name}_convergence_times.png"
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 2, figsize=(11, 4))
    ok = np.isfinite(times)
    axs[0].hist(times[ok], bins=40)
    axs[0].set_xlabel(f"time until relative parameter error stays < {tol:g} (s)")
    axs[0].set_ylabel("members")
    axs[0].set_title(f"{ok.sum()} of {members} converged within {ts[-1]:.0f} s")
    axs[1].hist(np.log10(np.maximum(final, 1e-16)), bins=40)
    axs[1].set_xlabel("log10 final relative parameter error")
    fig.suptitle(f"{scenario.title}: {members} members, noise std {list(exp['noise_std'])}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    label = variant["label"]
    results = {label: {**{f.name: np.asarray(getattr(metrics, f.name)).reshape(members, -1)[:, 0] for f in dataclasses.fields(metrics)},
                       "convergence_time": times, "final_param_error": final, "members": members,
                       "converged_fraction": float(ok.mean()),
                       "convergence_time_quantiles": np.nanquantile(times, [0.05, 0.5, 0.95]) if ok.any() else [np.nan] * 3}}
    return {"results": results, "timings": {label: {"seconds_including_compile": elapsed, "members": members}},
            "figures": [path.name]}


# --- claims ------------------------------------------------------------------------------------
def _variant(output, i=0):
    label = list(output["results"])[i]
    return label, output["results"][label]


def _case_claims(thesis_time, barriers: bool, exact_params: bool):
    """Claims of one case: exact convergence (Cases 1, 3, 4 as the thesis states them) or the sluggish one (Case 2)."""

    def claims(scenario, output):
        out = []
        for label, r in output["results"].items():
            if "param_error_final" not in r:
                continue
            if exact_params:
                out.append(_claim(f"'{label}': |a_hat - a|, |b_hat - b| < 1e-3 at the end (§5.6, Theorem 7 / Remarks 35-36)",
                                  max(r["a_error_final"], r["b_error_final"]) < 1e-3,
                                  f"|a err| = {r['a_error_final']:.3g}, |b err| = {r['b_error_final']:.3g}, rel = {r['param_error_final']:.3g}"))
            else:
                out.append(_claim(f"'{label}': a_i, b converge sluggishly, close to their true values (Fig. 5.2(b)): relative error < 5 % at the end",
                                  r["param_error_final"] < 0.05,
                                  f"rel = {r['param_error_final']:.3g}, |a err| = {r['a_error_final']:.3g}, |b err| = {r['b_error_final']:.3g}"))
            if thesis_time is not None:
                t1 = r["time_rel_error_below_1pct"]
                factor = t1 / thesis_time if np.isfinite(t1) else float("nan")
                out.append(_claim(f"'{label}': parameters converge in about {thesis_time:g} s (thesis §5.6; 1 % relative error, within a factor 1.5)",
                                  bool(np.isfinite(factor) and factor <= 1.5),
                                  f"1 % reached at {t1:.3g} s (factor {factor:.3g}); |a|,|b| errors < 1e-3 at {r['time_ab_error_below_1e-3']:.3g} s"))
            if not barriers:
                out.append(_claim(f"'{label}': W (5.40) is non-increasing (Theorem 7): no one-sample increase above 1e-12 W0 while W > 1e-6 W0",
                                  r["max_W_increase_above_floor"] <= 1e-12 * r["W0"],
                                  f"largest increase while W > 1e-6 W0: {r['max_W_increase_above_floor']:.3g}; overall {r['max_W_increase']:.3g} "
                                  f"(W0 = {r['W0']:.3g}, W(T) = {r['W_final']:.3g}); max analytic W_dot at samples {r['max_W_dot']:.3g}"))
                out.append(_beta_claim(label, r))
                # Kept, labelled: with the run's own final stack the beta is only a consistency check (near 0, so vacuous,
                # where the stack is still nearly rank-deficient, as in quick runs; 0.39 / 0.27 at full size in Cases 1 / 3).
                out.append(_claim(f"'{label}': consistency (beta from the run's OWN final stack, not independent): log W rate > 0 "
                                  f"and >= beta of (5.48) with that stack",
                                  r["log_W_rate"] > 0 and r["log_W_rate"] >= r["beta_theorem7_final_stack"],
                                  f"fitted rate {r['log_W_rate']:.3g} 1/s after full rank at {r['time_full_rank']:.3g} s; "
                                  f"beta (final stack) = {r['beta_theorem7_final_stack']:.3g}"))
            else:
                mh = min(r["min_h"]) if r["min_h"] else float("nan")
                v = scenario.variants[0]
                approached = mh < 0.1 * (v["barrier_upper"] - v["barrier_lower"]) / 2  # else the barrier was never tested
                out.append(_claim(f"'{label}': h1, h2 >= -1e-6 at every sample (forward invariance, §5.6; {r['control']} control)",
                                  (mh >= -1e-6) if approached else None,
                                  ("" if approached else "the barrier was never approached (min h >= 10 % of the half-width); ") + f"min h1, h2 = {np.round(r['min_h'], 6).tolist()} (at t = {r['time_min_h']:.3g} s); "
                                  f"relaxed-QP fraction {float(r['relaxed_fraction']):.3g}"))
            out.append(_claim(f"'{label}': Remark 34 (non-normative spec value): the input bound never binds, max|u| < u_max",
                              r["max_abs_u"] < scenario.variants[0]["u_max"], f"max|u| = {r['max_abs_u']:.3g} N"))
        return out

    return claims


def _beta_claim(label, r):
    """Theorem 7 (5.48): the run's log-W rate against beta from Table 5.1's values and the reference's excitation."""
    rate = r["log_W_rate"]
    beta = r.get("beta_theorem7_reference")
    if beta is None:
        return _claim(f"'{label}': Theorem 7 (5.48): log W decays at rate >= beta", None, "no filtered regressor (not an FCL law)")
    terms = r["beta_theorem7_reference_terms"]
    return _claim(
        f"'{label}': Theorem 7 (5.48): log W decays at rate >= beta evaluated from independent quantities (true |b| and "
        f"Theta of Table 5.1, P, eta, Gamma, and Z Z^T modelled as m x mean(Y_f Y_f^T) along the reference)",
        None if not np.isfinite(rate) else rate >= beta,
        ("the stack never reached full rank inside the horizon (no rate fitted); " if not np.isfinite(rate) else "")
        + f"fitted rate {rate:.3g} 1/s over [t_rank = {r['time_full_rank']:.3g} s, T]; beta (reference) = {beta:.3g} "
        f"(min(eta lambda_min(P) = {terms['eta_lambda_min_P']:.3g}, lambda_min(H) = {terms['lambda_min_H']:.3g}) / max(...)); "
        f"for comparison beta with the run's own final stack {r['beta_theorem7_final_stack']:.3g}",
    )


register_claims("ch5-case1-mass-damper")(lambda s, o: _case_claims(20.0, False, True)(s, o) + comparator_claims(False)(s, o))
register_claims("ch5-case2-mass-damper-barriers")(lambda s, o: _case_claims(None, True, False)(s, o) + comparator_claims(True)(s, o))
register_claims("ch5-case3-underwater-vehicle")(_case_claims(10.0, False, True))
register_claims("ch5-case4-underwater-vehicle-barriers")(_case_claims(None, True, True))


@register_claims("ch5-noise-fcl-vs-cl")
def _noise_claims(scenario, output):
    res = output["results"]
    fcl = next(r for lbl, r in res.items() if "FCL" in lbl)
    cl = next(r for lbl, r in res.items() if "CL" in lbl and "FCL" not in lbl)
    std = scenario.variants[0]["noise_std"]
    return [_claim(f"Remark 33: with noisy X (std {std}), FCL's final relative parameter error is smaller than smoother-CL's",
                   fcl["param_error_final"] < cl["param_error_final"],
                   f"FCL {fcl['param_error_final']:.3g} vs CL {cl['param_error_final']:.3g}")]


def _sweep_claims(thesis_time, case):
    def claims(scenario, output):
        label, r = _variant(output)
        q = np.asarray(r["convergence_time_quantiles"], float)
        return [_claim(f"sweep: every member converges (relative error < {scenario.experiment['tolerance']}) within the horizon",
                       r["converged_fraction"] == 1.0,
                       f"{r['converged_fraction']:.1%} of {r['members']}; time quantiles 5/50/95 % = {np.round(q, 2).tolist()} s"),
                _claim(f"sweep: median convergence time within a factor 1.5 of the thesis's {thesis_time:g} s (Case {case})",
                       bool(r["converged_fraction"] >= 0.5 and np.isfinite(q[1]) and q[1] <= 1.5 * thesis_time),
                       f"median {q[1]:.3g} s over the converged members")]

    return claims


register_claims("ch5-sweep-case1")(_sweep_claims(20.0, 1))
register_claims("ch5-sweep-case3")(_sweep_claims(10.0, 3))
