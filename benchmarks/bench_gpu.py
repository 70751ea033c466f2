"""Accelerator benchmark: the Chapter 2 sweeps at large batch, float32 and float64, checked against the CPU.

Runs unchanged wherever JAX sees an accelerator (GPU/TPU): the baseline QP-CLF Δθ×Δb surface on a
fine grid (default 101×101 = 10,201 closed loops) and the QP-ARCLF surface (default 51×51), 30 s at
1 kHz, each in float32 and float64, compile and run timed apart; then the agreement with the CPU
backend on the thesis's 11×11 grid (max |ΔRMSEx| of the same float64 program on both backends, and
the float32-vs-float64 relative difference on the accelerator). Without an accelerator it still runs,
on the CPU at the reduced `--quick`-like sizes, and says so in the JSON (`"accelerator": false`).

    python benchmarks/bench_gpu.py [--quick] [--fine 101] [--arclf 51] [--t-final 30] [--out FILE.json]
"""

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from bench_sweep import make_surface  # noqa: E402

from qpclbf_jax.certificates import rapid_exponential_clf  # noqa: E402
from qpclbf_jax.controllers import QPARCLF  # noqa: E402
from qpclbf_jax.plants import InvertedPendulum  # noqa: E402
from qpclbf_jax.sim import SinusoidReference, simulate  # noqa: E402


def make_arclf_surface(dtype, t_final, dt, n):
    grid = jnp.linspace(-0.5, 0.5, n, dtype=dtype)
    dth, db = [a.reshape(-1) for a in jnp.meshgrid(grid, grid, indexing="ij")]
    controller = QPARCLF(reference=SinusoidReference(0.5, 1.0), model=InvertedPendulum(),
                         clf=rapid_exponential_clf(jnp.eye(2), 2.0), robust_gain=1.2, slack_weight=100.0, u_max=3.0,
                         eta_a=1.0, eta_b=1.0, theta0=jnp.array([1.0, -1.0]))
    cast = lambda tree: jax.tree_util.tree_map(lambda a: a.astype(dtype) if eqx.is_inexact_array(a) else a, tree)
    controller, plant0 = cast(controller), cast(InvertedPendulum())
    x0 = jnp.zeros(2, dtype)

    @jax.jit
    def surface(dth, db):
        def cell(a, b):
            m = simulate(plant0.perturbed(a, b), controller, x0, t_final=t_final, dt=dt,
                         save_every=int(round(t_final / dt))).metrics
            return m.rmse[0], m.rms_u[0]

        return jax.vmap(cell)(dth, db)

    return surface, (dth, db)


def timed(make, dtype, t_final, dt, n, device):
    surface, args = make(dtype, t_final, dt, n)
    args = jax.device_put(args, device)
    start = time.perf_counter()
    compiled = surface.lower(*args).compile()
    compile_s = time.perf_counter() - start
    runs = []
    for _ in range(2):
        start = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        runs.append(time.perf_counter() - start)
    steps = n * n * round(t_final / dt)
    return {"dtype": str(jnp.dtype(dtype)), "cells": n * n, "compile_s": compile_s, "run_s": min(runs),
            "sim_steps": steps, "sim_steps_per_s": steps / min(runs)}, np.asarray(out[0])


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true", help="5x5 / 3x3 grids, 2 s (a smoke run)")
    parser.add_argument("--fine", type=int, default=101, help="grid points per axis of the baseline surface")
    parser.add_argument("--arclf", type=int, default=51, help="grid points per axis of the QP-ARCLF surface")
    parser.add_argument("--t-final", type=float, default=30.0)
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "gpu.json"))
    args = parser.parse_args()
    device = jax.devices()[0]
    accelerator = device.platform not in ("cpu",)
    cpu = jax.devices("cpu")[0]
    dt = 1e-3
    if args.quick or not accelerator:
        # No accelerator: a CPU smoke run of the same program, so the script is exercised everywhere.
        fine, arclf_n, t_final, check_n = (5, 3, 2.0, 3) if args.quick else (11, 5, 5.0, 5)
    else:
        fine, arclf_n, t_final, check_n = args.fine, args.arclf, args.t_final, 11
    report = {"benchmark": "Ch.2 surfaces at large batch on the accelerator", "accelerator": accelerator,
              "device": str(device), "quick": args.quick, "t_final": t_final, "dt": dt, "rows": []}
    for label, make, n in (("baseline QP-CLF", make_surface, fine), ("QP-ARCLF", make_arclf_surface, arclf_n)):
        for dtype in (jnp.float32, jnp.float64):
            row, _ = timed(make, dtype, t_final, dt, n, device)
            row["controller"] = label
            report["rows"].append(row)
            print(f"{label} {n}x{n} {row['dtype']}: compile {row['compile_s']:.1f} s, run {row['run_s']:.3f} s, "
                  f"{row['sim_steps_per_s'] / 1e6:.2f} M sim-steps/s on {device}")
        # Agreement on the check grid: the same float64 program on this device and on the CPU; float32 vs float64 here.
        _, here64 = timed(make, jnp.float64, t_final, dt, check_n, device)
        _, here32 = timed(make, jnp.float32, t_final, dt, check_n, device)
        _, cpu64 = timed(make, jnp.float64, t_final, dt, check_n, cpu)
        report[f"{label} agreement on {check_n}x{check_n}"] = {
            "max_abs_rmse_diff_device_vs_cpu_float64": float(np.max(np.abs(here64 - cpu64))),
            "max_rel_rmse_diff_float32_vs_float64": float(np.max(np.abs(here32 - here64) / np.abs(here64))),
        }
        print(f"  agreement: {report[f'{label} agreement on {check_n}x{check_n}']}")
    report["environment"] = {"jax": jax.__version__, "device": str(device), "python": platform.python_version(),
                             "cpu_count": os.cpu_count(), "date": time.strftime("%Y-%m-%d")}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
