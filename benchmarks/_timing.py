"""Timing shared by the benchmarks."""

import statistics
import time

import jax


def timed_side_by_side(fns, args, rounds=4, python_fns=None, bracket=None, rotate=False):
    """Compile each of `fns` on `args`, then run them in turn `rounds` times.

    Interleaving makes a ratio between them robust to the slow drifts of a shared machine: its speed
    here changes by up to 2x over minutes, so the two runs of one round see the same machine, where
    the best runs of each function may come from different phases (see `paired_ratio`).
    `python_fns` (name: zero-argument callable, e.g. a NumPy reference loop) run in the same rounds so
    that a JAX-vs-NumPy ratio is paired as well: right before and right after each compiled function
    named in `bracket` (default: the first one), a run shared between neighbours, so each bracketed
    function is timed between two Python runs seconds apart. A round's `"{py}@{name}"` is the mean of
    the two runs around `name`, and `py` the mean of all of the round's runs. `rotate=True` starts
    round i at the i-th function (cyclically), so that order effects (a run right after a large
    gradient run, or right after the Python loop) fall on every function alike.

    Returns:
        `(compile_s, best, per_round)`: compile seconds and best run seconds by name, and the list of
        each round's run seconds by name.
    """
    compiled, compile_s = {}, {}
    for name, fn in fns.items():
        start = time.perf_counter()
        compiled[name] = fn.lower(*args).compile()
        compile_s[name] = time.perf_counter() - start
    python_fns = python_fns or {}
    bracket = list(compiled)[:1] if bracket is None else list(bracket)

    def run_python(log):
        for name, fn in python_fns.items():
            start = time.perf_counter()
            fn()
            log.setdefault(name, []).append(time.perf_counter() - start)

    per_round = []
    names = list(compiled)
    for index in range(rounds):
        # Rotate the order each round, so that no function always runs first (or right after another).
        order = names[index % len(names):] + names[:index % len(names)] if rotate else names
        times, python_runs, after_python = {}, {}, False
        for name in order:
            if python_fns and name in bracket and not after_python:
                run_python(python_runs)
            start = time.perf_counter()
            jax.block_until_ready(compiled[name](*args))
            times[name] = time.perf_counter() - start
            after_python = False
            if python_fns and name in bracket:
                run_python(python_runs)
                after_python = True
                for py, runs in python_runs.items():
                    times[f"{py}@{name}"] = 0.5 * (runs[-2] + runs[-1])
        if python_fns and not bracket:
            run_python(python_runs)
        times.update({py: statistics.mean(runs) for py, runs in python_runs.items()})
        per_round.append(times)
    best = {name: min(r[name] for r in per_round) for name in per_round[0]}
    return compile_s, best, per_round


def paired_ratio(per_round, numerator, denominator):
    """Median over rounds of the ratio of two functions' run times within the same round."""
    return statistics.median(r[numerator] / r[denominator] for r in per_round)


def run_on_one_core(script, *args, timeout=3600):
    """Run `python script *args --one-core-worker OUT --worker-core N` (one XLA CPU device); return OUT's JSON or None.

    The worker must call `pin_to_core(N)` before it first uses JAX.

    Why a separate process: a JAX process started with several host devices
    (`--xla_force_host_platform_device_count`, which the sharded rows need) runs a one-device program
    about 1.6x slower when pinned, and an unpinned one spreads each step's tiny kernels over the intra-op
    thread pool (1.3-1.6x slower than pinned, measured 2026-12-15). A process that owns exactly one core
    and one device is the per-core figure to set beside a single-threaded NumPy loop, which the worker
    times in that same process, on that same core. The core is the last one this process may use.
    """
    import json
    import os
    import subprocess
    import sys
    import tempfile

    if not hasattr(os, "sched_setaffinity"):  # Linux only: elsewhere the per-core rows are left out
        print("run_on_one_core: os.sched_setaffinity is not available here; no per-core rows")
        return None
    core = max(os.sched_getaffinity(0))
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=1"}
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "one_core.json")
        subprocess.run([sys.executable, str(script), *args, "--one-core-worker", out, "--worker-core", str(core)], env=env,
                       check=True, timeout=timeout)
        with open(out) as handle:
            report = json.load(handle)
    report["core"] = core
    return report


def add_worker_arguments(parser):
    """The internal `--one-core-worker OUT --worker-core N` options that `run_on_one_core` passes to a script."""
    import argparse

    parser.add_argument("--one-core-worker", metavar="OUT", help=argparse.SUPPRESS)
    parser.add_argument("--worker-core", type=int, help=argparse.SUPPRESS)


def pin_to_core(core):
    """Pin this process to `core` before JAX's CPU client starts (its thread pool is sized then); check one device."""
    import os

    os.sched_setaffinity(0, {core})
    if len(jax.devices()) != 1:
        raise RuntimeError(f"one-core worker: expected one XLA device, got {jax.devices()} "
                           f"(XLA_FLAGS={os.environ.get('XLA_FLAGS')!r})")
