"""Per-fusion profile of one closed-loop step on the Chapter 2 surfaces (a report tool, not a timed benchmark).

For the vmapped W1 (E2.2 baseline QP-CLF, K_r = 1.2) and W2 (QP-ARCLF) cells of `bench_anchors.py`, library and
hand-written JAX (`qpclbf_jax.testing`) side by side, this compiles the surface, finds the `while` loop over time
steps in the optimised HLO (`jax.jit(...).lower(...).compile().as_text()`; the loop with the largest known trip
count), and counts what one iteration executes: the thunks (kernels XLA's CPU runtime runs one after the other),
fusions by kind, dots (also inside fusions), copies, concatenates, transposes and custom calls. Then, where
`jax.profiler` works (offline, on CPU it does), it traces one run and splits its time by kernel (the executor's
per-thunk events, by HLO instruction name), so a count can be read beside what it costs.

Runs pinned to one core with one XLA device (as the per-core rows of `bench_anchors.py`), float64.

    python benchmarks/profile_step.py [--cells 121] [--t-final 1.0] [--hlo-dir DIR] [--out benchmarks/results/profile_step.json]
"""

import argparse
import collections
import glob
import json
import os
import re
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=1"  # one device: the per-core program

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from _timing import pin_to_core  # noqa: E402
from bench_anchors import DT, GAMMA, ROBUST_GAIN, batch, hand_w1, library_surface  # noqa: E402

# Instructions that run no kernel of their own (XLA's CPU runtime emits no thunk for them, or a trivial one).
_FREE = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "after-all", "opt-barrier", "partition-id",
         "replica-id"}
# Instructions that hold other computations executed as their own thunks (recursed into, not counted as kernels).
_CONTAINERS = {"while", "conditional", "call"}

_HEADER = re.compile(r"^(?:ENTRY\s+)?%?([\w.\-]+)\s*\(.*\{\s*$")
_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*(.*?)\s([a-z][\w\-]*)\((.*)$")


def parse_hlo(text):
    """{computation name: [(instruction name, opcode, rest of the line)]} of an optimised HLO module's text."""
    computations, current = {}, None
    for line in text.splitlines():
        if current is None:
            match = _HEADER.match(line)
            if match:
                current = match.group(1)
                computations[current] = []
        elif line.startswith("}"):
            current = None
        else:
            match = _INSTR.match(line)
            if match:
                computations[current].append((match.group(1), match.group(3), match.group(4)))
    return computations


def _called(rest, key):
    match = re.search(rf"\b{key}=%?([\w.\-]+)", rest)
    return match.group(1) if match else None


def _branches(rest):
    match = re.search(r"branch_computations=\{([^}]*)\}", rest)
    return [b.strip().lstrip("%") for b in match.group(1).split(",")] if match else []


def hot_loop(computations):
    """(body computation, trip count or None) of the time loop: the `while` with the largest known trip count."""
    loops = []
    for instrs in computations.values():
        for _, opcode, rest in instrs:
            if opcode == "while":
                trip = re.search(r'"known_trip_count":\{"n":"(\d+)"', rest)
                loops.append((int(trip.group(1)) if trip else -1, _called(rest, "body")))
    if not loops:
        raise RuntimeError("profile_step: no while loop in the optimised HLO (was the time loop unrolled?)")
    trip, body = max(loops)
    return body, (trip if trip >= 0 else None)


def count_step(computations, body):
    """What one iteration of `body` runs: kernels by opcode, fusions by kind, and ops inside the fusions."""
    top, fused_ops, fusion_kinds, kernels = collections.Counter(), collections.Counter(), collections.Counter(), []

    def visit(name):
        for instr, opcode, rest in computations.get(name, []):
            if opcode in _FREE:
                continue
            if opcode in _CONTAINERS:
                top[opcode] += 1
                for key in ("body", "condition", "to_apply"):
                    if _called(rest, key):
                        visit(_called(rest, key))
                for branch in _branches(rest):
                    visit(branch)
                continue
            top[opcode] += 1
            kernels.append(instr)
            if opcode == "fusion":
                kind = re.search(r"kind=(\w+)", rest)
                fusion_kinds[kind.group(1) if kind else "?"] += 1
                for _, inner, _ in computations.get(_called(rest, "calls"), []):
                    if inner not in _FREE:
                        fused_ops[inner] += 1

    visit(body)
    return {
        "kernels_per_step": len(kernels),
        "fusions": top["fusion"], "fusion_kinds": dict(fusion_kinds),
        "dots": top["dot"] + fused_ops["dot"], "dots_unfused": top["dot"], "copies": top["copy"],
        "concatenates": top["concatenate"] + fused_ops["concatenate"], "transposes": top["transpose"] + fused_ops["transpose"],
        "custom_calls": top["custom-call"] + fused_ops["custom-call"],
        "top_level_opcodes": dict(top), "ops_inside_fusions": dict(fused_ops), "kernel_names": kernels,
    }


def kernel_times(compiled, args, kernel_names, cells):
    """Per-kernel time of one traced run (the executor's per-thunk events), or the reason it is not available.

    Each kernel of the loop body runs once per step; its cost is the median of its events over the run, so that the
    moments a loaded machine deschedules the process (wall-clock events) do not land on whichever kernel ran then.
    """
    try:
        jax.block_until_ready(compiled(*args))
        with tempfile.TemporaryDirectory() as tmp:
            with jax.profiler.trace(tmp):
                jax.block_until_ready(compiled(*args))
            (path,) = glob.glob(os.path.join(tmp, "**", "*.xplane.pb"), recursive=True)
            data = jax.profiler.ProfileData.from_file(path)
            per_op = collections.defaultdict(list)
            for plane in data.planes:
                for line in plane.lines:
                    for event in line.events:
                        op = dict(event.stats).get("hlo_op")
                        if op in kernel_names:
                            per_op[op].append(event.duration_ns)
    except Exception as error:  # an offline profiler that fails is reported, not fatal: the counts stand alone
        return {"unavailable": f"{type(error).__name__}: {error}"}
    if not per_op:
        return {"unavailable": "the trace holds no per-kernel events of the loop body"}
    median = {op: statistics.median(durations) for op, durations in per_op.items()}
    total = sum(median.values())
    return {
        "traced_ns_per_cell_step": total / cells,
        "share_by_kernel": {op: ns / total for op, ns in sorted(median.items(), key=lambda kv: -kv[1])},
        "events_per_kernel": {op: len(d) for op, d in per_op.items()},
        "note": "sum over the loop body's kernels of each one's median per-thunk event in one traced run; tracing "
                "adds its own cost per event, so the shares are indicative and the total is above an untraced run",
    }


def profile(name, fn, args, cells, hlo_dir):
    start = time.perf_counter()
    compiled = fn.lower(*args).compile()
    compile_s = time.perf_counter() - start
    text = compiled.as_text()
    if hlo_dir:
        Path(hlo_dir).mkdir(parents=True, exist_ok=True)
        (Path(hlo_dir) / f"{name}.hlo.txt").write_text(text)
    computations = parse_hlo(text)
    body, trip = hot_loop(computations)
    counts = count_step(computations, body)
    return {"loop_body": body, "known_trip_count": trip, "compile_s": compile_s, **counts,
            "time_split": kernel_times(compiled, args, set(counts["kernel_names"]), cells)}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cells", type=int, default=121)
    parser.add_argument("--t-final", type=float, default=1.0)
    parser.add_argument("--quick", action="store_true", help="121 cells, 0.2 s")
    parser.add_argument("--hlo-dir", help="also write each optimised HLO module here")
    parser.add_argument("--out", default="benchmarks/results/profile_step.json")
    args = parser.parse_args()
    if args.quick:
        args.cells, args.t_final = 121, 0.2
    pin_to_core(max(os.sched_getaffinity(0)))
    from qpclbf_jax import jit
    from qpclbf_jax.testing import straight_line_arclf_surface_cost

    dth, db = batch(args.cells)
    cell_args = (jnp.asarray(dth), jnp.asarray(db))
    gains = jnp.array([GAMMA, ROBUST_GAIN, 1.0, 1.0])
    t = args.t_final
    hand_w2 = jit(lambda g, a, b: straight_line_arclf_surface_cost(g, 1.0 + a, 1.0 + b, t_final=t, dt=DT))
    cases = {
        "w1_library": (library_surface(False, t), cell_args),
        "w1_hand_jax": (hand_w1(t), cell_args),
        "w2_library": (library_surface(True, t), cell_args),
        "w2_hand_jax": (hand_w2, (gains, *cell_args)),
    }
    report = {"benchmark": "profile_step", "cells": args.cells, "t_final": t, "dt": DT, "quick": args.quick,
              "jax": jax.__version__, "core": max(os.sched_getaffinity(0)),
              "what": "per iteration of the time loop of the optimised HLO: kernels (thunks), fusions, dots, copies, "
                      "concatenates, transposes, custom calls; and a per-kernel time split of one traced run",
              "cases": {}}
    for name, (fn, fn_args) in cases.items():
        report["cases"][name] = profile(name, fn, fn_args, args.cells, args.hlo_dir)
        c = report["cases"][name]
        split = c["time_split"]
        timing = (f"{split['traced_ns_per_cell_step']:.0f} ns/cell-step traced" if "traced_ns_per_cell_step" in split
                  else split["unavailable"])
        print(f"{name:12s} per step: {c['kernels_per_step']:3d} kernels, {c['fusions']:3d} fusions {c['fusion_kinds']}, "
              f"{c['dots']} dots ({c['dots_unfused']} unfused), {c['copies']} copies, {c['concatenates']} concatenates, "
              f"{c['transposes']} transposes, {c['custom_calls']} custom calls; {timing}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
