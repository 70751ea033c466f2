"""Monte Carlo benchmark: 10,000 QP-ARCLF members, 30 s at 1 kHz each, on one pinned core and sharded over every core.

Each member samples Δθ, Δb ~ U(−0.5, 0.5), x(0) ~ U(±0.1)², a rectangular push d ~ U(0, 2) N·m of 0.2 s
starting at t ~ U(5, 25) s, and a measurement-noise seed (σ = 1e-3, `GaussianNoise`: one sample per control period,
drawn at the sample from `fold_in(key, k)`, so no member carries a table). The run is `monte_carlo` itself, the
call users make (chunks of 250 members per device, each one call of one compiled vmapped program); its time
excludes compilation, which happens before `monte_carlo`'s first `progress(0, n)` report. The one-core run is a
process pinned to one core with one XLA device (the per-core figure, see benchmarks/README.md); the sharded run is
a process with one XLA device per core, unpinned (the device count is fixed when JAX starts, hence two processes).
Their summaries must agree to 1e-12 on every statistic. Issue #20's goal: <= 60 s on one core, <= 30 s sharded over
the 2 cores (180 s / 53 s when the issue was filed, with per-member noise tables and the old harness).

    python benchmarks/bench_montecarlo.py [--quick] [--out benchmarks/results/montecarlo.json]
"""

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

MEMBERS, T_FINAL, DT, CHUNK = 10_000, 30.0, 1e-3, 250


def worker(members, t_final, chunk, shard):
    if not shard and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {max(os.sched_getaffinity(0))})  # before JAX's CPU client sizes its thread pool
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    from qpclbf_jax.certificates import rapid_exponential_clf
    from qpclbf_jax.controllers import QPARCLF
    from qpclbf_jax.plants import InvertedPendulum
    from qpclbf_jax.sim import GaussianNoise, RectangularPush, SinusoidReference, simulate
    from qpclbf_jax.sweep import monte_carlo, plot_histograms, sample_uniform, summarise

    controller = QPARCLF(reference=SinusoidReference(0.5, 1.0), model=InvertedPendulum(),
                         clf=rapid_exponential_clf(jnp.eye(2), 2.0), robust_gain=1.2, slack_weight=100.0, u_max=3.0,
                         eta_a=1.0, eta_b=1.0, theta0=jnp.array([1.0, -1.0]))
    box = {"delta_theta": (-0.5, 0.5), "delta_b": (-0.5, 0.5), "x1": (-0.1, 0.1), "x2": (-0.1, 0.1),
           "push": (0.0, 2.0), "push_start": (min(5.0, t_final / 4), min(25.0, t_final / 2))}
    steps = int(round(t_final / DT))

    def member(key):
        s = sample_uniform(key, box)
        plant = InvertedPendulum().perturbed(s["delta_theta"], s["delta_b"])
        push = RectangularPush(s["push"], s["push_start"], 0.2)
        noise = GaussianNoise(jax.random.fold_in(key, 99), jnp.array([1e-3, 1e-3]), DT)
        m = simulate(plant, controller, jnp.stack([s["x1"], s["x2"]]), t_final=t_final, dt=DT, disturbance=push,
                     measurement_noise=noise, save_every=steps).metrics  # unroll=1 (default): the faster loop here
        return {"rmse": m.rmse[0], "rmse_rate": m.rmse_rate[0], "rms_u": m.rms_u[0], "peak_u": m.peak_u[0],
                "relaxed_fraction": m.relaxed_fraction, "diverged": m.diverged.astype(float), **s}

    # monte_carlo compiles its chunk program (after a memory check) and then reports progress(0, n) before the
    # first chunk runs: the time to that report is the compile time, the rest is the run.
    marks = {}

    def progress(done, total):
        marks.setdefault("run_start", time.perf_counter())

    start = time.perf_counter()
    result = monte_carlo(member, jax.random.PRNGKey(2026), members, chunk_size=chunk, shard=shard, progress=progress)
    outputs = jax.block_until_ready(result.outputs)
    end = time.perf_counter()
    compile_s, run_s = marks["run_start"] - start, end - marks["run_start"]
    outputs = {k: np.asarray(v) for k, v in outputs.items()}
    summary = summarise(outputs)
    out_dir = Path(os.environ.get("QPCLBF_OUT", "."))
    png = None
    if not shard:
        png = (plot_histograms(outputs, out_dir / "montecarlo_histograms.png",
                                  names=["rmse", "rms_u", "peak_u", "delta_theta", "delta_b", "push"],
                                  title=f"QP-ARCLF Monte Carlo, {t_final:g} s at 1 kHz")).name
    pinned = None if shard or not hasattr(os, "sched_getaffinity") else max(os.sched_getaffinity(0))
    return {"devices": len(jax.devices()), "pinned_core": pinned, "members": members, "chunk_size": chunk, "t_final": t_final,
            "sim_steps": members * steps, "compile_s": compile_s, "run_s": run_s,
            "sim_steps_per_s": members * steps / run_s, "summary": summary, "histograms": png}


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "montecarlo.json"))
    parser.add_argument("--worker", choices=["single", "sharded"], default=None)
    args = parser.parse_args()
    members, t_final, chunk = (200, 2.0, 50) if args.quick else (MEMBERS, T_FINAL, CHUNK)
    if args.worker:
        print(json.dumps(worker(members, t_final, chunk, shard=args.worker == "sharded")))
        return
    root = Path(__file__).resolve().parent.parent
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    runs = {}
    cores = os.cpu_count() or 1
    for mode, count in (("single", 1), ("sharded", cores)):
        env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={count}", "QPCLBF_OUT": str(out.parent),
               "PYTHONPATH": str(root) + os.pathsep + os.environ.get("PYTHONPATH", "")}
        cmd = [sys.executable, __file__, "--worker", mode] + (["--quick"] if args.quick else [])
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
        if proc.returncode:
            sys.exit(proc.stderr[-3000:])
        runs[mode] = json.loads(proc.stdout.strip().splitlines()[-1])
        r = runs[mode]
        print(f"{mode} ({r['devices']} device(s)): {r['run_s']:.1f} s, {r['sim_steps_per_s']:,.0f} sim-steps/s "
              f"(compile {r['compile_s']:.1f} s)")
    s1, s4 = runs["single"]["summary"], runs["sharded"]["summary"]
    diff = max(abs(s1[k][q] - s4[k][q]) for k in s1 for q in s1[k])
    speedup = runs["single"]["run_s"] / runs["sharded"]["run_s"]
    report = {
        "benchmark": f"QP-ARCLF Monte Carlo: {members:,} members x {t_final:g} s at 1 kHz, monte_carlo in chunks of {chunk}",
        "sampled": ("Δθ, Δb ~ U(-0.5, 0.5); x(0) ~ U(±0.1)^2; push ~ U(0, 2) N·m for 0.2 s at t ~ U(5, 25) s; "
                    "measurement-noise seed (σ = 1e-3)"),
        "one_core": {k: v for k, v in runs["single"].items() if k != "summary"},
        "sharded": {k: v for k, v in runs["sharded"].items() if k != "summary"},
        "summary": s1,
        "sharded_vs_single_max_abs_summary_diff": diff,
        "speedup_sharded": speedup,
        "scaling_efficiency_per_core": speedup / cores,
        "goal_s": {"one_core": 60.0, "sharded": 30.0},
        "at_issue_filing_s": {"one_device": 180.0, "sharded_4_devices": 53.0},
        "environment": {"python": platform.python_version(), "cpu_count": cores, "date": time.strftime("%Y-%m-%d"),
                        "quick": args.quick},
    }
    out.write_text(json.dumps(report, indent=1))
    print(f"summary agreement (max abs diff): {diff:.2e}; speedup {speedup:.2f}x on {cores} devices "
          f"(efficiency {speedup / cores:.2f} per core)")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
