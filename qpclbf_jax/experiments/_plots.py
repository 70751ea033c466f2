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
