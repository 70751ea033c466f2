"""Batches of runs in chunks: one compiled program for every chunk, a memory check before allocating, progress per chunk.

Why a Python loop over chunks (and not `jax.lax.map` with a `jax.debug.callback` for progress):
every chunk is one call of the same compiled program (the last chunk is padded to the common size,
its padded rows dropped), so progress is reported on the host between calls and the simulation's
time loop never contains a host round trip; a callback inside `lax.map` would be ordered only by a
data dependency we would have to fake, and under `shard_map` it fires once per device. The next
chunk is dispatched before the previous one is waited on, so the device is never idle while the
host reports. Results are the same members computed by the same vmapped program, so they do not
depend on the chunk size (to round-off of XLA's fusion choices, in practice bit for bit).

The memory check compiles the chunk program ahead of time (`jit(...).lower(...).compile()`, which
the run then uses, so nothing is compiled twice), reads XLA's `memory_analysis()` (arguments,
outputs and temporaries of one chunk) and refuses with an `InsufficientMemoryError` (a
`ValueError`) that names the chunk size to use when the chunk program plus every chunk's outputs would not fit in
the memory available now.
"""

import math
import os
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import PyTree


class InsufficientMemoryError(ValueError):
    """A sweep that would not fit in the available memory (raised before allocating it)."""


def available_memory_bytes(device=None) -> int | None:
    """Bytes free for a computation on `device` now: the accelerator's free memory, or the host's `MemAvailable`.

    None when neither is known (then no memory check is made).
    """
    device = jax.local_devices()[0] if device is None else device
    if device.platform != "cpu":
        try:
            stats = device.memory_stats() or {}
            return int(stats["bytes_limit"] - stats.get("bytes_in_use", 0))
        except (KeyError, TypeError, AttributeError, RuntimeError):
            return None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def _gib(n: float) -> str:
    return f"{n / 2**30:.3g} GiB"


# XLA indexes a dimension with 32-bit integers in places (a 10^10-member batch fails a CHECK and aborts the
# process): larger runs are refused with a sentence instead.
MAX_ITEMS = 2**31 - 1
# Chunks above this many items are first compiled at `PROBE_ITEMS` items and their memory extrapolated
# linearly, so a chunk far too large is refused without compiling it at full size (which may itself abort).
PROBE_THRESHOLD, PROBE_ITEMS = 2**20, 1024


def _stats(compiled):
    try:
        stats = compiled.memory_analysis()
    except Exception:  # noqa: BLE001  (a backend without the analysis: no check)
        return None
    if stats is None:
        return None
    return int(stats.argument_size_in_bytes), int(stats.temp_size_in_bytes), int(stats.output_size_in_bytes)


def check_memory(compiled, *, what: str, num_items: int, chunk: int, num_chunks: int, chunk_option: str,
                 copies: int = 1, available: int | None = None, scale: float = 1.0) -> None:
    """Refuse a run whose chunk program plus all outputs would not fit in memory (before it runs).

    Args:
        compiled: The compiled chunk program (its `memory_analysis()` is read; no check when unavailable).
        what: Names the work in the message ("grid_sweep: 10000000000 points").
        num_items: Items of the whole run.
        chunk: Items per call (per device when sharded).
        num_chunks: Calls.
        chunk_option: How the user sets the chunk size (e.g. "`batch_size` (qpclbf run --batch)").
        copies: Programs resident at once on one memory (CPU devices of one host share its memory).
        available: Bytes available (default `available_memory_bytes()`).
        scale: `compiled` is a probe of `chunk / scale` items: its sizes are scaled by this (linear in the batch).

    Raises:
        InsufficientMemoryError: Naming the estimate, the memory available and the chunk size to use.
    """
    stats = _stats(compiled)
    available = available_memory_bytes() if available is None else available
    if stats is None or available is None:
        return
    arguments, temporaries, outputs_one = (copies * scale * x for x in stats)
    per_call = arguments + temporaries + outputs_one
    outputs = outputs_one * num_chunks
    # Several chunks are concatenated at the end: their outputs and the concatenation coexist.
    need = per_call + (2 * outputs if num_chunks > 1 else 0)
    if need <= 0.9 * available:
        return
    per_item = max(arguments + temporaries, 1) / chunk
    all_outputs = 2 * outputs
    budget = 0.5 * available - all_outputs
    if budget < per_item:
        raise InsufficientMemoryError(
            f"{what}: needs about {_gib(need)} but {_gib(available)} is available, and the outputs alone take "
            f"{_gib(all_outputs)}: reduce the number of points/members (no {chunk_option} fits).")
    suggestion = max(1, 2 ** int(math.log2(budget / per_item)))
    raise InsufficientMemoryError(
        f"{what}: needs about {_gib(need)} in chunks of {chunk}, but {_gib(available)} is available: "
        f"set {chunk_option} to {suggestion} or less.")


def compile_checked(lower: Callable[[int], object], *, what: str, num_items: int, chunk: int, chunk_option: str,
                    copies: int = 1, calls_per_chunk: int = 1):
    """Compile the chunk program (`lower(n)` lowers it for `n` items per call) after checking that the run fits.

    Raises:
        InsufficientMemoryError: For more than `MAX_ITEMS` items, or a run that would not fit in memory.
    """
    if num_items > MAX_ITEMS:
        raise InsufficientMemoryError(f"{what}: more than 2^31 - 1 = {MAX_ITEMS} points/members in one call are not "
                                      "supported (XLA's 32-bit indexing): split the run into several.")
    num_chunks = -(-num_items // chunk)
    per_device = chunk // calls_per_chunk
    if chunk > PROBE_THRESHOLD:
        probe = PROBE_ITEMS * calls_per_chunk
        check_memory(lower(probe).compile(), what=what, num_items=num_items, chunk=per_device, num_chunks=num_chunks,
                     chunk_option=chunk_option, copies=copies, scale=chunk / probe)
    compiled = lower(chunk).compile()
    check_memory(compiled, what=what, num_items=num_items, chunk=per_device, num_chunks=num_chunks,
                 chunk_option=chunk_option, copies=copies)
    return compiled


def run_in_chunks(compute_chunk: Callable[[np.ndarray], PyTree], num_items: int, chunk: int,
                  progress: Callable[[int, int], None] | None = None) -> PyTree:
    """`compute_chunk(indices)` over `range(num_items)` in chunks of `chunk` indices, concatenated.

    The last chunk is padded with repeats of its last index (one program shape for all chunks) and its
    padded rows are dropped. `progress(done, total)` is called on the host once before the first chunk
    (`done = 0`) and after each chunk has finished.
    """
    starts = range(0, num_items, chunk)
    total = len(starts)
    outputs, pending = [], None
    if progress is not None:
        progress(0, total)  # compiled, about to run
    for k, start in enumerate(starts):
        indices = np.minimum(np.arange(start, start + chunk), num_items - 1)
        out = compute_chunk(indices)  # dispatched asynchronously
        if pending is not None:
            jax.block_until_ready(pending)  # the previous chunk, while this one runs
            if progress is not None:
                progress(k, total)
        outputs.append(out)
        pending = out
    jax.block_until_ready(pending)
    if progress is not None:
        progress(total, total)
    if total == 1:
        return jax.tree_util.tree_map(lambda a: a[:num_items] if chunk != num_items else a, outputs[0])
    return jax.tree_util.tree_map(lambda *parts: jnp.concatenate(parts)[:num_items], *outputs)
