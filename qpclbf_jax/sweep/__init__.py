"""Vectorised sweeps: grids of closed-loop runs as one `jax.vmap`, seeded Monte Carlo in chunks, sharding over devices, plots."""

from ._grid import GridResult as GridResult, grid_points as grid_points, grid_sweep as grid_sweep
from ._monte_carlo import (
    PERCENTILES as PERCENTILES,
    BrownianDisturbance as BrownianDisturbance,
    MonteCarloResult as MonteCarloResult,
    monte_carlo as monte_carlo,
    plot_histograms as plot_histograms,
    sample_uniform as sample_uniform,
    summarise as summarise,
)
from ._plot import plot_surfaces as plot_surfaces
from ._sharding import batch_mesh as batch_mesh, sharded_map as sharded_map
