"""Small helpers shared by every subpackage."""

import functools

import jax.numpy as jnp

# Strong (non-weak) float dtype: a Python float and a float64 array then trace the same way,
# so changing a gain value never recompiles (see STYLE.md §3).
as_float = functools.partial(jnp.asarray, dtype=float)


def as_inexact(x):
    """`jnp.asarray`, keeping a floating dtype (float32 stays float32) and making ints floats.

    For function inputs: unlike `as_float` (for Module fields), it never promotes float32 to
    float64, so a float32 run stays float32 end to end.
    """
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.inexact) else x.astype(float)
