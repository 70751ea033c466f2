"""Plots of sweep surfaces: a 3-D surface next to a heatmap, as in the thesis's Figs. 2.5, 2.6 and 2.9."""

from collections.abc import Sequence

import numpy as np


def plot_surfaces(
    x_values,
    y_values,
    surfaces: Sequence[tuple[str, np.ndarray]],
    *,
    x_label: str,
    y_label: str,
    z_label: str,
    title: str,
    path=None,
    log_z: bool = False,
):
    """Plot one or more surfaces `Z[i, j]` over `(x_values[i], y_values[j])`.

    Top row: every surface in one 3-D plot (so "which lies below" is visible, as in Fig. 2.5);
    bottom row: one heatmap per surface on a shared colour scale, with the cell values written in.

    Args:
        x_values: First grid axis (rows of Z).
        y_values: Second grid axis (columns of Z).
        surfaces: `(label, Z)` pairs.
        x_label: Label of the first axis.
        y_label: Label of the second axis.
        z_label: Label of the surface values.
        title: Figure title.
        path: If given, save the figure there (PNG) and close it.
        log_z: Colour the heatmaps on a log scale.

    Returns:
        The matplotlib figure (or None when saved to `path`).
    """
    import matplotlib

    if path is not None:
        matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm, Normalize

    x_values, y_values = np.asarray(x_values), np.asarray(y_values)
    n = len(surfaces)
    fig = plt.figure(figsize=(6.5 * max(n, 2), 11.0))
    X, Y = np.meshgrid(x_values, y_values, indexing="ij")
    ax3d = fig.add_subplot(2, 1, 1, projection="3d")
    colours = ["tab:blue", "tab:red", "tab:green", "tab:orange", "tab:purple"]
    for k, (label, Z) in enumerate(surfaces):
        Zp = np.log10(np.maximum(Z, 1e-12)) if log_z else Z
        ax3d.plot_surface(X, Y, Zp, alpha=0.55, color=colours[k % len(colours)], label=label, edgecolor="k", linewidth=0.2)
    ax3d.set_xlabel(x_label)
    ax3d.set_ylabel(y_label)
    ax3d.set_zlabel(("log10 " if log_z else "") + z_label)
    ax3d.legend(loc="upper left")
    ax3d.set_title(title)
    all_z = np.concatenate([np.ravel(Z) for _, Z in surfaces])
    finite = all_z[np.isfinite(all_z)]
    lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    norm = LogNorm(vmin=max(lo, 1e-12), vmax=max(hi, 1e-11)) if log_z else Normalize(vmin=lo, vmax=hi if hi > lo else lo + 1)
    dx = (x_values[-1] - x_values[0]) / max(len(x_values) - 1, 1) if len(x_values) > 1 else 1.0
    dy = (y_values[-1] - y_values[0]) / max(len(y_values) - 1, 1) if len(y_values) > 1 else 1.0
    # Cell edges, so that each value sits at the centre of its own cell.
    extent = [x_values[0] - dx / 2, x_values[-1] + dx / 2, y_values[0] - dy / 2, y_values[-1] + dy / 2]
    for k, (label, Z) in enumerate(surfaces):
        ax = fig.add_subplot(2, n, n + k + 1)
        im = ax.imshow(np.asarray(Z).T, origin="lower", aspect="auto", norm=norm, cmap="viridis", extent=extent)
        if Z.size <= 144:
            for i, xv in enumerate(x_values):
                for j, yv in enumerate(y_values):
                    ax.text(xv, yv, f"{Z[i, j]:.2g}", ha="center", va="center", fontsize=6, color="w")
        ax.set_xlabel(x_label)
        ax.set_ylabel(y_label)
        ax.set_title(f"{label}: {z_label}")
        fig.colorbar(im, ax=ax)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
        plt.close(fig)
        return None
    return fig
