"""Vectorised sweeps: grids of closed-loop runs as one `jax.vmap`, and their plots."""

from ._grid import GridResult as GridResult, grid_points as grid_points, grid_sweep as grid_sweep
from ._plot import plot_surfaces as plot_surfaces
