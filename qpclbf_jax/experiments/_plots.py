"""Trajectory figures in the style of the thesis (tracking, input with bounds, v_opt, V, barriers)."""

import numpy as np


def plot_trajectories(scenario, trajectories: dict, reference, path):
    """One column of panels, every variant overlaid: x1 vs y_d, x2 (with velocity bounds), u (±u_max), v_opt, V."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(5, 1, figsize=(9, 13), sharex=True)
    first = next(iter(trajectories.values()))
    ts = np.asarray(first.ts)
    y_d = np.asarray([reference.value(t)[0] for t in ts[:: max(1, len(ts) // 2000)]])
    axs[0].plot(ts[:: max(1, len(ts) // 2000)], y_d, "k--", label="y_d")
    for variant in scenario.variants:
        traj = trajectories[variant["label"]]
        ts, xs, us = np.asarray(traj.ts), np.asarray(traj.xs), np.asarray(traj.us)
        axs[0].plot(ts, xs[:, 0], label=variant["label"])
        axs[1].plot(ts, xs[:, 1], label=variant["label"])
        axs[2].plot(ts, us[:, 0], label=variant["label"], lw=0.7)
        axs[3].plot(ts, np.asarray(traj.diagnostics.v_opt)[:, 0], label=variant["label"], lw=0.7)
        axs[4].semilogy(ts, np.maximum(np.asarray(traj.diagnostics.lyapunov), 1e-16), label=variant["label"])
        if "v_min" in variant:
            for bound in (variant["v_min"], variant["v_max"]):
                axs[1].axhline(bound, color="r", ls=":", lw=1)
        axs[2].axhline(variant["u_max"], color="r", ls=":", lw=1)
        axs[2].axhline(-variant["u_max"], color="r", ls=":", lw=1)
    for ax, label in zip(axs, ["x1 (rad)", "x2 (rad/s)", "u (N·m)", "v_opt", "V_γ"]):
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axs[0].legend(loc="upper right", fontsize=8)
    axs[-1].set_xlabel("t (s)")
    axs[0].set_title(f"{scenario.title} ({scenario.figure})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_quasi_static(title: str, qse: dict, amplitude, path):
    """Fig. 3.2: quasi-static spring forces (left) and foot angle (right) vs the leg angle, with the stabilisation range.

    `qse` is `foot_leg_stabilisation_range`'s dict; the range ends are red dashed lines as in the thesis, and the
    chosen reference amplitude ±A is drawn dotted, so one sees that the reference stays inside.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    alpha = qse["alpha"]
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4))
    left.plot(alpha, qse["F_sre"], color="C0", label="$F_{sre}$ (right spring)")
    left.plot(alpha, qse["F_sle"], color="C1", label="$F_{sle}$ (left spring)")
    left.axhline(0.0, color="k", lw=0.6)
    left.set_ylabel("quasi-static spring force (N)")
    right.plot(alpha, qse["theta_e"], color="C2", label=r"$\theta_e$ (foot angle)")
    right.set_ylabel(r"quasi-static foot angle $\theta_e$ (rad)")
    for ax in (left, right):
        for end in (qse["alpha_low"], qse["alpha_high"]):
            if np.isfinite(end):
                ax.axvline(end, color="r", ls="--", lw=1)
        for a in (-amplitude, amplitude):
            ax.axvline(a, color="gray", ls=":", lw=1)
        ax.set_xlabel(r"leg angle $\alpha_0$ (rad)")
        ax.grid(alpha=0.3)
    left.plot([], [], color="r", ls="--", label=f"range [{qse['alpha_low']:.3f}, {qse['alpha_high']:.3f}] rad")
    left.plot([], [], color="gray", ls=":", label=f"reference ±A = ±{amplitude:g} rad")
    left.legend(fontsize=8, loc="upper center")
    right.legend(fontsize=8, loc="upper left")
    fig.suptitle(f"Fig. 3.2: quasi-static equilibria (3.64)–(3.65), {title}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_active_tracking(title: str, plant, reference, trajectories: dict, variants, names, path):
    """A Ch.3 run with several active coordinates: one row per active coordinate (position vs reference, tracking
    error, input with its bounds) and a last row with the passive coordinates; every variant overlaid.

    `names` is `(passive, active, inputs)`: axis labels with units, one per coordinate.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    passive, active, inputs = names
    n, l = plant.num_dof, plant.num_passive
    na = n - l
    fig, axs = plt.subplots(na + 1, 3, figsize=(15, 3.2 * (na + 1)), squeeze=False)
    ts0 = np.asarray(next(iter(trajectories.values())).ts)
    ref = np.asarray([np.asarray(reference.value(t)) for t in ts0]).reshape(ts0.shape[0], -1)
    for i in range(na):
        axs[i, 0].plot(ts0, ref[:, i if ref.shape[1] > 1 else 0], "k--", lw=1, label="reference")
    for k, (label, traj) in enumerate(trajectories.items()):
        ts, xs, us = np.asarray(traj.ts), np.asarray(traj.xs), np.asarray(traj.us)
        e = np.asarray(traj.diagnostics.tracking_error).reshape(ts.shape[0], -1)
        for i in range(na):
            axs[i, 0].plot(ts, xs[:, l + i], color=f"C{k}", lw=0.8, label=label)
            axs[i, 1].plot(ts, e[:, i], color=f"C{k}", lw=0.8, label=label)
            axs[i, 2].plot(ts, us[:, i], color=f"C{k}", lw=0.5, label=label)
        for j in range(l):
            axs[na, 0].plot(ts, xs[:, j], color=f"C{k}", lw=0.8, label=label)
        axs[na, 1].plot(ts, np.asarray(traj.diagnostics.lyapunov), color=f"C{k}", lw=0.8, label=label)
        axs[na, 2].plot(ts, np.asarray(traj.discrete_states.robust_gain), color=f"C{k}", lw=0.8, label=label)
    for v in variants:
        for i in range(na):
            axs[i, 2].axhline(v["u_max"], color="r", ls=":", lw=0.8)
            axs[i, 2].axhline(v["u_min"], color="r", ls=":", lw=0.8)
    for i in range(na):
        axs[i, 0].set_ylabel(active[i])
        axs[i, 1].set_ylabel(f"tracking error of {active[i]}")
        axs[i, 2].set_ylabel(inputs[i])
    axs[na, 0].set_ylabel(", ".join(passive))
    axs[na, 1].set_ylabel("CLF V(ζ)")
    axs[na, 1].set_yscale("log")
    axs[na, 2].set_ylabel("robust gain K_r")
    for ax in axs.ravel():
        ax.grid(alpha=0.3)
        ax.set_xlabel("t (s)")
    axs[0, 0].legend(fontsize=7, loc="upper right")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
