"""Grid sweeps: a whole surface of closed-loop runs as one `jax.vmap`ped call, or in batches with progress."""

import itertools
import math
from collections.abc import Callable, Mapping

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PyTree

from .._compile import _trace_state_clean, jit as jit_fn
from ._chunks import compile_checked, run_in_chunks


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
    progress: Callable[[int, int], None] | None = None,
) -> GridResult:
    """Evaluate `fn(**point)` on the Cartesian product of `axes` as one vmapped call (or in vmapped batches).

    Before anything is allocated the compiled program's memory is checked against the memory
    available (see `qpclbf_jax.sweep._chunks`): a grid that would not fit raises a `ValueError`
    naming the `batch_size` to use. The grid's points are generated per batch, so a large grid
    never exists as a whole on the host or the device.

    Args:
        fn: Pure function of keyword scalars (one per axis) returning a PyTree of arrays.
        axes: Ordered mapping axis name → 1-D values.
        batch_size: If given, the flattened grid runs in vmapped batches of this size, one call of
            the same compiled program each (bounded memory for very large grids; the last batch is
            padded); otherwise the whole grid is one `vmap`.
        jit: Compile the sweep (default). Set False when `fn` is already jitted inside (no memory check then).
        progress: Called as `progress(batches_done, num_batches)` on the host after each batch has finished
            (e.g. `qpclbf_jax.experiments.Progress().chunks("surface")`).

    Returns:
        A `GridResult` whose outputs have leading shape `(len(axes[a0]), len(axes[a1]), ...)`.

    Raises:
        ValueError: If an axis is empty or not one-dimensional, `batch_size < 1`, or the sweep would not
            fit in memory (`InsufficientMemoryError`).
    """
    names = tuple(axes)
    values = []
    for name in names:
        v = jnp.asarray(axes[name])
        if v.ndim != 1 or v.shape[0] == 0:
            raise ValueError(f"grid_sweep: axis {name!r} must be a non-empty 1-D array, got shape {v.shape}.")
        values.append(v)
    if batch_size is not None and (not isinstance(batch_size, (int, np.integer)) or isinstance(batch_size, bool)
                                   or batch_size < 1):
        raise ValueError(f"grid_sweep: `batch_size` must be an int >= 1 or None, got {batch_size!r}.")
    shape = tuple(int(v.shape[0]) for v in values)
    if not _trace_state_clean() or any(isinstance(v, jax.core.Tracer) for v in values):
        # Called under an outer transformation (jit, grad, vmap): one in-graph map, no host loop, no memory check.
        mesh = jnp.meshgrid(*values, indexing="ij")
        flat = {name: m.reshape(-1) for name, m in zip(names, mesh, strict=True)}
        if batch_size is None:
            out = jax.vmap(lambda p: fn(**p))(flat)
        else:
            out = jax.lax.map(lambda p: fn(**p), flat, batch_size=batch_size)
        out = jax.tree_util.tree_map(lambda leaf: leaf.reshape(shape + leaf.shape[1:]), out)
        return GridResult(axes=names, values=tuple(values), outputs=out)

    num_points = math.prod(shape)
    chunk = num_points if batch_size is None else min(int(batch_size), num_points)
    host_values = [np.asarray(v) for v in values]
    run = jax.vmap(lambda p: fn(**p))
    if jit:
        program = jit_fn(run)
        dtypes = {name: v.dtype for name, v in zip(names, host_values, strict=True)}
        run = compile_checked(
            lambda n: program.lower({name: jax.ShapeDtypeStruct((n,), dtype) for name, dtype in dtypes.items()}),
            what=f"grid_sweep: {'x'.join(map(str, shape))} = {num_points} points", num_items=num_points, chunk=chunk,
            chunk_option="`batch_size` (`qpclbf run --batch`)")

    def compute_chunk(indices):
        index = np.unravel_index(indices, shape)
        return run({name: v[i] for name, v, i in zip(names, host_values, index, strict=True)})

    out = run_in_chunks(compute_chunk, num_points, chunk, progress)
    out = jax.tree_util.tree_map(lambda leaf: leaf.reshape(shape + leaf.shape[1:]), out)
    return GridResult(axes=names, values=tuple(values), outputs=out)


def grid_points(axes: Mapping[str, np.ndarray]) -> list[dict[str, float]]:
    """The grid as a list of dicts, row-major (the order of `grid_sweep`'s flattened batch)."""
    names = list(axes)
    return [dict(zip(names, combo, strict=True)) for combo in itertools.product(*(np.asarray(axes[n]).tolist() for n in names))]
