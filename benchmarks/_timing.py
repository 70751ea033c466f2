"""Timing shared by the benchmarks."""

import statistics
import time

import jax


def timed_side_by_side(fns, args, rounds=4, python_fns=None):
    """Compile each of `fns` on `args`, then run them in turn `rounds` times.

    Interleaving makes a ratio between them robust to the slow drifts of a shared machine: its speed
    here changes by up to 2x over minutes, so the two runs of one round see the same machine, where
    the best runs of each function may come from different phases (see `paired_ratio`).
    `python_fns` (name: zero-argument callable, e.g. a NumPy reference loop) run in the same rounds,
    after the compiled functions, so that a JAX-vs-NumPy ratio is paired as well.

    Returns:
        `(compile_s, best, per_round)`: compile seconds and best run seconds by name, and the list of
        each round's run seconds by name.
    """
    compiled, compile_s = {}, {}
    for name, fn in fns.items():
        start = time.perf_counter()
        compiled[name] = fn.lower(*args).compile()
        compile_s[name] = time.perf_counter() - start
    per_round = []
    for _ in range(rounds):
        times = {}
        for name, fn in compiled.items():
            start = time.perf_counter()
            jax.block_until_ready(fn(*args))
            times[name] = time.perf_counter() - start
        for name, fn in (python_fns or {}).items():
            start = time.perf_counter()
            fn()
            times[name] = time.perf_counter() - start
        per_round.append(times)
    best = {name: min(r[name] for r in per_round) for name in per_round[0]}
    return compile_s, best, per_round


def paired_ratio(per_round, numerator, denominator):
    """Median over rounds of the ratio of two functions' run times within the same round."""
    return statistics.median(r[numerator] / r[denominator] for r in per_round)
