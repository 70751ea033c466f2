"""Tuning benchmarks: worst-case search against the grid maximum of the Ch.2 surface, reverse-mode
gradient time against the forward run, and the memory of a 100 s × 1 kHz gradient with and without
`simulate(checkpoint=True)`.

    python benchmarks/bench_tuning.py [--quick] [--parts worst,ratio,ratio_one_core,memory] [--out benchmarks/results/tuning.json]

`ratio_one_core` measures the same ratios in a separate process pinned to one core with one XLA device
(`_timing.run_on_one_core`).
"""

import argparse
import functools
import json
import os
import platform
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _timing import add_worker_arguments, paired_ratio, pin_to_core, run_on_one_core, timed_side_by_side  # noqa: E402  (benchmarks/, the script's folder)

from qpclbf_jax import compiler_options  # noqa: E402
from qpclbf_jax.certificates import rapid_exponential_clf  # noqa: E402
from qpclbf_jax.controllers import QPARCLF  # noqa: E402
from qpclbf_jax.experiments import load_scenario  # noqa: E402
from qpclbf_jax.plants import InvertedPendulum  # noqa: E402
from qpclbf_jax.sim import SinusoidReference, simulate  # noqa: E402
from qpclbf_jax.sweep import grid_sweep  # noqa: E402
from qpclbf_jax.tuning import ClosedLoopCost, scenario_cell_cost, worst_case_search  # noqa: E402


def arclf():
    return QPARCLF(reference=SinusoidReference(0.5, 1.0), model=InvertedPendulum(),
                   clf=rapid_exponential_clf(jnp.eye(2), 2.0), robust_gain=1.2, slack_weight=100.0, u_max=3.0,
                   eta_a=1.0, eta_b=1.0, theta0=jnp.array([1.0, -1.0]))


def worst_case_vs_grid(t_final, n):
    """For each Ch.2 surface (E2.2 variants): the RMSEx grid maximum against projected gradient ascent."""
    scenario = load_scenario("e2.2-arclf-surface")
    out = {}
    for variant in ("QP-ARCLF (proposed)", "QP-CLF (Kr=0)"):
        cell = scenario_cell_cost(scenario, variant=variant, cost=ClosedLoopCost(rmse=1.0, diverged=0.0), t_final=t_final,
                                  save_every=int(round(t_final / 1e-3)))
        surface = lambda delta_theta, delta_b, cell=cell: cell({}, {"delta_theta": delta_theta, "delta_b": delta_b})
        axis = jnp.linspace(-0.5, 0.5, n)
        start = time.perf_counter()
        grid = np.asarray(grid_sweep(surface, {"delta_theta": axis, "delta_b": axis}).outputs)
        grid_s = time.perf_counter() - start
        i, j = np.unravel_index(np.argmax(grid), grid.shape)
        out[variant] = {"grid_max": float(grid[i, j]), "grid_argmax": [float(axis[i]), float(axis[j])],
                        "grid_simulations": int(grid.size), "grid_seconds_including_compile": grid_s,
                        "grid_surface": grid.tolist(), "searches": {}}
        for label, starts in (("centre + 2 random starts", None), ("centre + 4 corners", "corners")):
            start = time.perf_counter()
            found = worst_case_search(lambda p, s=surface: s(p["delta_theta"], p["delta_b"]),
                                      {"delta_theta": (-0.5, 0.5), "delta_b": (-0.5, 0.5)}, starts=starts, iterations=8)
            ratio = found.cost / float(grid[i, j])
            out[variant]["searches"][label] = {
                "worst_case": found.cost, "point": found.params, "simulations": found.num_evaluations,
                "seconds_including_compile": time.perf_counter() - start, "ratio_to_grid_max": ratio,
                "within_2_percent": bool(ratio >= 0.98)}
            print(f"{variant}: grid max {grid[i, j]:.5f} at {out[variant]['grid_argmax']} ({grid.size} runs); "
                  f"search from {label}: "
                  f"{found.cost:.5f} at {found.params} ({found.num_evaluations} runs, ratio {ratio:.4f})")
    return {"surface": f"RMSEx over the {n}x{n} Δθ×Δb grid, {t_final} s at 1 kHz (E2.2)",
            "search": "projected gradient ascent, 8 iterations from each start",
            "results": out}


def timed(fn, *args, repeats=2):
    start = time.perf_counter()
    compiled = fn.lower(*args).compile()
    compile_s = time.perf_counter() - start
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        runs.append(time.perf_counter() - start)
    return compile_s, min(runs), compiled


def gradient_ratio(t_final, n):
    """Reverse-mode gradient of the E2.2 surface-mean cost against the forward run (QP-ARCLF), per checkpoint mode.

    The forward run and the gradients are compiled first, then run in turn (best of 4 each), so the ratios are
    side by side in time as well as in one process.
    """
    grid = jnp.linspace(-0.5, 0.5, n)
    dth, db = [a.reshape(-1) for a in jnp.meshgrid(grid, grid, indexing="ij")]
    steps = int(round(t_final / 1e-3))

    def surface_cost(gains, checkpoint=False):
        controller = eqx.tree_at(lambda c: (c.clf.gamma, c.robust_gain, c.eta_a, c.eta_b), arclf(), tuple(gains))

        def cell(a, b):
            # unroll=1 (the default): unrolling the inner scan makes this loop's reverse mode about 2x slower on CPU.
            m = simulate(InvertedPendulum().perturbed(a, b), controller, jnp.zeros(2), t_final=t_final, dt=1e-3,
                         save_every=100, checkpoint=checkpoint).metrics
            return m.rmse[0] + 0.1 * m.rms_u[0]

        return jnp.mean(jax.vmap(cell)(dth, db))

    gains = jnp.array([2.0, 1.2, 1.0, 1.0])
    modes = {"no checkpointing": False, "checkpointed blocks of 100 steps": "block", "checkpointed steps": "step"}
    options = compiler_options()  # the library's, as its own jitted entry points use them
    forward = jax.jit(surface_cost, compiler_options=options)
    out = {}
    for key, mode in modes.items():
        # Each gradient is paired with the forward run on its own: the GB-sized tape of the uncheckpointed
        # gradient would otherwise disturb (page faults, memory pressure) the runs interleaved with it.
        fns = {"forward": forward, key: jax.jit(jax.grad(functools.partial(surface_cost, checkpoint=mode)), compiler_options=options)}
        compile_s, best, rounds = timed_side_by_side(fns, (gains,), rounds=3 if mode is False else 6)
        ratios = [r[key] / r["forward"] for r in rounds]
        out[key] = {"checkpoint": mode, "forward_run_s": best["forward"], "forward_compile_s": compile_s["forward"],
                    "gradient_run_s": best[key], "gradient_compile_s": compile_s[key],
                    "ratio_gradient_to_forward": paired_ratio(rounds, key, "forward"),
                    "ratio_of_best_runs": best[key] / best["forward"], "per_round_ratios": ratios}
        print(f"gradient/forward ({key}): best {best[key]:.3f} s / {best['forward']:.3f} s; median of the per-round ratios "
              f"{out[key]['ratio_gradient_to_forward']:.2f}x (rounds: {', '.join(f'{x:.2f}' for x in ratios)})")
    cost = f"mean over {n}x{n} Δθ×Δb cells of RMSEx + 0.1 RMSu, QP-ARCLF, {t_final} s at 1 kHz ({n * n * steps:,} steps)"
    return {"cost": cost, "wrt": "(gamma, K_r, eta_a, eta_b)", "compiler_options": options, "timing": "each gradient compiled with the forward run, then the two run in turn (6 rounds; 3 without "
                      "checkpointing); run times are the best of each, ratios the median over rounds of the ratio within a round "
                      "(the machine's speed drifts by up to 2x over minutes)",
            "results": out}


def gradient_memory(t_final):
    """Memory of the reverse-mode gradient of one long QP-ARCLF run: all steps stored against checkpointed blocks."""
    steps = int(round(t_final / 1e-3))
    out = {}
    for checkpoint, save_every in ((False, 1000), ("block", 1000), ("step", 1000)):
        def cost(gains, checkpoint=checkpoint, save_every=save_every):
            controller = eqx.tree_at(lambda c: (c.clf.gamma, c.robust_gain, c.eta_a, c.eta_b), arclf(), tuple(gains))
            m = simulate(InvertedPendulum().perturbed(0.3, -0.2), controller, jnp.zeros(2), t_final=t_final, dt=1e-3,
                         save_every=save_every, checkpoint=checkpoint).metrics
            return m.rmse[0] + 0.1 * m.rms_u[0]

        gains = jnp.array([2.0, 1.2, 1.0, 1.0])
        start = time.perf_counter()
        compiled = jax.jit(jax.grad(cost), compiler_options=compiler_options()).lower(gains).compile()
        compile_s = time.perf_counter() - start
        mem = compiled.memory_analysis()
        record = {"save_every": save_every, "compile_s": compile_s,
                  "temp_bytes": int(mem.temp_size_in_bytes), "argument_bytes": int(mem.argument_size_in_bytes),
                  "output_bytes": int(mem.output_size_in_bytes)}
        if checkpoint:  # the one that fits comfortably is also run
            start = time.perf_counter()
            grad = jax.block_until_ready(compiled(gains))
            record["gradient_run_s"] = time.perf_counter() - start
            record["gradient"] = np.asarray(grad).tolist()
            f = jax.jit(cost, compiler_options=compiler_options()).lower(gains).compile()
            start = time.perf_counter()
            jax.block_until_ready(f(gains))
            record["forward_run_s"] = time.perf_counter() - start
        key = {False: "no checkpointing (every step stored)", "block": "checkpointed (one carry per 1000-step block)",
               "step": "checkpointed steps (one carry per step)"}[checkpoint]
        out[key] = record
        timing = f", gradient {record['gradient_run_s']:.2f} s, forward {record['forward_run_s']:.2f} s" if checkpoint else ""
        print(f"{key}: temp {record['temp_bytes'] / 2**20:.1f} MiB, compile {compile_s:.1f} s{timing}")
    return {"run": f"QP-ARCLF, one run of {t_final} s at 1 kHz ({steps:,} steps), gradient wrt (gamma, K_r, eta_a, eta_b)",
            "metric": "temp_bytes: XLA's temporary buffers of the compiled gradient (the stored residuals live there)",
            "source": "jax.jit(jax.grad(cost)).lower(...).compile().memory_analysis()", "results": out}


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--parts", default="worst,ratio,ratio_one_core,memory")
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "tuning.json"))
    add_worker_arguments(parser)
    args = parser.parse_args()
    sizes = (5.0, 2) if args.quick else (30.0, 11)
    if args.one_core_worker:
        pin_to_core(args.worker_core)
        Path(args.one_core_worker).write_text(json.dumps({**gradient_ratio(*sizes), "devices": len(jax.devices()),
                                                          "affinity": sorted(os.sched_getaffinity(0))}))
        return
    parts = args.parts.split(",")
    path = Path(args.out)
    report = json.loads(path.read_text()) if path.exists() else {}
    if "worst" in parts:
        report["worst_case_vs_grid"] = worst_case_vs_grid(*((5.0, 5) if args.quick else (30.0, 11)))
    if "ratio" in parts:
        report["gradient_vs_forward"] = gradient_ratio(*sizes)
    if "ratio_one_core" in parts:
        report["gradient_vs_forward_one_core"] = run_on_one_core(Path(__file__), *(["--quick"] if args.quick else []))
    if "memory" in parts:
        report["long_horizon_gradient_memory"] = gradient_memory(10.0 if args.quick else 100.0)
    report["environment"] = {"jax": jax.__version__, "device": str(jax.devices()[0]), "python": platform.python_version(),
                             "cpu_count": os.cpu_count(), "date": time.strftime("%Y-%m-%d"), "quick": args.quick,
                             "note": "2 shared CPU cores: timings are noisy; ratios are measured side by side in one run"}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=1))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
