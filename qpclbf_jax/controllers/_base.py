"""Re-export of the controller interface, which lives in `qpclbf_jax._interfaces` (below `sim`)."""

from .._interfaces import (
    AbstractController as AbstractController,
    Diagnostics as Diagnostics,
    jax_tree_zeros_like as jax_tree_zeros_like,
)
