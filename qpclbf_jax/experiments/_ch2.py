"""Chapter 2 registrations: the pendulum (2.86) and the Chapter 2 controllers."""

import jax
import jax.numpy as jnp

from ..certificates import rapid_exponential_clf
from ..controllers import QPARCLBF, QPARCLF, QPCLBF, QPCLF
from ..controllers._qp_arclf import PAIRINGS
from ..estimators import KinematicKalmanFilter
from ..plants import InvertedPendulum
from ._registry import ControllerType, Field, PlantType, fail, register_controller, register_plant

register_plant("pendulum", PlantType(
    fields={"theta": Field("vector", [1.0, -1.0], length=2, doc="coefficients of [sin x1, x2|x2|]"),
            "b": Field("number", 1.0, nonzero=True, doc="control coefficient")},
    build=lambda spec: InvertedPendulum(theta=jnp.asarray(spec["theta"]), b=spec["b"]),
    state_dim=2,
    perturb=lambda plant, delta_theta=0.0, delta_b=0.0: plant.perturbed(delta_theta, delta_b),
    sweep_axes={"delta_theta": -1.0, "delta_b": -1.0},
))

OUTER_LAYER_FIELDS = {
    "gamma": Field("number", 2.0, positive=True, doc="RES-CLF gamma (an inverse rate, spec §9 #2)"),
    "Q": Field("spd", [[1.0, 0.0], [0.0, 1.0]], length=2, doc="CARE weight"),
    "robust_gain": Field("number", 0.0, nonnegative=True, doc="K_r of (2.38)"),
    "slack_weight": Field("number", 100.0, positive=True, doc="l of (2.40)"),
    "u_max": Field("number", 3.0, positive=True, doc="torque bound"),
    "b0": Field("number", 1.0, nonzero=True, doc="nominal control coefficient"),
}
BARRIER_FIELDS = {
    "barrier_gain": Field("number", 100.0, positive=True, doc="alpha_41 = alpha_42 = beta"),
    "v_min": Field("number", -1.0),
    "v_max": Field("number", 1.0),
}


def _check_velocity_bounds(where, spec):
    if not spec["v_max"] > spec["v_min"]:
        fail(f"{where}.v_max", f"expected v_max > v_min = {spec['v_min']}, got {spec['v_max']}")


def _outer(spec, model, reference):
    return dict(reference=reference, model=model, clf=rapid_exponential_clf(jnp.asarray(spec["Q"]), spec["gamma"]),
                robust_gain=spec["robust_gain"], slack_weight=spec["slack_weight"], u_max=spec["u_max"], b0=spec["b0"])


register_controller("qp_clf", ControllerType(
    fields=OUTER_LAYER_FIELDS,
    build=lambda spec, model, reference: QPCLF(**_outer(spec, model, reference)),
))
register_controller("qp_clbf", ControllerType(
    fields={**OUTER_LAYER_FIELDS, **BARRIER_FIELDS},
    build=lambda spec, model, reference: QPCLBF(**_outer(spec, model, reference), barrier_gain=spec["barrier_gain"],
                                                v_min=spec["v_min"], v_max=spec["v_max"]),
    check=_check_velocity_bounds,
))


# --- the proposed controllers ---------------------------------------------------------------
def _arclf_extra_metrics(traj, plant, controller):
    """Fig. 2.6: RMSE of θ̂ − θ_true and of ε̂_e over the stored points, on the saved samples.

    θ_true is the true plant's θ. When b ≠ b0 the targets contain Δb·u, which is not in span Φ,
    so θ̂ converges to a biased value (spec §4.2); this RMSE then measures that bias.
    """
    theta = traj.controller_states
    err = theta - plant.theta[None]
    eps = jax.vmap(lambda stack, th: stack.residuals(th)[:, 0])(traj.discrete_states.stack, theta)
    counts = jnp.maximum(jnp.sum(traj.discrete_states.stack.mask), 1)
    theta_ls, residual = stack_least_squares(traj.final_controller_state[1].stack)
    return {"rmse_theta": jnp.sqrt(jnp.mean(jnp.sum(err**2, axis=-1))),
            "rmse_eps": jnp.sqrt(jnp.sum(eps**2) / counts),
            "theta_final": theta[-1], "stack_theta_ls": theta_ls, "stack_lsq_residual": residual}


def stack_least_squares(stack):
    r"""The least-squares fit of the final stack, $\theta_{ls} = H^{-1}b$, and its RMS residual over the stored points.

    The residual $\sqrt{\mathrm{mean}_i(\Phi_i^T\theta_{ls} - \hat f_i)^2}$ measures how consistent the stored
    targets are with *some* $\theta$ in span $\Phi$: the pairing error of the difference targets (and $\Delta b\,u$
    when $b \ne b_0$). NaN while the stack is rank-deficient.
    """
    H, b = stack.normal_equations()
    full = stack.rank() >= H.shape[0]
    theta_ls = jnp.linalg.solve(jnp.where(full, H, jnp.eye(H.shape[0], dtype=H.dtype)), b)
    theta_ls = jnp.where(full, theta_ls, jnp.nan)
    res = stack.residuals(theta_ls)[:, 0]
    count = jnp.maximum(jnp.sum(stack.mask), 1)
    return theta_ls, jnp.where(full, jnp.sqrt(jnp.sum(jnp.where(stack.mask, res, 0.0) ** 2) / count), jnp.nan)


def _arclf_figures(scenario, label, traj, plant, controller, out_dir):
    """Figs. 2.3–2.4 style: θ̂ against θ*, f against f̂, and ε̂_i."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    import numpy as np

    ts = np.asarray(traj.ts)
    theta = np.asarray(traj.controller_states)
    xs = traj.xs
    f_true = np.asarray(jax.vmap(plant.drift)(xs))
    f_hat = np.asarray(jax.vmap(lambda x, th: jnp.dot(th, controller.model.regressor(x)))(xs, traj.controller_states))
    eps = np.asarray(jax.vmap(lambda s, th: s.residuals(th)[:, 0])(traj.discrete_states.stack, traj.controller_states))
    mask = np.asarray(traj.discrete_states.stack.mask)
    fig, axs = plt.subplots(3, 1, figsize=(9, 9), sharex=True)
    for j in range(theta.shape[1]):
        axs[0].plot(ts, theta[:, j], label=f"θ̂{j + 1}")
        axs[0].axhline(float(plant.theta[j]), color="k", ls="--", lw=0.8)
    axs[0].set_ylabel("θ̂ (dashed: θ of the true plant)")
    axs[0].legend()
    axs[1].plot(ts, f_true, "k--", label="f(x)")
    axs[1].plot(ts, f_hat, label="f̂(x) = θ̂ᵀΦ(x)", lw=0.8)
    axs[1].legend()
    axs[1].set_ylabel("f")
    for i in range(eps.shape[1]):
        axs[2].plot(ts, np.where(mask[:, i], eps[:, i], np.nan), label=f"ε̂_e{i + 1}", lw=0.8)
    axs[2].set_ylabel("ε̂_ei (stored points)")
    axs[2].set_xlabel("t (s)")
    axs[2].legend(fontsize=7)
    axs[0].set_title(f"{scenario.title}: {label} (Fig. 2.4 style)")
    fig.tight_layout()
    name = f"{scenario.name}_{_slug(label)}_learning.png"
    fig.savefig(out_dir / name, dpi=110)
    plt.close(fig)
    return [name]


def _arclbf_extra_metrics(traj, plant, controller):
    """RMSE of ε̂_e over the stored points with the weights at each saved sample."""
    W1, W2 = traj.controller_states

    def residuals(stack, w1, w2):
        pred = jax.vmap(lambda z: controller.network(w1, w2, z))(stack.regressors[:, 0, :])
        return jnp.where(stack.mask, pred - stack.targets[:, 0], 0.0)

    eps = jax.vmap(residuals)(traj.discrete_states.stack, W1, W2)
    counts = jnp.maximum(jnp.sum(traj.discrete_states.stack.mask), 1)
    return {"rmse_eps": jnp.sqrt(jnp.sum(eps**2) / counts)}


def _arclbf_figures(scenario, label, traj, plant, controller, out_dir):
    """Figs. 2.7–2.8 style: ‖Ŵ1‖, Ŵ2, Ĝ against G, and ε̂_i."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    import numpy as np

    ts = np.asarray(traj.ts)
    W1, W2 = traj.controller_states
    us = traj.us[:, 0]
    # G(x, u*) = f(x) + Δb u* with Δb = b − b0 (2.11), evaluated along the run.
    G = np.asarray(jax.vmap(lambda x, u: plant.drift(x) + (plant.b - controller.b0) * u)(traj.xs, us))
    G_hat = np.asarray(jax.vmap(lambda x, u, w1, w2: controller.network(w1, w2, controller.network_input(x, u)))(traj.xs, us, W1, W2))
    rank = np.asarray(jax.vmap(lambda s: s.rank())(traj.discrete_states.stack))
    fig, axs = plt.subplots(4, 1, figsize=(9, 11), sharex=True)
    axs[0].plot(ts, np.asarray(W1).reshape(len(ts), -1), lw=0.6)
    axs[0].set_ylabel("Ŵ1 entries")
    axs[1].plot(ts, np.asarray(W2), lw=0.6)
    axs[1].set_ylabel("Ŵ2 entries")
    axs[2].plot(ts, G, "k--", label="G(x, u*)")
    axs[2].plot(ts, G_hat, lw=0.8, label="Ĝ")
    axs[2].legend()
    axs[3].step(ts, rank, where="post")
    axs[3].set_ylabel("rank of the NN stack")
    axs[3].set_xlabel("t (s)")
    axs[0].set_title(f"{scenario.title}: {label} (Fig. 2.8 style)")
    fig.tight_layout()
    name = f"{scenario.name}_{_slug(label)}_learning.png"
    fig.savefig(out_dir / name, dpi=110)
    plt.close(fig)
    return [name]


def _slug(label: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in label).strip("_").lower()


CL_FIELDS = {
    "eta_a": Field("number", 1.0, nonnegative=True, doc="instantaneous gain of (2.41)"),
    "eta_b": Field("number", 1.0, nonnegative=True, doc="concurrent-learning gain of (2.41)"),
    "theta0": Field("vector", [0.0, 0.0], length=2, doc="initial estimate"),
    "record_threshold": Field("number", 0.1, nonnegative=True, doc="novelty threshold of the stack"),
    "capacity": Field("int", 5, positive=True, doc="history-stack size"),
    "derivative": Field("string", "difference", choices=("difference", "smoother")),
    "pairing": Field("string", "interval", choices=PAIRINGS,
                     doc="regressor stored with a difference target: interval mean (default), midpoint, backward (literal)"),
    "smoother_lag": Field("int", 20, positive=True),
    "smoother_jerk_intensity": Field("number", 10.0, positive=True),
    "smoother_position_std": Field("number", 1e-3, positive=True),
    "smoother_velocity_std": Field("number", 1e-3, positive=True),
}
NN_FIELDS = {
    "eta_a1": Field("number", 1.0, nonnegative=True), "eta_a2": Field("number", 1.0, nonnegative=True),
    "eta_b1": Field("number", 1.0, nonnegative=True), "eta_b2": Field("number", 5.0, nonnegative=True),
    "eta_e": Field("number", 1.0, nonnegative=True),
    "bias_input": Field("number", 1.0), "bias_hidden": Field("number", 1.0),
    "slope": Field("number", 1.0, positive=True), "hidden": Field("int", 8, positive=True),
    "init_scale": Field("number", 3.0, nonnegative=True, doc="W1(0) ~ U(-s, s)"),
    "seed": Field("int", 0, nonnegative=True, doc="seed of W1(0)"),
    "record_threshold": Field("number", 0.1, nonnegative=True), "capacity": Field("int", 5, positive=True),
    "exact_gradient": Field("bool", False, doc="non-thesis variant of the W2 CL term (spec §5.4)"),
}


def _build_arclf(spec, model, reference):
    smoother = KinematicKalmanFilter(spec["sample_period"], spec["smoother_jerk_intensity"], spec["smoother_position_std"],
                                     spec["smoother_velocity_std"], lag=spec["smoother_lag"])
    return QPARCLF(**_outer(spec, model, reference), eta_a=spec["eta_a"], eta_b=spec["eta_b"],
                   theta0=jnp.asarray(spec["theta0"]), record_threshold=spec["record_threshold"],
                   capacity=spec["capacity"], derivative=spec["derivative"], pairing=spec["pairing"], smoother=smoother)


def _build_arclbf(spec, model, reference):
    outer = _outer(spec, model, reference)
    outer.pop("model")
    W1, W2 = QPARCLBF.initial_weights(jax.random.PRNGKey(spec["seed"]), spec["hidden"], spec["init_scale"])
    return QPARCLBF(**outer, barrier_gain=spec["barrier_gain"], v_min=spec["v_min"], v_max=spec["v_max"], W1_0=W1, W2_0=W2,
                    eta_a1=spec["eta_a1"], eta_a2=spec["eta_a2"], eta_b1=spec["eta_b1"], eta_b2=spec["eta_b2"],
                    eta_e=spec["eta_e"], bias_input=spec["bias_input"], bias_hidden=spec["bias_hidden"],
                    slope=spec["slope"], record_threshold=spec["record_threshold"], capacity=spec["capacity"],
                    exact_gradient=spec["exact_gradient"])


register_controller("qp_arclf", ControllerType(
    fields={**OUTER_LAYER_FIELDS, **CL_FIELDS}, build=_build_arclf,
    extra_metrics=_arclf_extra_metrics, extra_metric_names=("rmse_theta", "rmse_eps", "stack_lsq_residual"),
    figures=_arclf_figures,
))
register_controller("qp_arclbf", ControllerType(
    fields={**OUTER_LAYER_FIELDS, **BARRIER_FIELDS, **NN_FIELDS}, build=_build_arclbf, check=_check_velocity_bounds,
    extra_metrics=_arclbf_extra_metrics, extra_metric_names=("rmse_eps",), figures=_arclbf_figures,
))
