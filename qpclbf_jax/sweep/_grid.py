"""Grid sweeps: a whole surface of closed-loop runs as one `jax.vmap`ped call."""

import itertools
from collections.abc import Callable, Mapping

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PyTree

from .._compile import filter_jit


class GridResult(eqx.Module):
    """Outputs of `grid_sweep`, each leaf with leading axes `shape` (one per grid axis, in order).

    Attributes:
        axes: Axis names, in order.
        values: The axis values, one 1-D array per axis.
        outputs: The function's outputs with leading grid axes.
    """

    axes: tuple[str, ...] = eqx.field(static=True)
    values: tuple[Float[Array, " g"], ...]
    outputs: PyTree

    @property
    def shape(self) -> tuple[int, ...]:
        """Grid shape."""
        return tuple(int(v.shape[0]) for v in self.values)


def grid_sweep(
    fn: Callable[..., PyTree],
    axes: Mapping[str, Float[Array, " g"]],
    *,
    batch_size: int | None = None,
    jit: bool = True,
) -> GridResult:
    """Evaluate `fn(**point)` on the Cartesian product of `axes` as one vmapped call.

    Args:
        fn: Pure function of keyword scalars (one per axis) returning a PyTree of arrays.
        axes: Ordered mapping axis name → 1-D values.
        batch_size: If given, `jax.lax.map` runs the flattened grid in vmapped batches of this
            size (bounded memory for very large grids); otherwise the whole grid is one `vmap`.
        jit: Compile the sweep (default). Set False when `fn` is already jitted inside.

    Returns:
        A `GridResult` whose outputs have leading shape `(len(axes[a0]), len(axes[a1]), ...)`.

    Raises:
        ValueError: If an axis is empty or not one-dimensional.
    """
    names = tuple(axes)
    values = []
    for name in names:
        v = jnp.asarray(axes[name])
        if v.ndim != 1 or v.shape[0] == 0:
            raise ValueError(f"grid_sweep: axis {name!r} must be a non-empty 1-D array, got shape {v.shape}.")
        values.append(v)
    mesh = jnp.meshgrid(*values, indexing="ij")
    flat = {name: m.reshape(-1) for name, m in zip(names, mesh, strict=True)}
    shape = tuple(int(v.shape[0]) for v in values)

    def run(points):
        if batch_size is None:
            return jax.vmap(lambda p: fn(**p))(points)
        return jax.lax.map(lambda p: fn(**p), points, batch_size=batch_size)

    if jit:
        run = filter_jit(run)
    out = run(flat)
    out = jax.tree_util.tree_map(lambda leaf: leaf.reshape(shape + leaf.shape[1:]), out)
    return GridResult(axes=names, values=tuple(values), outputs=out)


def grid_points(axes: Mapping[str, np.ndarray]) -> list[dict[str, float]]:
    """The grid as a list of dicts, row-major (the order of `grid_sweep`'s flattened batch)."""
    names = list(axes)
    return [dict(zip(names, combo, strict=True)) for combo in itertools.product(*(np.asarray(axes[n]).tolist() for n in names))]
