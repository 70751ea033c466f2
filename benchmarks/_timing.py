"""Timing shared by the benchmarks."""

import time

import jax


def timed_side_by_side(fns, args, rounds=4):
    """Compile each of `fns` on `args`, then run them in turn `rounds` times; best run of each.

    Interleaving makes a ratio between them robust to the slow drifts of a shared machine.
    """
    compiled, compile_s = {}, {}
    for name, fn in fns.items():
        start = time.perf_counter()
        compiled[name] = fn.lower(*args).compile()
        compile_s[name] = time.perf_counter() - start
    best = {name: float("inf") for name in fns}
    for _ in range(rounds):
        for name, fn in compiled.items():
            start = time.perf_counter()
            jax.block_until_ready(fn(*args))
            best[name] = min(best[name], time.perf_counter() - start)
    return compile_s, best
