"""Anchors: the library against the strongest things a user could pick instead, on the Chapter 2 surfaces.

W1 is the E2.2 baseline QP-CLF surface (K_r = 1.2), W2 the QP-ARCLF surface, both from x = 0 at 1 kHz. Anchors:

- the hand-written JAX loop of W1 (`qpclbf_jax.testing.straight_line_clf_surface`: closed-form QP, RK4, one `lax.scan`,
  one `(cells,)` array per state component), and of W2 (`straight_line_arclf_surface_cost`);
- Numba `@njit` per-member loops of both (`benchmarks/_numba_ch2.py`), serial and with `prange` over the cells;
- the peer library: cbfpy's CLF-CBF QP (qpax) on W1 with K_r = 0 (`benchmarks/_cbfpy_ch2.py`), 121 cells over a
  shorter horizon (cbfpy is two orders of magnitude slower), beside the library's QP-CLF with K_r = 0.

Per-core rows run in a separate process pinned to one core with one XLA device (`_timing.run_on_one_core`); every
anchor is timed in the same process, in interleaved rounds with a rotating order, and each ratio is the median over
rounds of the ratio within a round. W1 is timed at 121, 1,210 and 12,100 cells to show how the cost per cell-step
scales with the batch. The two-core rows (this process, two XLA devices) set the library sharded over both devices
beside Numba's `prange` on both cores.

    python benchmarks/bench_anchors.py [--quick] [--out benchmarks/results/anchors.json]
"""

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count()}")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from _timing import add_worker_arguments, pin_to_core, run_on_one_core  # noqa: E402

GAMMA, ROBUST_GAIN, DT = 2.0, 1.2, 1e-3
CBFPY_SOLVER_TOL = 1e-8


def grid(cells_per_axis):
    g = np.linspace(-0.5, 0.5, cells_per_axis)
    dth, db = [a.reshape(-1) for a in np.meshgrid(g, g, indexing="ij")]
    return dth, db


def batch(cells):
    """`cells` (Δθ, Δb) pairs: the 11×11 grid tiled (121·k cells), so every size sees the same cells."""
    dth, db = grid(11)
    reps = -(-cells // dth.size)
    return np.tile(dth, reps)[:cells], np.tile(db, reps)[:cells]


def library_surface(adaptive, t_final, robust_gain=ROBUST_GAIN):
    """The library's vmapped surface (RMSEx, RMSu per cell): QP-CLF (W1) or, with `adaptive`, QP-ARCLF (W2)."""
    from qpclbf_jax import jit, simulate
    from qpclbf_jax.certificates import rapid_exponential_clf
    from qpclbf_jax.controllers import QPARCLF, QPCLF
    from qpclbf_jax.plants import InvertedPendulum
    from qpclbf_jax.sim import SinusoidReference

    common = dict(reference=SinusoidReference(0.5, 1.0), model=InvertedPendulum(), clf=rapid_exponential_clf(jnp.eye(2), GAMMA),
                  robust_gain=robust_gain, slack_weight=100.0, u_max=3.0)
    ctrl = (QPARCLF(**common, eta_a=1.0, eta_b=1.0, theta0=jnp.array([1.0, -1.0])) if adaptive else QPCLF(**common))
    steps = int(round(t_final / DT))

    def cell(a, b):
        m = simulate(InvertedPendulum().perturbed(a, b), ctrl, jnp.zeros(2), t_final=t_final, dt=DT, save_every=steps).metrics
        return m.rmse[0], m.rms_u[0]

    return jit(jax.vmap(cell))


def hand_w1(t_final):
    from qpclbf_jax import jit
    from qpclbf_jax.testing import straight_line_clf_surface

    return jit(lambda a, b: straight_line_clf_surface(1.0 + a, 1.0 + b, t_final=t_final, dt=DT, gamma=GAMMA, robust_gain=ROBUST_GAIN))


def numba_w1(parallel):
    import _numba_ch2 as nb

    fn = nb.baseline_surface_parallel if parallel else nb.baseline_surface_serial
    consts = nb.clf_constants(GAMMA)

    def run(a, b, t_final):
        return fn(1.0 + a, 1.0 + b, t_final, DT, GAMMA, ROBUST_GAIN, *consts, 100.0, 3.0, 1.0, 1.0, -1.0, 0.5, 1.0)

    return run


def numba_w2(parallel, pairing):
    import _numba_ch2 as nb

    fn = nb.arclf_surface_parallel if parallel else nb.arclf_surface_serial
    consts = nb.clf_constants(GAMMA)

    def run(a, b, t_final):
        return fn(1.0 + a, 1.0 + b, t_final, DT, GAMMA, ROBUST_GAIN, *consts, 100.0, 3.0, 1.0, 1.0, 1.0, 1.0, -1.0, 5, 0.1,
                  0.5, 1.0, nb.PAIRING_CODES[pairing])

    return run


def arclf_pairing():
    """The library QP-ARCLF's default pairing of difference targets ("backward" where it has no such option)."""
    from qpclbf_jax.controllers import QPARCLF

    return getattr(QPARCLF, "pairing", "backward")


def interleaved(fns, rounds):
    """Run each zero-argument callable once per round, rotating the order; return per-round seconds by name.

    Each round holds wall seconds under the name and the process's CPU seconds under `name@cpu`. On a loaded
    machine a pinned process is descheduled at random, which wall time counts and CPU time does not: there the
    CPU-time ratio stays within a few % where the wall-time ratio of the same rounds spans 0.4-4x.
    """
    names = list(fns)
    per_round = []
    for i in range(rounds):
        order = names[i % len(names):] + names[: i % len(names)]
        times = {}
        for name in order:
            start, start_cpu = time.perf_counter(), time.process_time()
            out = fns[name]()
            jax.block_until_ready(out)
            times[name] = time.perf_counter() - start
            times[f"{name}@cpu"] = time.process_time() - start_cpu
        per_round.append(times)
    return per_round


def summarise_ratio(per_round, num, den):
    ratios = [r[num] / r[den] for r in per_round]
    return {"median": statistics.median(ratios), "min": min(ratios), "max": max(ratios)}


def agreement(a, b):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))))


def _devices_multiple(cells, shard):
    # A sharded batch must split evenly over the devices: round the cell count up (the tiled grid repeats).
    n = len(jax.devices()) if shard else 1
    return -(-cells // n) * n


def w1_section(cells, t_final, rounds, parallel_numba=False, shard=False):
    cells = _devices_multiple(cells, shard)
    dth, db = batch(cells)
    lib, hand = library_surface(False, t_final), hand_w1(t_final)
    args = (jnp.asarray(dth), jnp.asarray(db))
    if shard:
        from jax.sharding import Mesh, NamedSharding, PartitionSpec

        sharding = NamedSharding(Mesh(np.array(jax.devices()), ("batch",)), PartitionSpec("batch"))
        args = tuple(jax.device_put(a, sharding) for a in args)
    compiled = {}
    for name, fn in (("library", lib), ("hand_jax", hand)):
        start = time.perf_counter()
        compiled[name] = (fn.lower(*args).compile(), time.perf_counter() - start)
    nb = numba_w1(parallel_numba)
    nb(dth[:2], db[:2], 0.01)  # compile
    outs = {"library": compiled["library"][0](*args), "hand_jax": compiled["hand_jax"][0](*args), "numba": nb(dth, db, t_final)}
    fns = {"library": lambda: compiled["library"][0](*args), "hand_jax": lambda: compiled["hand_jax"][0](*args),
           "numba": lambda: nb(dth, db, t_final)}
    per_round = interleaved(fns, rounds)
    steps = cells * int(round(t_final / DT))
    return {
        "cells": cells, "t_final": t_final, "rounds": per_round,
        "ns_per_cell_step": {k: 1e9 * statistics.median(r[k] for r in per_round) / steps for k in fns},
        "library_over_hand_jax": summarise_ratio(per_round, "library", "hand_jax"),
        "library_over_numba": summarise_ratio(per_round, "library", "numba"),
        # The same rounds in CPU seconds (core-seconds where a side runs on several cores; see `interleaved`).
        "library_over_hand_jax_cpu": summarise_ratio(per_round, "library@cpu", "hand_jax@cpu"),
        "library_over_numba_cpu": summarise_ratio(per_round, "library@cpu", "numba@cpu"),
        "numba_parallel": parallel_numba, "library_sharded": shard,
        "compile_s": {k: v[1] for k, v in compiled.items()},
        "max_abs_rmse_diff": {"hand_jax": agreement(outs["library"][0], outs["hand_jax"][0]),
                              "numba": agreement(outs["library"][0], outs["numba"][0])},
    }


def w2_section(t_final, rounds, parallel_numba=False, shard=False):
    from qpclbf_jax import jit
    from qpclbf_jax.testing import straight_line_arclf_surface_cost

    cells = _devices_multiple(121, shard)
    dth, db = batch(cells)
    lib = library_surface(True, t_final)
    args = (jnp.asarray(dth), jnp.asarray(db))
    if shard:
        from jax.sharding import Mesh, NamedSharding, PartitionSpec

        sharding = NamedSharding(Mesh(np.array(jax.devices()), ("batch",)), PartitionSpec("batch"))
        args = tuple(jax.device_put(a, sharding) for a in args)
    start = time.perf_counter()
    lib_c = lib.lower(*args).compile()
    compile_s = time.perf_counter() - start
    pairing = arclf_pairing()
    nb = numba_w2(parallel_numba, pairing)
    nb(dth[:2], db[:2], 0.01)
    fns = {"library": lambda: lib_c(*args), "numba": lambda: nb(dth, db, t_final)}
    section = {}
    if not shard:
        # The hand-written straight-line JAX of the same loop (its cost, not the per-cell metrics).
        gains = jnp.array([GAMMA, ROBUST_GAIN, 1.0, 1.0])
        hand = jit(lambda g, a, b: straight_line_arclf_surface_cost(g, 1.0 + a, 1.0 + b, t_final=t_final, dt=DT))
        hand_c = hand.lower(gains, *args).compile()
        fns["hand_jax"] = lambda: hand_c(gains, *args)
    outs = {"library": lib_c(*args), "numba": nb(dth, db, t_final)}
    per_round = interleaved(fns, rounds)
    steps = cells * int(round(t_final / DT))
    section.update({
        "cells": cells, "t_final": t_final, "rounds": per_round, "pairing": pairing,
        "ns_per_cell_step": {k: 1e9 * statistics.median(r[k] for r in per_round) / steps for k in fns},
        "library_over_numba": summarise_ratio(per_round, "library", "numba"),
        "compile_s": compile_s, "numba_parallel": parallel_numba, "library_sharded": shard,
        "max_abs_rmse_diff": {"numba": agreement(outs["library"][0], outs["numba"][0])},
    })
    if "hand_jax" in fns:
        section["library_over_hand_jax"] = summarise_ratio(per_round, "library", "hand_jax")
    return section


def cbfpy_section(t_final, rounds):
    """W1 with K_r = 0 against cbfpy (`_cbfpy_ch2`): the library's QP-CLF and cbfpy's CLF-CBF QP in the same loop.

    121 cells over a shorter horizon than the other W1 rows (cbfpy's interior-point QP is two orders of magnitude
    slower per step); both sides run the same cells and horizon, so the ratio and the agreement are direct.
    """
    try:
        from _cbfpy_ch2 import cbfpy_clf_surface
    except ImportError as error:  # cbfpy is a benchmark extra; without it the row is left out, and the JSON says why
        return {"skipped": f"cbfpy not importable: {error}"}
    import cbfpy

    dth, db = batch(121)
    args = (jnp.asarray(dth), jnp.asarray(db))
    lib = library_surface(False, t_final, robust_gain=0.0)
    peer = cbfpy_clf_surface(t_final, DT, GAMMA, slack_weight=100.0, u_max=3.0, solver_tol=CBFPY_SOLVER_TOL)
    compiled, compile_s = {}, {}
    for name, fn, fn_args in (("library", lib, args), ("cbfpy", peer, (1.0 + args[0], 1.0 + args[1]))):
        start = time.perf_counter()
        compiled[name] = (fn.lower(*fn_args).compile(), fn_args)
        compile_s[name] = time.perf_counter() - start
    fns = {name: (lambda c=c, a=a: c(*a)) for name, (c, a) in compiled.items()}
    outs = {name: fn() for name, fn in fns.items()}
    per_round = interleaved(fns, rounds)
    steps = dth.size * int(round(t_final / DT))
    return {
        "cells": int(dth.size), "t_final": t_final, "robust_gain": 0.0, "rounds": per_round,
        "cbfpy_version": getattr(cbfpy, "__version__", "0.1.0"), "qpax_solver_tol": CBFPY_SOLVER_TOL,
        "ns_per_cell_step": {k: 1e9 * statistics.median(r[k] for r in per_round) / steps for k in fns},
        "cbfpy_over_library": summarise_ratio(per_round, "cbfpy", "library"),
        "cbfpy_over_library_cpu": summarise_ratio(per_round, "cbfpy@cpu", "library@cpu"),
        "compile_s": compile_s,
        "max_abs_rmse_diff": agreement(outs["library"][0], outs["cbfpy"][0]),
        "max_abs_rms_u_diff": agreement(outs["library"][1], outs["cbfpy"][1]),
        "qp": ("library: QPCLF (2.40), closed form; cbfpy: CLFCBFConfig, relax_qp=False, qpax interior point, the same "
               "objective through H = b0^2, F = -b0 u_s, clf_relaxation_penalty = l, plus a never-binding speed barrier "
               "(cbfpy requires one); see benchmarks/_cbfpy_ch2.py"),
    }


def sizes(quick):
    # (cells, horizon): the 12,100-cell run is shorter so that every size costs seconds, not minutes.
    return [(121, 0.5), (1210, 0.2)] if quick else [(121, 30.0), (1210, 5.0), (12100, 1.0)]


def one_core_worker(quick, out, core):
    pin_to_core(core)
    rounds = 3 if quick else 5
    report = {"w1": [w1_section(c, t, rounds) for c, t in sizes(quick)],
              "w2": w2_section(0.5 if quick else 30.0, rounds),
              "w1_cbfpy": cbfpy_section(0.2 if quick else 5.0, rounds)}
    per_step = [s["ns_per_cell_step"]["library"] for s in report["w1"]]
    report["w1_library_cost_growth"] = max(per_step) / min(per_step)
    Path(out).write_text(json.dumps(report, indent=1))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default="benchmarks/results/anchors.json")
    add_worker_arguments(parser)
    args = parser.parse_args()
    if args.one_core_worker:
        return one_core_worker(args.quick, args.one_core_worker, args.worker_core)
    one_core = run_on_one_core(Path(__file__), *(["--quick"] if args.quick else []))
    rounds = 3 if args.quick else 5
    two_core = None
    if len(jax.devices()) > 1:
        cells, t = sizes(args.quick)[0]
        two_core = {"w1": w1_section(cells, t, rounds, parallel_numba=True, shard=True),
                    "w2": w2_section(0.5 if args.quick else 30.0, rounds, parallel_numba=True, shard=True)}
    import numba

    report = {"benchmark": "anchors", "quick": args.quick, "one_core": one_core, "two_cores": two_core,
              "environment": {"machine": platform.machine(), "cpus": os.cpu_count(), "jax": jax.__version__,
                              "numba": numba.__version__, "devices": len(jax.devices())}}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=1))
    if one_core:
        for s in one_core["w1"]:
            print(f"W1 {s['cells']:>6} cells x {s['t_final']:g} s, one core: library {s['ns_per_cell_step']['library']:.1f} ns/cell-step, "
                  f"{s['library_over_hand_jax']['median']:.2f}x the hand JAX loop ({s['library_over_hand_jax_cpu']['median']:.2f}x "
                  f"in CPU time), {s['library_over_numba']['median']:.2f}x Numba")
        w2 = one_core["w2"]
        print(f"W2 121 cells x {w2['t_final']:g} s, one core: {w2['library_over_numba']['median']:.2f}x Numba")
        cb = one_core.get("w1_cbfpy") or {}
        if "cbfpy_over_library" in cb:
            print(f"W1 K_r = 0, {cb['cells']} cells x {cb['t_final']:g} s, one core: cbfpy takes {cb['cbfpy_over_library']['median']:.0f}x "
                  f"the library's time ({cb['cbfpy_over_library_cpu']['median']:.0f}x in CPU time); RMSE agree to {cb['max_abs_rmse_diff']:.1e}")
    if two_core:
        print(f"two cores: W1 library sharded {two_core['w1']['library_over_numba']['median']:.2f}x Numba prange; "
              f"W2 {two_core['w2']['library_over_numba']['median']:.2f}x")


if __name__ == "__main__":
    main()
