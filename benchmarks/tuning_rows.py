"""README benchmark rows for tuning, worst-case search, gradient memory and Monte Carlo (read from the JSON results)."""

import json
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def _load(path):
    return json.loads(path.read_text()) if path.exists() else None


def rows():
    out = []
    for path in sorted((RESULTS / "tuning").glob("*_tuning.json")):
        d = _load(path)
        c = d["comparison"]
        verdict = "beats" if c["tuned_beats_grid"] else "does **not** beat"
        out.append(f"| gradient tuning `{d['scenario']}`, {d['variant']}, {' × '.join(c['tuned_gains'])} | "
                   f"J = {c['tuned_cost']:.4g} tuned vs {c['grid_best_cost']:.4g} best grid point, "
                   f"{c['closed_loop_runs']['tuning']} runs each | {verdict} the grid "
                   f"({100 * c['relative_improvement_over_grid']:+.1f} %) | {d['environment']['device']} |")
    tuning = _load(RESULTS / "tuning.json")
    if tuning and "worst_case_vs_grid" in tuning:
        w = tuning["worst_case_vs_grid"]
        for variant, r in w["results"].items():
            searches = r.get("searches") or {"3 starts": {"simulations": r["worst_case_simulations"],
                                                           "ratio_to_grid_max": r["ratio_to_grid_max"]}}
            found = "; ".join(f"{label}: {s['ratio_to_grid_max']:.3f}× in {s['simulations']} runs"
                              for label, s in searches.items())
            out.append(f"| worst-case search, {variant}, {w['surface']} | grid max {r['grid_max']:.4g} "
                       f"({r['grid_simulations']} runs) | {found} | {tuning['environment']['device']} |")
    if tuning and "long_horizon_gradient_memory" in tuning:
        m = tuning["long_horizon_gradient_memory"]
        res = list(m["results"].items())
        plain, checkpointed = res[0][1], res[1:]
        mem = "; ".join(f"{r['temp_bytes'] / 2**20:.1f} MiB {label}" for label, r in checkpointed)
        times = "; ".join(f"{label.split(' (')[0]}: gradient {r['gradient_run_s']:.1f} s = "
                          f"{r['gradient_run_s'] / r['forward_run_s']:.1f}× the forward run" for label, r in checkpointed)
        out.append(f"| reverse-mode gradient memory, {m['run']} | temporaries {plain['temp_bytes'] / 2**20:.1f} MiB "
                   f"without checkpointing; {mem} | {times} | {tuning['environment']['device']} |")
    if tuning and "gradient_vs_forward" in tuning:
        g = tuning["gradient_vs_forward"]
        ratios = ", ".join(f"{k}: {v['ratio_gradient_to_forward']:.1f}×" for k, v in g["results"].items())
        device = tuning["environment"]["device"]
        out.append(f"| reverse-mode gradient vs forward, {g['cost']} | {ratios} | target ≤ 5× | {device} |")
    if tuning and tuning.get("gradient_vs_forward_one_core"):
        g = tuning["gradient_vs_forward_one_core"]
        ratios = ", ".join(f"{k}: {v['ratio_gradient_to_forward']:.1f}× ({min(v['per_round_ratios']):.1f}–"
                           f"{max(v['per_round_ratios']):.1f})" for k, v in g["results"].items())
        out.append(f"| the same, **one core** (a process pinned to one core, one XLA device) | {ratios} | target ≤ 5× | "
                   f"{tuning['environment']['device']}, core {g.get('core', '?')} |")
    mc = _load(RESULTS / "montecarlo.json")
    if mc:
        s, p = mc["one_core"], mc["sharded"]
        goal = mc["goal_s"]
        before = mc["at_issue_filing_s"]
        out.append(f"| {mc['benchmark']} | **one core**: run {s['run_s']:.0f} s, {s['sim_steps_per_s'] / 1e6:.2f} M sim-steps/s; "
                   f"{p['devices']} devices (one per core): {p['run_s']:.0f} s, {p['sim_steps_per_s'] / 1e6:.2f} M sim-steps/s | "
                   f"goal ≤ {goal['one_core']:.0f} s on one core, ≤ {goal['sharded']:.0f} s on {p['devices']} cores "
                   f"(when the goal was set: {before['one_device']:.0f} s on one device, {before['sharded_4_devices']:.0f} s "
                   f"on 4); sharded {mc['speedup_sharded']:.2f}× the one-core run; summaries equal to "
                   f"{mc['sharded_vs_single_max_abs_summary_diff']:.0e} | cpu, {mc['environment']['cpu_count']} cores |")
    return out
