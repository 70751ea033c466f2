"""Sweep benchmark: the baseline QP-CLF 11×11 Δθ×Δb surface, 30 s at 1 kHz, as one vmapped call.

Side by side in one run: the JAX surface (float64 and float32; compile and run timed apart) and
the independent NumPy per-step loop of the same scenario (`qpclbf_jax.testing.numpy_baseline_loop`),
timed on a subset of cells and steps and extrapolated to the full surface (stated in the JSON).

    python benchmarks/bench_sweep.py [--quick] [--out benchmarks/results/sweep.json]
"""

import argparse
import json
import os
import platform
import time
from pathlib import Path

# Expose every CPU core as a JAX device so the sharded run can use them (set before importing jax).
os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count()}")

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from qpclbf_jax.certificates import rapid_exponential_clf  # noqa: E402
from qpclbf_jax.controllers import QPCLF  # noqa: E402
from qpclbf_jax.plants import InvertedPendulum  # noqa: E402
from qpclbf_jax.sim import SinusoidReference, simulate  # noqa: E402
from qpclbf_jax.testing import numpy_baseline_loop  # noqa: E402

ROBUST_GAIN = 1.2
UNROLL = 4  # simulate(unroll=4): inner-scan unrolling, identical results, fewer loop iterations


def make_surface(dtype, t_final, dt, n):
    grid = jnp.linspace(-0.5, 0.5, n, dtype=dtype)
    dth, db = [a.reshape(-1) for a in jnp.meshgrid(grid, grid, indexing="ij")]
    controller = QPCLF(reference=SinusoidReference(0.5, 1.0), model=InvertedPendulum(),
                       clf=rapid_exponential_clf(jnp.eye(2), 2.0), robust_gain=ROBUST_GAIN, slack_weight=100.0, u_max=3.0)
    cast = lambda tree: jax.tree_util.tree_map(lambda a: a.astype(dtype) if eqx.is_inexact_array(a) else a, tree)
    controller, plant0 = cast(controller), cast(InvertedPendulum())
    x0 = jnp.zeros(2, dtype)

    @jax.jit
    def surface(dth, db):
        def cell(a, b):
            m = simulate(plant0.perturbed(a, b), controller, x0, t_final=t_final, dt=dt, save_every=int(round(t_final / dt)), unroll=UNROLL).metrics
            return m.rmse[0], m.rms_u[0]

        return jax.vmap(cell)(dth, db)

    return surface, (dth, db)


def time_jax(dtype, t_final, dt, n, repeats, shard=False):
    surface, args = make_surface(dtype, t_final, dt, n)
    if shard:
        # The batch axis split over all local devices (here: one per CPU core); padded to a multiple.
        from jax.sharding import Mesh, NamedSharding, PartitionSpec

        devices = jax.devices()
        pad = (-args[0].shape[0]) % len(devices)
        args = tuple(jnp.concatenate([a, a[:pad]]) for a in args)
        sharding = NamedSharding(Mesh(np.array(devices), ("batch",)), PartitionSpec("batch"))
        args = tuple(jax.device_put(a, sharding) for a in args)
    start = time.perf_counter()
    compiled = surface.lower(*args).compile()
    compile_s = time.perf_counter() - start
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        runs.append(time.perf_counter() - start)
    steps = n * n * int(round(t_final / dt))
    return {"dtype": str(jnp.dtype(dtype)), "devices": len(jax.devices()) if shard else 1, "compile_s": compile_s,
            "run_s": min(runs), "run_s_all": runs, "sim_steps": steps, "sim_steps_per_s": steps / min(runs),
            "rmse": np.asarray(out[0])[: n * n].tolist()}


def time_numpy(t_final, dt, n, cells, t_subset):
    grid = np.linspace(-0.5, 0.5, n)
    picks = [(grid[i], grid[j]) for i, j in [(0, 0), (n // 2, n // 2), (n - 1, 0), (0, n - 1), (n - 1, n - 1)][:cells]]
    start = time.perf_counter()
    for a, b in picks:
        numpy_baseline_loop(((1 + a) * 1.0, (1 + a) * -1.0), 1 + b, robust_gain=ROBUST_GAIN, t_final=t_subset, dt=dt)
    elapsed = time.perf_counter() - start
    per_step = elapsed / (len(picks) * int(round(t_subset / dt)))
    full_steps = n * n * int(round(t_final / dt))
    return {"cells_timed": len(picks), "seconds_per_cell_timed": t_subset, "timed_s": elapsed, "us_per_step": per_step * 1e6,
            "extrapolated_full_surface_s": per_step * full_steps,
            "note": f"timed on {len(picks)} cells x {t_subset} s and extrapolated linearly to {n}x{n} cells x {t_final} s"}


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "sweep.json"))
    args = parser.parse_args()
    t_final, dt, n = (5.0, 1e-3, 5) if args.quick else (30.0, 1e-3, 11)
    numpy_ref = time_numpy(t_final, dt, n, cells=3 if args.quick else 5, t_subset=1.0 if args.quick else 3.0)
    report = {"benchmark": "baseline QP-CLF (Kr=1.2) Δθ×Δb surface", "grid": f"{n}x{n}", "t_final": t_final, "dt": dt,
              "numpy_per_step_loop": numpy_ref, "jax": {}}
    for dtype in (jnp.float64, jnp.float32):
        for shard in ((False, True) if len(jax.devices()) > 1 else (False,)):
            res = time_jax(dtype, t_final, dt, n, repeats=2 if args.quick else 3, shard=shard)
            res["speedup_vs_numpy_loop"] = numpy_ref["extrapolated_full_surface_s"] / res["run_s"]
            key = res["dtype"] + (f" sharded over {res['devices']} devices" if shard else "")
            report["jax"][key] = res
    if len(jax.devices()) > 1:
        sharded = np.asarray(report["jax"][f"float64 sharded over {len(jax.devices())} devices"]["rmse"])
        report["sharded_vs_single_max_abs_rmse_diff"] = float(np.max(np.abs(sharded - np.asarray(report["jax"]["float64"]["rmse"]))))
    report["note"] = ("the NumPy loop is single-threaded; the single-device JAX rows use one XLA CPU device, the sharded rows "
                      "split the 121 cells over one device per core")
    r64, r32 = np.asarray(report["jax"]["float64"]["rmse"]), np.asarray(report["jax"]["float32"]["rmse"])
    report["float32_vs_float64_max_rel_rmse_diff"] = float(np.max(np.abs(r32 - r64) / np.abs(r64)))
    report["environment"] = {"jax": jax.__version__, "device": str(jax.devices()[0]), "python": platform.python_version(),
                             "cpu_count": __import__("os").cpu_count(), "date": time.strftime("%Y-%m-%d")}
    for r in report["jax"].values():
        r.pop("rmse")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=1))
    for name, r in report["jax"].items():
        print(f"{name}: compile {r['compile_s']:.2f} s, run {r['run_s']:.3f} s, {r['sim_steps_per_s']:,.0f} sim-steps/s, "
              f"{r['speedup_vs_numpy_loop']:.0f}x the NumPy per-step loop ({numpy_ref['us_per_step']:.1f} us/step)")
    print(f"float32 vs float64 RMSEx: max relative difference {report['float32_vs_float64_max_rel_rmse_diff']:.2e}")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
