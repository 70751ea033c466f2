"""Small helpers shared by every subpackage."""

import functools

import jax.numpy as jnp

# Strong (non-weak) float dtype: a Python float and a float64 array then trace the same way,
# so changing a gain value never recompiles (see STYLE.md §3).
as_float = functools.partial(jnp.asarray, dtype=float)
