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


def _find(data, key):
    """The first value of `key` in a nested JSON document (depth first), or None."""
    if isinstance(data, dict):
        if key in data and isinstance(data[key], (int, float)):
            return data[key]
        for value in data.values():
            found = _find(value, key)
            if found is not None:
                return found
    elif isinstance(data, list):
        for value in data:
            found = _find(value, key)
            if found is not None:
                return found
    return None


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
        fm = arclf.get("forward_mode_gradient")
        where = f"{arclf['environment']['device']}, {arclf['environment']['cpu_count']} cores"
        ck = f" (checkpoint={g['checkpoint']!r})" if g.get("checkpoint") else ""
        grads = f"reverse-mode gradient{ck} {g['ratio_to_forward']:.1f}× the forward run" + (
            f", forward-mode (jacfwd, 4 gains) {fm['ratio_to_forward']:.1f}×" if fm else "")
        per_round = arclf.get("speedup_per_round")
        rounds = (f"; ratios are medians of {len(per_round)} rounds timing both sides, speed-up "
                  f"{min(per_round):.0f}–{max(per_round):.0f}× by round") if per_round else ""
        xd = arclf.get("jax_forward_xla_defaults")
        defaults = (f"; with XLA's default compile options {xd['speedup_vs_numpy_loop']:.0f}× (the library's "
                    f"`compiler_options()` are {xd['library_options_gain']:.2f}× faster, paired)") if xd else ""
        unpinned = f", one device of a {arclf['sharded']['devices']}-device process, unpinned" if arclf.get("sharded") else ""
        out.append(f"| QP-ARCLF {arclf['grid']} surface, {arclf['t_final']:g} s at {1 / arclf['dt']:g} Hz, float64{unpinned} | "
                   f"run {f['run_s']:.2f} s (compile {f['compile_s']:.1f} s), {f['sim_steps_per_s'] / 1e6:.2f} M sim-steps/s | "
                   f"**{arclf['speedup_vs_numpy_loop']:.0f}×** the NumPy per-step loop "
                   f"({arclf['numpy_per_step_loop']['us_per_step']:.0f} µs/step{rounds}{defaults}); {grads} | {where} |")
        oc = arclf.get("one_core")
        if oc:
            oc_g = oc["reverse_mode_gradient"]
            out.append(f"| QP-ARCLF {arclf['grid']} surface, float64, **one core** (a process pinned to one core, one XLA device) | "
                       f"run {oc['run_s']:.2f} s (compile {oc['compile_s']:.1f} s), {oc['sim_steps_per_s'] / 1e6:.2f} M sim-steps/s | "
                       f"**{oc['speedup_vs_numpy_loop']:.0f}×** the NumPy per-step loop on the same core "
                       f"({oc['numpy_us_per_step']:.0f} µs/step; {min(oc['speedup_per_round']):.0f}–{max(oc['speedup_per_round']):.0f}× "
                       f"by round; with XLA's default compile options {oc['xla_defaults']['speedup_vs_numpy_loop']:.0f}×); "
                       f"reverse-mode gradient (checkpoint={oc_g['checkpoint']!r}) {oc_g['ratio_to_forward']:.1f}× its forward run "
                       f"({min(oc_g['per_round_ratios']):.1f}–{max(oc_g['per_round_ratios']):.1f} by round)"
                       + (f"; the same loop hand-written as straight-line JAX (`testing.straight_line_arclf_surface_cost`, no "
                          f"library code) is {oc['straight_line']['library_forward_speed_ratio']:.2f}× slower forward and "
                          f"{oc['straight_line']['library_reverse_speed_ratio']:.2f}× slower in reverse mode "
                          f"({oc['straight_line']['reverse_ratio_to_its_forward']:.1f}× its own forward)" if oc.get("straight_line") else "")
                       + " | "
                       f"{arclf['environment']['device']}, core {oc.get('core', '?')} |")
        sh = arclf.get("sharded")
        if sh:
            s_per_round = sh.get("speedup_per_round")
            s_rounds = f" ({min(s_per_round):.0f}–{max(s_per_round):.0f}× by round)" if s_per_round else ""
            s_xd = sh.get("xla_defaults")
            s_defaults = (f"; with XLA's default compile options {s_xd['speedup_vs_numpy_loop']:.0f}×" if s_xd else "")
            out.append(f"| QP-ARCLF {arclf['grid']} surface, float64 sharded over {sh['devices']} devices | "
                       f"run {sh['run_s']:.2f} s, {sh['sim_steps_per_s'] / 1e6:.2f} M sim-steps/s | "
                       f"**{sh['speedup_vs_numpy_loop']:.0f}×** the single-threaded NumPy per-step loop{s_rounds}{s_defaults}; "
                       f"reverse-mode gradient {sh['reverse_mode_gradient']['ratio_to_forward']:.1f}× its forward run | {where} |")
    ch3 = _load("ch3_sweep.json")
    if ch3 and not ch3.get("quick"):
        j = ch3["jax"]
        ch3_unpinned = f", one device of a {ch3['sharded']['devices']}-device process, unpinned" if ch3.get("sharded") else ""
        out.append(f"| Ch.3 QP-IRCLF foot-leg sweep, {ch3['members']} members ({ch3['grid']}), {ch3['t_final']:g} s at "
                   f"{1 / ch3['dt']:g} Hz, float64{ch3_unpinned} | run {j['run_s']:.1f} s (compile ~{j['compile_s_estimate']:.0f} s), "
                   f"{j['sim_steps_per_s'] / 1e6:.2f} M sim-steps/s | **{ch3['speedup_vs_numpy_loop']:.0f}×** the NumPy per-step loop "
                   f"({ch3['numpy_per_step_loop']['note']}) | {ch3['environment']['device']}, {ch3['environment']['cpu_count']} cores |")
        oc = ch3.get("one_core")
        if oc:
            out.append(f"| Ch.3 QP-IRCLF foot-leg sweep, same members, float64, **one core** (a process pinned to one core, one XLA "
                       f"device) | run {oc['run_s']:.1f} s, {oc['sim_steps_per_s'] / 1e6:.2f} M sim-steps/s; falls {oc['falls']} "
                       f"(same members: {oc['same_members_fell']}) | **{oc['speedup_vs_numpy_loop']:.0f}×** the NumPy per-step loop on "
                       f"the same core" + (f"; the plant alone (the foot-leg under RK4 with a PD law instead of QP-IRCLF) takes "
                                           f"{oc['plant_only_ns_per_member_step']:.0f} ns per member-step, which caps this ratio at "
                                           f"{oc['ratio_cap_from_plant_alone']:.0f}× for any controller" if "plant_only_ns_per_member_step" in oc else "")
                       + f" | {ch3['environment']['device']}, core {oc.get('core', '?')} |")
        s = ch3.get("sharded") or {}
        if s:
            out.append(f"| Ch.3 QP-IRCLF foot-leg sweep, same members, sharded over {s['devices']} devices | run {s['run_s']:.1f} s, "
                       f"{s['sim_steps_per_s'] / 1e6:.2f} M sim-steps/s; falls {s['falls']} (same members: {s['same_members_fell']}) | "
                       f"**{s['speedup_vs_numpy_loop']:.0f}×** the single-threaded NumPy loop | cpu, {ch3['environment']['cpu_count']} cores |")
    ch5 = _load("ch5_sweep.json")
    if ch5 and not ch5.get("quick"):
        for r in ch5.get("rows", []):
            out.append(f"| Ch.5 FCL QP-CLBF Case 3 sweep, {r['members']:,} members, {ch5['t_final']:g} s at {1 / ch5['dt']:g} Hz | "
                       f"run {r['run_s']:.2f} s (compile {r['compile_s']:.1f} s), {r['sim_steps_per_s'] / 1e6:.2f} M sim-steps/s | — | "
                       f"{ch5['device']} |")
    ch4 = _load("ch4_sweep.json")
    if ch4 and not ch4.get("quick"):
        for label, r in ch4.get("rows", {}).items():
            ratio = (f"**{r['ratio_vs_numpy']:.0f}×** the NumPy per-step loop of the same controller "
                     f"({r['ratio_vs_numpy_including_compile']:.0f}× incl. compile)") if "ratio_vs_numpy" in r else \
                "— (no NumPy loop of this controller)"
            if r.get("numpy_qp_fallback_samples"):
                ratio += (f"; the NumPy loop's active-set enumeration found no set at {r['numpy_qp_fallback_samples']} of its "
                          f"{r['numpy_steps_measured']} samples and applied v = 0 there (same work per step, other trajectory)")
            out.append(f"| Ch.4 sweep, {label}, {r['members']} members, {ch4['t_final']:g} s at {1 / ch4['dt']:g} Hz | "
                       f"run {r['run_s']:.2f} s (compile {r['compile_s']:.1f} s), {r['sim_steps_per_s'] / 1e6:.2f} M sim-steps/s | "
                       f"{ratio} | {ch4['device']}, {ch4['cpu_count']} cores |")
    known = {"sweep.json", "arclf_surface.json", "ch3_sweep.json", "ch4_sweep.json", "ch5_sweep.json", "qp.json", "qp_quick.json",
             "tuning.json", "montecarlo.json", "anchors.json", "cbfpy.json", "profile_step.json"}
    # tuning, montecarlo: tuning_rows.py; anchors, cbfpy: below; profile_step: benchmarks/README.md (profile_rows)
    for path in sorted(RESULTS.glob("*.json")):  # benchmarks added later: a generic row from their own fields
        if path.name in known or "quick" in path.stem:
            continue
        data = json.loads(path.read_text())
        if data.get("quick"):
            continue
        speed = _find(data, "speedup_vs_numpy_loop")
        rate = _find(data, "sim_steps_per_s")
        run = _find(data, "run_s")
        measured = ", ".join(x for x in (f"run {run:.3g} s" if run is not None else "",
                                         f"{rate / 1e6:.2f} M sim-steps/s" if rate is not None else "") if x)
        ratio = f"**{speed:.0f}×** the NumPy per-step loop" if speed is not None else "—"
        env = data.get("environment", {})
        out.append(f"| {data.get('benchmark', path.stem)} | {measured or '—'} | {ratio} | "
                   f"{env.get('device', data.get('device', '?'))} |")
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
    out += anchor_rows()
    cbf = _load("cbfpy.json")
    if cbf:
        a, t = cbf["agreement"], cbf["timing"]
        by_round = t.get("ratio_by_round") or []
        spread = f" ({min(by_round):.0f}–{max(by_round):.0f} by round)" if by_round and not isinstance(by_round[0], dict) else ""
        out.append(f"| peer library: adaptive-cruise-control safety filter vs cbfpy {cbf['versions']['cbfpy']} (same QP, qpax at tol 1e-10), "
                   f"{t['batch']} members × {t['t_final_s']:g} s at {1 / t['dt_s']:g} Hz, float64 | controls agree to "
                   f"{a['max_abs_du_closed_loops_N']:.1e} N along the closed loop (u up to {a['u_scale_N']:.0f} N; filter active at "
                   f"{a['samples_with_filter_active']} of {a['samples']} samples) | **{t['ratio_cbfpy_over_qpclbf_jax_median_paired']:.0f}×** "
                   f"cbfpy's throughput, paired median{spread}; through the exact active-set path "
                   f"{t['ratio_cbfpy_over_qpclbf_jax_active_set_median_paired']:.0f}× | {cbf['device']}, {cbf['cpu_count']} cores (shared) |")
    from tuning_rows import rows as tuning_rows  # the same folder: tuning, worst case, memory, Monte Carlo

    return out + tuning_rows()


def _ratio(r):
    return f"{r['median']:.2f}× ({r['min']:.2f}–{r['max']:.2f} by round)"


def anchor_rows():
    """The anchors of `bench_anchors.py`: hand-written JAX and Numba beside the library, same process."""
    anchors = _load("anchors.json")
    if not anchors:
        return []
    out = []
    one = anchors.get("one_core")
    if one:
        for s in one["w1"]:
            ns = s["ns_per_cell_step"]
            out.append(f"| anchors: baseline QP-CLF surface (W1), {s['cells']:,} cells × {s['t_final']:g} s, float64, **one core** | "
                       f"library {ns['library']:.0f} ns per cell-step; hand-written JAX {ns['hand_jax']:.0f}; Numba `@njit` "
                       f"{ns['numba']:.0f} | library time / hand JAX {_ratio(s['library_over_hand_jax'])}; / Numba "
                       f"{_ratio(s['library_over_numba'])} (< 1: the library is faster) | cpu, core {one['core']} |")
        w2 = one["w2"]
        ns = w2["ns_per_cell_step"]
        hand = f"; / hand JAX {_ratio(w2['library_over_hand_jax'])}" if "library_over_hand_jax" in w2 else ""
        out.append(f"| anchors: QP-ARCLF surface (W2), {w2['cells']} cells × {w2['t_final']:g} s, float64, **one core** | "
                   f"library {ns['library']:.0f} ns per cell-step; Numba `@njit` {ns['numba']:.0f} | library time / Numba "
                   f"{_ratio(w2['library_over_numba'])}{hand} | cpu, core {one['core']} |")
        cb = one.get("w1_cbfpy") or {}
        if "cbfpy_over_library" in cb:
            ns = cb["ns_per_cell_step"]
            out.append(f"| anchors: peer library, W1 with K_r = 0 vs cbfpy {cb['cbfpy_version']} (its CLF-CBF QP, qpax at tol "
                       f"{cb['qpax_solver_tol']:g}), {cb['cells']} cells × {cb['t_final']:g} s, float64, **one core** | library "
                       f"{ns['library']:.0f} ns per cell-step; cbfpy {ns['cbfpy']:,.0f}; RMSEx agree to {cb['max_abs_rmse_diff']:.1e}, "
                       f"RMSu to {cb['max_abs_rms_u_diff']:.1e} | cbfpy time / library **{cb['cbfpy_over_library']['median']:.0f}×** "
                       f"({cb['cbfpy_over_library']['min']:.0f}–{cb['cbfpy_over_library']['max']:.0f} by round; in CPU time "
                       f"{cb['cbfpy_over_library_cpu']['median']:.0f}×) | cpu, core {one['core']} |")
        costs = [s["ns_per_cell_step"]["library"] for s in one["w1"]]
        chain = " → ".join(f"{c:.0f}" for c in costs)
        # A cliff is a rise of the cost per cell-step with the batch: the largest ratio of a larger batch's cost
        # to a smaller one's (1.00× when the cost only falls). The spread (max / min) is shown beside it.
        rise = max([costs[j] / costs[i] for i in range(len(costs)) for j in range(i + 1, len(costs))] + [1.0])
        out.append(f"| anchors: W1 cost per cell-step from {one['w1'][0]['cells']:,} to {one['w1'][-1]['cells']:,} cells | "
                   f"{chain} ns | largest rise with the batch {rise:.2f}× (target ≤ 1.2×); spread max/min "
                   f"{one['w1_library_cost_growth']:.2f}× | cpu, core {one['core']} |")
    two = anchors.get("two_cores")
    if two:
        for key, label in (("w1", "W1"), ("w2", "W2")):
            s = two[key]
            out.append(f"| anchors: {label}, {s['cells']} cells × {s['t_final']:g} s, library sharded over 2 devices vs Numba `prange` "
                       f"on 2 cores | library {s['ns_per_cell_step']['library']:.0f} ns per cell-step; Numba "
                       f"{s['ns_per_cell_step']['numba']:.0f} | library time / Numba {_ratio(s['library_over_numba'])} | cpu, 2 cores |")
    return out


PROFILE_START, PROFILE_END = "<!-- PROFILE:START -->", "<!-- PROFILE:END -->"
_PROFILE_LABELS = {"w1_library": "W1 library", "w1_hand_jax": "W1 hand-written JAX", "w2_library": "W2 library",
                   "w2_hand_jax": "W2 hand-written JAX"}


def profile_rows():
    """The per-step profile of `profile_step.py` (one iteration of the time loop in the optimised HLO), as a table."""
    prof = _load("profile_step.json")
    if not prof:
        return []
    out = [f"{prof['cells']} cells, {prof['t_final']:g} s traced, one pinned core, jax {prof['jax']} "
           "(`python benchmarks/profile_step.py`; counts per iteration of the time loop):", "",
           "| loop | kernels | fusions | dots (unfused) | copies | concatenates | transposes | custom calls | traced ns per "
           "cell-step | costliest kernels (share of the traced step) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for name, c in prof["cases"].items():
        split = c["time_split"]
        if "traced_ns_per_cell_step" in split:
            traced = f"{split['traced_ns_per_cell_step']:.0f}"
            top = ", ".join(f"`{op}` {share:.0%}" for op, share in list(split["share_by_kernel"].items())[:3])
        else:
            traced, top = "—", split.get("unavailable", "—")
        out.append(f"| {_PROFILE_LABELS.get(name, name)} | {c['kernels_per_step']} | {c['fusions']} | {c['dots']} "
                   f"({c['dots_unfused']}) | {c['copies']} | {c['concatenates']} | {c['transposes']} | {c['custom_calls']} | "
                   f"{traced} | {top} |")
    return out


def _fill(path, start, end, lines, required=True):
    text = path.read_text()
    if start not in text and required:
        raise ValueError(f"{path}: no {start} ... {end} markers to fill")
    if start not in text or not lines:
        return
    a, b = text.index(start) + len(start), text.index(end)
    path.write_text(text[:a] + "\n" + "\n".join(lines) + "\n" + text[b:])


def main():
    _fill(ROOT / "README.md", START, END, rows())
    _fill(ROOT / "benchmarks" / "README.md", PROFILE_START, PROFILE_END, profile_rows(), required=False)
    print("\n".join(rows() + [""] + profile_rows()))


if __name__ == "__main__":
    main()
