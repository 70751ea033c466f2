"""QP-ARCLF surface benchmark: the 121-point Δθ×Δb surface, 30 s at 1 kHz, as one vmapped call.

Side by side in one run: the JAX surface (compile and run timed apart), the independent NumPy
per-step loop of the same controller (`qpclbf_jax.testing.numpy_arclf_loop`, timed on a subset
of cells and seconds and extrapolated — stated in the JSON), and the reverse-mode gradient of
the surface-mean cost RMSEx + 0.1·RMSu with respect to (γ, K_r, η_a, η_b) against the forward run.

    python benchmarks/bench_arclf_surface.py [--quick] [--out benchmarks/results/arclf_surface.json]
"""

import argparse
import functools
import json
import os
import platform
import statistics
import time
from pathlib import Path

# Expose every CPU core as a JAX device so the sharded rows can use them (set before importing jax).
os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count()}")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _timing import add_worker_arguments, paired_ratio, pin_to_core, run_on_one_core, timed_side_by_side  # noqa: E402  (benchmarks/, the script's folder)

from qpclbf_jax import compiler_options  # noqa: E402
from qpclbf_jax.certificates import rapid_exponential_clf  # noqa: E402
from qpclbf_jax.controllers import QPARCLF  # noqa: E402
from qpclbf_jax.plants import InvertedPendulum  # noqa: E402
from qpclbf_jax.sim import SinusoidReference, simulate  # noqa: E402
from qpclbf_jax.testing import numpy_arclf_loop, straight_line_arclf_surface_cost  # noqa: E402

# simulate(unroll=1): unrolling the inner scan makes this closed loop slower on CPU, forward and
# (twice as much) reverse; measured 2026-12-15 (unroll 4: 37.6 ms, 1: 32.2 ms per simulated second).
UNROLL = 1
SAVE_EVERY = None  # None: 100 saved samples per run (metrics use every sample either way)
GRADIENT_CHECKPOINT = "step"  # simulate(checkpoint="step"): the fastest reverse mode on CPU (see its docstring)
ROUNDS = 8  # interleaved rounds of the 4 single-device runs (rotated: two full cycles; see _timing.timed_side_by_side)
SHARDED_ROUNDS = 6  # of the 3 sharded runs
ONE_CORE_ROUNDS = 6  # of the 3 runs of the one-core process (two full cycles)


def build(t_final, dt, n):
    grid = jnp.linspace(-0.5, 0.5, n)
    dth, db = [a.reshape(-1) for a in jnp.meshgrid(grid, grid, indexing="ij")]
    base = QPARCLF(reference=SinusoidReference(0.5, 1.0), model=InvertedPendulum(), clf=rapid_exponential_clf(jnp.eye(2), 2.0),
                   robust_gain=1.2, slack_weight=100.0, u_max=3.0, eta_a=1.0, eta_b=1.0, theta0=jnp.array([1.0, -1.0]))
    steps = int(round(t_final / dt))

    def cell_costs(gains, dth, db, checkpoint=False):
        controller = eqx.tree_at(lambda c: (c.clf.gamma, c.robust_gain, c.eta_a, c.eta_b), base, tuple(gains))

        def cell(a, b):
            m = simulate(InvertedPendulum().perturbed(a, b), controller, jnp.zeros(2), t_final=t_final, dt=dt,
                         save_every=SAVE_EVERY or (steps // 100 if steps % 100 == 0 else 1), checkpoint=checkpoint, unroll=UNROLL).metrics
            return m.rmse[0] + 0.1 * m.rms_u[0]

        return jax.vmap(cell)(dth, db)

    def surface_cost(gains, dth, db, checkpoint=False):
        return jnp.mean(cell_costs(gains, dth, db, checkpoint))

    surface_cost.cell_costs = cell_costs
    return surface_cost, (dth, db)


def sharded_surface_cost(surface_cost, n_cells):
    """The surface mean with the cells split over every local device by `jax.shard_map`.

    Each device sums its own cells and one `psum` combines them, so reverse mode accumulates the
    gains' cotangent per device and communicates once; jit's automatic partitioning of the same
    program instead all-reduces the replicated gains' cotangent inside the backward loop, every step.
    Padding cells (to a multiple of the device count) get weight 0.
    """
    from jax.sharding import Mesh, PartitionSpec

    mesh = Mesh(np.array(jax.devices()), ("batch",))

    def local(gains, dth, db, weight, checkpoint):
        return jax.lax.psum(jnp.sum(weight * surface_cost.cell_costs(gains, dth, db, checkpoint)), "batch")

    def cost(gains, dth, db, weight, checkpoint=False):
        total = jax.shard_map(functools.partial(local, checkpoint=checkpoint), mesh=mesh,
                              in_specs=(PartitionSpec(), PartitionSpec("batch"), PartitionSpec("batch"), PartitionSpec("batch")),
                              out_specs=PartitionSpec(), check_vma=False)(gains, dth, db, weight)
        return total / n_cells

    return cost


def shard_batch(*arrays):
    """Split the batch axis over all local devices (one per CPU core here), padded to a multiple."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devices = jax.devices()
    pad = (-arrays[0].shape[0]) % len(devices)
    sharding = NamedSharding(Mesh(np.array(devices), ("batch",)), PartitionSpec("batch"))
    return tuple(jax.device_put(jnp.concatenate([a, a[:pad]]), sharding) for a in arrays)


def timed(fn, *args, repeats):
    start = time.perf_counter()
    compiled = fn.lower(*args).compile()
    compile_s = time.perf_counter() - start
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        runs.append(time.perf_counter() - start)
    return compile_s, min(runs)


def sizes(quick):
    """(t_final, dt, n) of the surface, and the NumPy subset: (seconds, cells)."""
    return ((5.0, 1e-3, 5), (0.5, 2)) if quick else ((30.0, 1e-3, 11), (2.0, 3))


def numpy_reference(t_final, dt, n, subset_s, picks):
    """The NumPy per-step loop on a subset of cells, and the factor that extrapolates it to the surface."""
    grid = np.linspace(-0.5, 0.5, n)

    def numpy_subset():
        for a, b in [(grid[0], grid[0]), (grid[n // 2], grid[n // 2]), (grid[-1], grid[0])][:picks]:
            numpy_arclf_loop(((1 + a), -(1 + a)), 1 + b, theta0=(1.0, -1.0), t_final=subset_s, dt=dt)

    subset_steps = picks * round(subset_s / dt)
    return numpy_subset, subset_steps, n * n * int(round(t_final / dt)) / subset_steps


def one_core_worker(quick, out, core):
    """The per-core rows, run by `run_on_one_core` in a process pinned to one core with one XLA device.

    Forward (library options and XLA's defaults) and reverse-mode runs in rotated rounds, the NumPy loop right
    before and after each forward run, on the same core.
    """
    pin_to_core(core)
    (t_final, dt, n), (subset_s, picks) = sizes(quick)
    steps = n * n * int(round(t_final / dt))
    numpy_subset, subset_steps, extrapolate = numpy_reference(t_final, dt, n, subset_s, picks)
    numpy_subset()  # warm-up
    surface_cost, (dth, db) = build(t_final, dt, n)
    gains = jnp.array([2.0, 1.2, 1.0, 1.0])
    options = compiler_options()
    # The same surface written out by hand as straight-line JAX (qpclbf_jax.testing): does the library's generic
    # structure cost speed? Timed in the same rounds, forward and reverse (checkpointed steps, as the library's).
    def straight_line(gains, dth, db, checkpoint=False):
        return straight_line_arclf_surface_cost(gains, 1.0 + dth, 1.0 + db, t_final=t_final, dt=dt, checkpoint=checkpoint)

    fns = {"forward": jax.jit(surface_cost, compiler_options=options), "forward_xla_defaults": jax.jit(surface_cost),
           "reverse": jax.jit(jax.grad(lambda g, a, b: surface_cost(g, a, b, checkpoint=GRADIENT_CHECKPOINT)), compiler_options=options),
           "straight_line_forward": jax.jit(straight_line, compiler_options=options),
           "straight_line_reverse": jax.jit(jax.grad(lambda g, a, b: straight_line(g, a, b, checkpoint=True)), compiler_options=options)}
    compile_s, run_s, rounds = timed_side_by_side(fns, (gains, dth, db), rounds=ONE_CORE_ROUNDS,
                                                  python_fns={"numpy_subset": numpy_subset},
                                                  bracket=("forward", "forward_xla_defaults"), rotate=True)
    speedups = [r["numpy_subset@forward"] * extrapolate / r["forward"] for r in rounds]
    # Each value once (timed_side_by_side compiled its own executables; these calls compile once more).
    cost, gradient = float(fns["forward"](gains, dth, db)), fns["reverse"](gains, dth, db)
    straight_cost, straight_gradient = float(fns["straight_line_forward"](gains, dth, db)), fns["straight_line_reverse"](gains, dth, db)
    report = {
        "devices": len(jax.devices()), "affinity": sorted(os.sched_getaffinity(0)),
        "compile_s": compile_s["forward"], "run_s": run_s["forward"], "sim_steps_per_s": steps / run_s["forward"],
        "numpy_us_per_step": run_s["numpy_subset"] / subset_steps * 1e6,
        "speedup_vs_numpy_loop": statistics.median(speedups), "speedup_per_round": speedups,
        "xla_defaults": {"run_s": run_s["forward_xla_defaults"],
                         "speedup_vs_numpy_loop": statistics.median(r["numpy_subset@forward_xla_defaults"] * extrapolate
                                                                    / r["forward_xla_defaults"] for r in rounds),
                         "library_options_gain": paired_ratio(rounds, "forward_xla_defaults", "forward")},
        "cost": cost,
        "straight_line": {
            "forward_run_s": run_s["straight_line_forward"], "reverse_run_s": run_s["straight_line_reverse"],
            "library_forward_speed_ratio": paired_ratio(rounds, "straight_line_forward", "forward"),
            "library_reverse_speed_ratio": paired_ratio(rounds, "straight_line_reverse", "reverse"),
            "reverse_ratio_to_its_forward": paired_ratio(rounds, "straight_line_reverse", "straight_line_forward"),
            "abs_cost_diff": abs(straight_cost - cost),
            "max_rel_gradient_diff": float(jnp.max(jnp.abs(straight_gradient - gradient) / jnp.abs(gradient))),
            "note": "qpclbf_jax.testing.straight_line_arclf_surface_cost: the same closed loop hand-written as scalar code per cell "
                    "(no library code); *_speed_ratio > 1 means the library is faster (paired per round)"},
        "reverse_mode_gradient": {"compile_s": compile_s["reverse"], "run_s": run_s["reverse"],
                                  "ratio_to_forward": paired_ratio(rounds, "reverse", "forward"),
                                  "per_round_ratios": [r["reverse"] / r["forward"] for r in rounds],
                                  "checkpoint": GRADIENT_CHECKPOINT},
        "note": "a separate process pinned to one core (os.sched_setaffinity) with one XLA CPU device; the NumPy loop runs "
                "in the same process on the same core, right before and after each forward run",
    }
    Path(out).write_text(json.dumps(report, indent=1))


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "arclf_surface.json"))
    add_worker_arguments(parser)
    args = parser.parse_args()
    if args.one_core_worker:
        return one_core_worker(args.quick, args.one_core_worker, args.worker_core)
    # The per-core rows first, in their own pinned one-device process (see _timing.run_on_one_core).
    one_core = run_on_one_core(Path(__file__), *(["--quick"] if args.quick else []))
    (t_final, dt, n), (subset_s, picks) = sizes(args.quick)
    steps = n * n * int(round(t_final / dt))
    # NumPy per-step loop of the same controller on a subset, extrapolated; timed in every round of the JAX runs.
    numpy_subset, subset_steps, extrapolate = numpy_reference(t_final, dt, n, subset_s, picks)
    numpy_subset()  # warm-up (imports, allocator) outside the timed rounds
    surface_cost, (dth, db) = build(t_final, dt, n)
    gains = jnp.array([2.0, 1.2, 1.0, 1.0])
    # The library's compile options (qpclbf_jax.compiler_options(): on CPU, XLA's own emitter for the tiny dots
    # instead of YNNPACK fusions), as its own jitted entry points use them; XLA's defaults are timed alongside.
    options = compiler_options()
    forward = jax.jit(surface_cost, compiler_options=options)
    forward_xla_defaults = jax.jit(surface_cost)
    backward = jax.jit(jax.grad(lambda g, a, b: surface_cost(g, a, b, checkpoint=GRADIENT_CHECKPOINT)), compiler_options=options)
    # Forward-mode alternative for few parameters: 4 tangents in one vmapped pass (same gradient).
    forward_mode = jax.jit(jax.jacfwd(surface_cost), compiler_options=options)
    compile_s, run_s, rounds = timed_side_by_side({"forward": forward, "forward_xla_defaults": forward_xla_defaults,
                                                   "reverse": backward, "forward_mode": forward_mode},
                                                  (gains, dth, db), rounds=ROUNDS, python_fns={"numpy_subset": numpy_subset},
                                                  bracket=("forward", "forward_xla_defaults"), rotate=True)
    numpy_us = run_s["numpy_subset"] / subset_steps * 1e6
    numpy_full_s = numpy_us * 1e-6 * steps
    speedup_rounds = [r["numpy_subset@forward"] * extrapolate / r["forward"] for r in rounds]
    f_compile, f_run = compile_s["forward"], run_s["forward"]
    b_compile, b_run = compile_s["reverse"], run_s["reverse"]
    j_compile, j_run = compile_s["forward_mode"], run_s["forward_mode"]
    grad_agreement = float(jnp.max(jnp.abs(forward_mode(gains, dth, db) - backward(gains, dth, db))))
    if one_core:
        one_core["abs_cost_diff_vs_this_process"] = abs(one_core["cost"] - float(forward(gains, dth, db)))
    sharded = {}
    if len(jax.devices()) > 1:
        sdth, sdb, sweight = shard_batch(dth, db, jnp.ones_like(dth))
        sweight = jax.device_put(jnp.where(jnp.arange(sweight.shape[0]) < n * n, sweight, 0.0), sweight.sharding)
        sharded_cost = sharded_surface_cost(surface_cost, n * n)
        s_forward = jax.jit(sharded_cost, compiler_options=options)
        s_forward_xla_defaults = jax.jit(sharded_cost)
        s_backward = jax.jit(jax.grad(lambda g, a, b, w: sharded_cost(g, a, b, w, checkpoint=GRADIENT_CHECKPOINT)),
                             compiler_options=options)
        s_compile, s_run, s_rounds = timed_side_by_side({"forward": s_forward, "forward_xla_defaults": s_forward_xla_defaults,
                                                         "reverse": s_backward}, (gains, sdth, sdb, sweight),
                                                        rounds=SHARDED_ROUNDS, python_fns={"numpy_subset": numpy_subset},
                                                        bracket=("forward", "forward_xla_defaults"), rotate=True)
        s_speedup_rounds = [r["numpy_subset@forward"] * extrapolate / r["forward"] for r in s_rounds]
        sharded = {"devices": len(jax.devices()), "compile_s": s_compile["forward"], "run_s": s_run["forward"],
                   "sim_steps_per_s": steps / s_run["forward"], "speedup_vs_numpy_loop": statistics.median(s_speedup_rounds),
                   "speedup_per_round": s_speedup_rounds, "speedup_of_best_runs": s_run["numpy_subset"] * extrapolate / s_run["forward"],
                   "xla_defaults": {"run_s": s_run["forward_xla_defaults"],
                                    "speedup_vs_numpy_loop": statistics.median(r["numpy_subset@forward_xla_defaults"] * extrapolate / r["forward_xla_defaults"]
                                                                               for r in s_rounds),
                                    "library_options_gain": paired_ratio(s_rounds, "forward_xla_defaults", "forward")},
                   "max_abs_cost_diff_vs_single": float(abs(s_forward(gains, sdth, sdb, sweight) - forward(gains, dth, db))),
                   "max_abs_gradient_diff_vs_single": float(jnp.max(jnp.abs(s_backward(gains, sdth, sdb, sweight) - backward(gains, dth, db)))),
                   "reverse_mode_gradient": {"compile_s": s_compile["reverse"], "run_s": s_run["reverse"],
                                             "ratio_to_forward": paired_ratio(s_rounds, "reverse", "forward"),
                                             "ratio_of_best_runs": s_run["reverse"] / s_run["forward"],
                                             "per_round_ratios": [r["reverse"] / r["forward"] for r in s_rounds],
                                             "checkpoint": GRADIENT_CHECKPOINT},
                   "note": "the 121 cells split over one XLA CPU device per core by jax.shard_map (padded to a multiple, weight 0); the NumPy loop is single-threaded"}
    report = {
        "benchmark": "QP-ARCLF Δθ×Δb surface (difference targets, K_r = 1.2, θ̂(0) = θ_nom)",
        "grid": f"{n}x{n}", "t_final": t_final, "dt": dt, "sim_steps": steps, "dtype": "float64", "unroll": UNROLL,
        "compiler_options": options,
        "jax_forward": {"compile_s": f_compile, "run_s": f_run, "sim_steps_per_s": steps / f_run},
        "jax_forward_xla_defaults": {
            "run_s": run_s["forward_xla_defaults"],
            "speedup_vs_numpy_loop": statistics.median(r["numpy_subset@forward_xla_defaults"] * extrapolate / r["forward_xla_defaults"] for r in rounds),
            "library_options_gain": paired_ratio(rounds, "forward_xla_defaults", "forward"),
            "cost_diff_vs_library_options": float(abs(forward_xla_defaults(gains, dth, db) - forward(gains, dth, db))),
            "note": "the same forward run compiled with XLA's default options (jax.jit without compiler_options), in the same rounds"},
        "numpy_per_step_loop": {"us_per_step": numpy_us, "extrapolated_full_surface_s": numpy_full_s,
                                "note": f"timed on {picks} cells x {subset_s} s right before and after each forward run of every round (best shown), "
                                        "extrapolated linearly"},
        "speedup_vs_numpy_loop": statistics.median(speedup_rounds),
        "speedup_per_round": speedup_rounds,
        "speedup_of_best_runs": numpy_full_s / f_run,
        "speedup_timing": f"median over {ROUNDS} rounds of (NumPy subset time x {extrapolate:.0f}) / (JAX forward time), the NumPy time "
                          "the mean of the runs right before and right after that forward run",
        "reverse_mode_gradient": {"compile_s": b_compile, "run_s": b_run, "ratio_to_forward": paired_ratio(rounds, "reverse", "forward"),
                                  "ratio_of_best_runs": b_run / f_run, "per_round_ratios": [r["reverse"] / r["forward"] for r in rounds],
                                  "wrt": "(gamma, K_r, eta_a, eta_b) of the surface-mean RMSEx + 0.1 RMSu",
                                  "checkpoint": GRADIENT_CHECKPOINT,
                                  "timing": f"forward, reverse and forward-mode runs interleaved, {ROUNDS} rounds; run_s is the best "
                                            "run, ratio_to_forward the median over rounds of the ratio within a round"},
        "forward_mode_gradient": {"compile_s": j_compile, "run_s": j_run, "ratio_to_forward": paired_ratio(rounds, "forward_mode", "forward"),
                                  "max_abs_diff_vs_reverse": grad_agreement,
                                  "note": "jax.jacfwd: 4 tangents carried through one pass; the cheaper choice for a few gains"},
        "sharded": sharded,
        "one_core": one_core,
        "environment": {"jax": jax.__version__, "device": str(jax.devices()[0]), "python": platform.python_version(),
                        "cpu_count": os.cpu_count(), "date": time.strftime("%Y-%m-%d")},
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=1))
    print(f"forward: compile {f_compile:.1f} s, run {f_run:.3f} s, {steps / f_run:,.0f} sim-steps/s, "
          f"{report['speedup_vs_numpy_loop']:.0f}x the NumPy per-step loop ({numpy_us:.1f} us/step)")
    xd = report["jax_forward_xla_defaults"]
    print(f"forward with XLA's default options: run {xd['run_s']:.3f} s, {xd['speedup_vs_numpy_loop']:.0f}x the NumPy loop "
          f"(the library's options {options} are {xd['library_options_gain']:.2f}x faster, paired)")
    print(f"reverse-mode gradient: run {b_run:.3f} s = {report['reverse_mode_gradient']['ratio_to_forward']:.2f}x the forward run "
          f"(median of per-round ratios {[round(x, 2) for x in report['reverse_mode_gradient']['per_round_ratios']]}; compile {b_compile:.1f} s)")
    print(f"forward-mode gradient: run {j_run:.3f} s = {report['forward_mode_gradient']['ratio_to_forward']:.2f}x the forward run "
          f"(max |diff| {grad_agreement:.1e})")
    if one_core:
        print(f"one core (pinned process, one device): run {one_core['run_s']:.3f} s, {one_core['speedup_vs_numpy_loop']:.0f}x the "
              f"NumPy loop on that core (rounds {min(one_core['speedup_per_round']):.0f}-{max(one_core['speedup_per_round']):.0f}x); "
              f"reverse-mode {one_core['reverse_mode_gradient']['ratio_to_forward']:.2f}x its forward")
        sl = one_core["straight_line"]
        print(f"  hand-written straight-line JAX of the same loop: forward {sl['forward_run_s']:.3f} s, reverse {sl['reverse_run_s']:.3f} s "
              f"({sl['reverse_ratio_to_its_forward']:.2f}x); the library is {sl['library_forward_speed_ratio']:.2f}x (forward) and "
              f"{sl['library_reverse_speed_ratio']:.2f}x (reverse) as fast; cost diff {sl['abs_cost_diff']:.1e}, gradient rel diff "
              f"{sl['max_rel_gradient_diff']:.1e}")
    if sharded:
        print(f"sharded over {sharded['devices']} devices: run {sharded['run_s']:.3f} s, {sharded['speedup_vs_numpy_loop']:.0f}x the "
              f"NumPy loop; reverse-mode {sharded['reverse_mode_gradient']['ratio_to_forward']:.2f}x its forward")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
