"""A batch of independent closed-loop runs split over every local device (and, with `jax.distributed`, every host).

Single host: `XLA_FLAGS=--xla_force_host_platform_device_count=N` (set before JAX starts) makes one
CPU device per core; on a GPU/TPU machine every accelerator is a device. `sharded_map` places the
batch axis on a one-dimensional `Mesh` over `jax.devices()` and runs the same function on each
shard with `jax.shard_map`: every member computes exactly what it computes unsharded.

Several hosts (`jax.distributed`): start one process per host with the same script; after
`jax.distributed.initialize(...)`, `jax.devices()` lists the devices of *all* hosts, so the same
`sharded_map` call spans them (each process feeds and receives the shards of its own devices,
`jax.experimental.multihost_utils.process_allgather` collects the results). A launch example::

    # host 0 (coordinator, 10.0.0.1) and host 1, each with 8 local devices:
    #   python mc.py --coordinator 10.0.0.1:1234 --num-processes 2 --process-id 0
    #   python mc.py --coordinator 10.0.0.1:1234 --num-processes 2 --process-id 1
    import jax
    jax.distributed.initialize(coordinator_address=args.coordinator, num_processes=args.num_processes,
                               process_id=args.process_id)          # before any other JAX call
    from qpclbf_jax.sweep import monte_carlo
    result = monte_carlo(member, jax.random.PRNGKey(0), 100_000, chunk_size=256, shard=True)
    # result.outputs are global arrays; gather to every host before reading them as NumPy:
    from jax.experimental import multihost_utils
    outputs = multihost_utils.process_allgather(result.outputs, tiled=True)

On SLURM or Cloud TPU, `jax.distributed.initialize()` without arguments reads the cluster's
environment. Member keys come from `jax.random.split(key, num_members)` before sharding, so the
members, and every summary statistic, do not depend on the number of devices or hosts.
"""

import functools
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from jaxtyping import PyTree

from .._compile import _trace_state_clean, jit
from ._chunks import compile_checked, run_in_chunks


def batch_mesh(devices: Sequence | None = None, axis_name: str = "batch") -> Mesh:
    """A one-dimensional `Mesh` over `devices` (default: every device of every process)."""
    devices = jax.devices() if devices is None else list(devices)
    if not devices:
        raise ValueError("batch_mesh: `devices` must not be empty.")
    return Mesh(np.asarray(devices), (axis_name,))


def _pad(tree, multiple):
    size = jax.tree_util.tree_leaves(tree)[0].shape[0]
    pad = (-size) % multiple
    if pad == 0:
        return tree, size
    # Pad with copies of the first member; the padded results are dropped.
    return jax.tree_util.tree_map(lambda a: jnp.concatenate([a, jnp.repeat(a[:1], pad, axis=0)]), tree), size


def chunked_map(fn, inputs, chunk_size):
    """`fn` over the leading axis: `lax.map` over chunks of `chunk_size` vmapped members, or one `vmap`."""
    return jax.lax.map(fn, inputs, batch_size=chunk_size) if chunk_size else jax.vmap(fn)(inputs)


@functools.lru_cache(maxsize=64)
def _sharded_runner(fn, mesh, chunk_size):
    # Cached per (function, mesh, chunk size): a second call with the same member function reuses
    # the compiled program instead of tracing a fresh wrapper.
    spec = PartitionSpec(mesh.axis_names[0])
    # check_vma=False: the closed loop's scan carries start from constants (zeros) and become
    # per-shard values, which the varying-axes check would otherwise reject; members never communicate.
    return jit(jax.shard_map(lambda shard: chunked_map(fn, shard, chunk_size), mesh=mesh, in_specs=spec,
                             out_specs=spec, check_vma=False))


@functools.lru_cache(maxsize=64)
def single_device_runner(fn, chunk_size):
    """The jitted `chunked_map` of `fn` (cached, so repeated calls do not recompile)."""
    return jit(lambda inputs: chunked_map(fn, inputs, chunk_size))


def _leading_size(inputs, where):
    sizes = {leaf.shape[0] if leaf.ndim else None for leaf in jax.tree_util.tree_leaves(inputs)}
    if len(sizes) != 1 or None in sizes:
        raise ValueError(f"{where}: every leaf of `inputs` needs the same leading axis, got lengths {sizes}.")
    return sizes.pop()


def _copies_sharing_memory(devices) -> int:
    # CPU devices of one process share its host's memory; accelerators have their own.
    local = [d for d in devices if d.process_index == jax.process_index()]
    return len(local) if local and local[0].platform == "cpu" else 1


def chunked_run(fn: Callable[[PyTree], PyTree], inputs: PyTree, *, chunk_size: int | None = None,
                mesh: Mesh | None = None, progress: Callable[[int, int], None] | None = None,
                what: str = "batch") -> PyTree:
    """`fn` over the leading axis of `inputs`: vmapped chunks, each one call of one compiled program (optionally sharded).

    The memory of one chunk program plus every chunk's outputs is checked before anything runs
    (`_chunks.check_memory`); `progress(done, total)` is called after each chunk (see `_chunks`).

    Args:
        fn: Function of one member's inputs to a PyTree of arrays.
        inputs: PyTree of arrays with a common leading batch axis.
        chunk_size: Members vmapped together per device and call; default: all at once.
        mesh: Shard every chunk over this one-dimensional mesh (`chunk_size` members per device); default: unsharded.
        progress: Optional `progress(done, total)` callable.
        what: Names the work in the memory error.
    """
    size = _leading_size(inputs, what)
    inputs = jax.tree_util.tree_map(jnp.asarray, inputs)
    num_devices = 1 if mesh is None else mesh.size
    if not _trace_state_clean():
        # Under an outer transformation (jit, grad, vmap): one in-graph program, no host loop, no memory check.
        if mesh is None:
            return chunked_map(fn, inputs, chunk_size)
        padded, _ = _pad(inputs, mesh.size)
        out = _sharded_runner(fn, mesh, chunk_size)(padded)
        return jax.tree_util.tree_map(lambda a: a[:size], out)
    if chunk_size is None:
        chunk = -(-size // num_devices) * num_devices
    else:
        chunk = min(int(chunk_size), -(-size // num_devices)) * num_devices
    if mesh is None:
        sharding = None
        program = jit(jax.vmap(fn))
        copies = 1
    else:
        sharding = NamedSharding(mesh, PartitionSpec(mesh.axis_names[0]))
        program = _sharded_runner(fn, mesh, None)
        copies = _copies_sharing_memory(mesh.devices.ravel())
    option = "`chunk_size`" + (f" (per device, {num_devices} devices)" if mesh is not None else "")
    compiled = compile_checked(
        lambda n: program.lower(jax.tree_util.tree_map(
            lambda a: jax.ShapeDtypeStruct((n,) + a.shape[1:], a.dtype, sharding=sharding), inputs)),
        what=f"{what}: {size} members", num_items=size, chunk=chunk, chunk_option=option, copies=copies,
        calls_per_chunk=num_devices)

    def compute_chunk(indices):
        part = jax.tree_util.tree_map(lambda a: a[indices], inputs)
        if sharding is not None:
            part = jax.device_put(part, sharding)
        return compiled(part)

    return run_in_chunks(compute_chunk, size, chunk, progress)


def sharded_map(fn: Callable[[PyTree], PyTree], inputs: PyTree, *, mesh: Mesh | None = None,
                chunk_size: int | None = None, progress: Callable[[int, int], None] | None = None) -> PyTree:
    """Map `fn` over the leading axis of `inputs`, split over the devices of `mesh`, in chunks on each device.

    Args:
        fn: Function of one member's inputs (a PyTree without the batch axis) to a PyTree of arrays.
        inputs: PyTree of arrays with a common leading batch axis.
        mesh: A one-dimensional mesh (default `batch_mesh()`: all devices).
        chunk_size: Members vmapped together on a device per call; default: all of its shard.
        progress: Optional `progress(chunks_done, num_chunks)`, called on the host after each chunk.

    Returns:
        `fn`'s outputs with the leading batch axis (length of `inputs`), sharded over the mesh.

    Raises:
        ValueError: For inputs without a common leading axis, a mesh that is not one-dimensional, or a
            run that would not fit in memory (naming the `chunk_size` to use).
    """
    mesh = batch_mesh() if mesh is None else mesh
    if len(mesh.axis_names) != 1:
        raise ValueError(f"sharded_map: `mesh` must be one-dimensional, got axes {mesh.axis_names}.")
    _leading_size(inputs, "sharded_map")
    return chunked_run(fn, inputs, chunk_size=chunk_size, mesh=mesh, progress=progress, what="sharded_map")
