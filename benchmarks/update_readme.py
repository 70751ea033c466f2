"""Regenerate the README's benchmark table from `benchmarks/results/*.json` (numbers never typed by hand).

    python benchmarks/update_readme.py
"""

import json
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
START, END = "<!-- BENCHMARKS:START -->", "<!-- BENCHMARKS:END -->"


def _load(name):
    path = RESULTS / name
    return json.loads(path.read_text()) if path.exists() else None


def rows():
    out = ["| benchmark | measured | ratio | where |", "|---|---|---|---|"]
    sweep = _load("sweep.json")
    if sweep:
        ref = sweep["numpy_per_step_loop"]
        for dtype, r in sweep["jax"].items():
            out.append(f"| baseline QP-CLF {sweep['grid']} surface, {sweep['t_final']:g} s at {1 / sweep['dt']:g} Hz, {dtype} | "
                       f"run {r['run_s']:.3f} s (compile {r['compile_s']:.1f} s), {r['sim_steps_per_s'] / 1e6:.1f} M sim-steps/s | "
                       f"**{r['speedup_vs_numpy_loop']:.0f}×** the NumPy per-step loop ({ref['us_per_step']:.0f} µs/step, {ref['note']}) | "
                       f"{sweep['environment']['device']}, {sweep['environment']['cpu_count']} cores |")
    arclf = _load("arclf_surface.json")
    if arclf:
        f = arclf["jax_forward"]
        g = arclf["reverse_mode_gradient"]
        out.append(f"| QP-ARCLF {arclf['grid']} surface, {arclf['t_final']:g} s at {1 / arclf['dt']:g} Hz, float64 | "
                   f"run {f['run_s']:.2f} s (compile {f['compile_s']:.1f} s), {f['sim_steps_per_s'] / 1e6:.2f} M sim-steps/s | "
                   f"**{arclf['speedup_vs_numpy_loop']:.0f}×** the NumPy per-step loop; reverse-mode gradient {g['ratio_to_forward']:.1f}× the forward run | "
                   f"{arclf['environment']['device']} |")
    qp = _load("qp.json")
    if qp:
        for r in qp["results"]:
            ours, ours32, tight = r["ours_f64"], r.get("ours_f32", {}), r.get("qpax_tight_tol_f64", {})
            elastic, loop = r.get("elastiqp_das_f64", {}), r.get("cvxpy_osqp_loop_f64", {})
            ratio = tight.get("us_per_problem", float("nan")) / ours["us_per_problem"]
            out.append(f"| QP core {r['n']}×{r['k']}, batch {r['batch']:,} | ours {ours['us_per_problem']:.2g} µs/problem "
                       f"(float32 {ours32.get('us_per_problem', float('nan')):.2g}) | **{ratio:.0f}×** qpax at tol 1e-10 "
                       f"({tight.get('us_per_problem', float('nan')):.3g} µs); ElastiQP {elastic.get('us_per_problem', float('nan')):.3g} µs; "
                       f"cvxpy+OSQP loop {loop.get('us_per_problem', float('nan')):,.0f} µs | {qp['device']}, {qp['cpu_count']} cores |")
    from tuning_rows import rows as tuning_rows  # the same folder: tuning, worst case, memory, Monte Carlo

    return out + tuning_rows()


def main():
    readme = ROOT / "README.md"
    text = readme.read_text()
    a, b = text.index(START) + len(START), text.index(END)
    readme.write_text(text[:a] + "\n" + "\n".join(rows()) + "\n" + text[b:])
    print("\n".join(rows()))


if __name__ == "__main__":
    main()
