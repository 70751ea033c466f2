"""`qpclbf reproduce`: run every registered thesis experiment and write one self-contained report.

Every scenario file shipped with the package is a registered experiment; its chapter is read from
its name (`e2.*` is Chapter 2, `chN-*` is Chapter N), so a chapter adds its section to the report
by shipping scenario files, nothing else. Each experiment gets its own sub-folder with the JSON
and PNG files of `run_scenario`; `report.md` links them and gathers, per experiment, the scenario
(with every value the thesis leaves unstated and the reason for it), the figures, our table next
to the thesis's numbers where the thesis gives any, and the claims evaluated on our numbers. A
failing experiment is reported as FAILED with its error (never skipped), and the command exits
non-zero.
"""

import concurrent.futures
import json
import multiprocessing
import re
import time
import traceback
from pathlib import Path

from ._run import Progress, _environment, run_scenario
from ._schema import available_scenarios, load_scenario

CHAPTER_TITLES = {
    2: "Chapter 2 — structured and unstructured uncertainty: QP-ARCLF and QP-ARCLBF (inverted pendulum)",
    3: "Chapter 3 — active-space control of underactuated robots: QP-IRCLF (foot-leg, overhead crane)",
    4: "Chapter 4 — passive-space control and safety: backstepping with TVRCLF / TVRZCBF (flexible joint)",
    5: "Chapter 5 — filtering-based concurrent learning and the exponential adaptive QP-CLBF",
}
_VERDICT = {True: "held", False: "**NOT held**", None: "not tested"}


def scenario_chapter(name: str) -> int:
    """The thesis chapter of a scenario, from its name (`e2.2-...` -> 2, `ch5-...` -> 5).

    Raises:
        ValueError: For a name that follows neither convention.
    """
    match = re.match(r"^(?:e(\d+)\.|ch(\d+)-)", name)
    if match is None:
        raise ValueError(f"scenario name {name!r} names no chapter: expected 'e<N>.<k>-...' or 'ch<N>-...'.")
    return int(match.group(1) or match.group(2))


def registered_experiments(chapter: int | None = None) -> list[str]:
    """Names of the shipped scenarios, by chapter then name; only `chapter`'s when given.

    Raises:
        ValueError: For a chapter with no registered experiment.
    """
    names = sorted(available_scenarios(), key=lambda n: (scenario_chapter(n), n))
    if chapter is not None:
        names = [n for n in names if scenario_chapter(n) == chapter]
        if not names:
            known = sorted({scenario_chapter(n) for n in available_scenarios()})
            raise ValueError(f"reproduce: chapter must be one of {known}, got {chapter!r}.")
    return names


def _md_escape(text) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def _experiment_section(name, scenario, output, error, seconds, folder: Path) -> list[str]:
    lines = [f"### {scenario.title}", ""]
    lines += [f"*{scenario.figure}* · scenario `{name}` (`{Path(scenario.source).name}`) · "
              f"{len(scenario.variants)} variant(s) · {seconds:.0f} s", ""]
    if scenario.description:
        lines += [scenario.description, ""]
    if error is not None:
        return lines + ["**FAILED** — the experiment raised:", "", "```", error.rstrip(), "```", ""]
    if output.get("quick"):
        lines += ["> Quick run (horizon ≤ 5 s, ≤ 3 points per sweep axis): the numbers below are a smoke test, "
                  "not the comparison with the thesis.", ""]
    for figure in output.get("figures", []):
        path = folder / figure
        if figure.endswith(".png"):
            lines += [f"![{figure}]({name}/{figure})", ""]
        elif figure.endswith(".md") and path.exists():
            # The runner's own headings become bold lines, so they do not break the report's outline.
            body = [re.sub(r"^#+\s*(.*)$", r"**\1**", line) for line in path.read_text().rstrip().splitlines()]
            lines += [f"**{figure}** (ours next to the thesis's):", "", *body, ""]
    lines += ["**Results** (from `" + f"{name}/{name}.json" + "`):", "", "```", output["table"].rstrip(), "```", ""]
    if scenario.thesis:
        lines += ["**The thesis reports:**", ""]
        for key, value in scenario.thesis.items():
            if isinstance(value, dict):  # e.g. a thesis table already shown next to ours above
                continue
            lines.append(f"- {key}: {_md_escape(value)}")
        lines.append("")
    claims = output.get("claims") or []
    if claims:
        lines += ["**Claims, on our numbers** (kind: *finding* could go either way; *construction* is a sanity check "
                  "the implementation guarantees):", "", "| claim | kind | verdict | detail |", "|---|---|---|---|"]
        lines += [f"| {_md_escape(c['claim'])} | {c.get('kind', 'finding')} | {_VERDICT[c['held']]} | {_md_escape(c['detail'])} |"
                  for c in claims]
        lines.append("")
    if getattr(scenario, "notes", None):
        lines += ["**Notes** (mechanisms behind the results, with their ablation numbers):", ""]
        lines += [f"- **{_md_escape(k)}.** {_md_escape(v)}" for k, v in scenario.notes.items()]
        lines.append("")
    if scenario.proposals:
        lines += ["<details><summary>Values the thesis leaves unstated, as chosen in the scenario "
                  f"({len(scenario.proposals)})</summary>", "", "| quantity | choice and reason |", "|---|---|"]
        lines += [f"| `{_md_escape(k)}` | {_md_escape(v)} |" for k, v in scenario.proposals.items()]
        lines += ["", "</details>", ""]
    return lines


class _Prefixed(Progress):
    """Progress messages of one experiment, tagged with its name (experiments may run in parallel)."""

    def __init__(self, name, enabled):
        super().__init__(enabled=enabled)
        self.name = name

    def __call__(self, message: str):
        """Print `message` tagged with the experiment's name."""
        super().__call__(f"{self.name}: {message}")


def _run_one(name: str, folder: str, quick: bool, x64: bool, verbose: bool):
    """Run one experiment; returns what the report needs (picklable), never raises."""
    import jax

    if x64:  # a spawned worker starts with JAX's defaults
        jax.config.update("jax_enable_x64", True)
    start = time.perf_counter()
    try:
        output = run_scenario(load_scenario(name), folder, quick=quick, progress=_Prefixed(name, verbose))
        keep = {k: output[k] for k in ("table", "claims", "figures", "quick") if k in output}
        return keep, None, time.perf_counter() - start
    except Exception:  # one failing experiment must not hide the others; it is reported, and the exit code says so
        return {}, traceback.format_exc(), time.perf_counter() - start


def reproduce(out_dir, *, chapter: int | None = None, quick: bool = False, jobs: int = 1,
              progress: Progress | None = None) -> dict:
    """Run every registered experiment (of `chapter`, or all) and write `report.md` + `report.json`.

    Args:
        out_dir: Folder for the report; each experiment writes into `out_dir/<name>/`.
        chapter: Only this thesis chapter (2, 3, 4 or 5 when shipped).
        quick: Run the reduced versions (`quick_version`).
        jobs: Experiments run at once, each in its own process (most of a quick run is XLA compiling,
            which is single-threaded, so `jobs = os.cpu_count()` is nearly that many times faster).
        progress: Progress reporter; a stderr one by default.

    Returns:
        The index written to `report.json`: per experiment its chapter, status, seconds, claim counts.

    Raises:
        ValueError: For an unknown chapter or `jobs < 1`.
    """
    import jax

    progress = progress or Progress()
    if not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"reproduce: jobs must be an int >= 1, got {jobs!r}.")
    names = registered_experiments(chapter)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    x64 = bool(jax.config.jax_enable_x64)
    results = {}
    if jobs == 1:
        for i, name in enumerate(names, 1):
            progress(f"[{i}/{len(names)}] {name}")
            results[name] = _run_one(name, str(out_dir / name), quick, x64, progress.enabled)
            if results[name][1]:
                progress(f"{name} FAILED:\n{results[name][1]}")
    else:
        # "spawn": a forked JAX process is not safe; each worker imports the package afresh.
        context = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(max_workers=min(jobs, len(names)), mp_context=context) as pool:
            futures = {pool.submit(_run_one, name, str(out_dir / name), quick, x64, progress.enabled): name for name in names}
            for done, future in enumerate(concurrent.futures.as_completed(futures), 1):
                name = futures[future]
                results[name] = future.result()
                progress(f"[{done}/{len(names)}] {name} {'FAILED' if results[name][1] else 'done'} ({results[name][2]:.0f} s)")
                if results[name][1]:
                    progress(f"{name} FAILED:\n{results[name][1]}")
    sections: dict[int, list[str]] = {}
    index = []
    for name in names:
        scenario = load_scenario(name)
        folder = out_dir / name
        output, error, seconds = results[name]
        claims = output.get("claims") or []
        index.append({"name": name, "chapter": scenario_chapter(name), "figure": scenario.figure, "title": scenario.title,
                      "status": "failed" if error else "ok", "seconds": seconds,
                      "claims_held": sum(c["held"] is True for c in claims if c.get("kind", "finding") == "finding"),
                      "claims_not_held": sum(c["held"] is False for c in claims if c.get("kind", "finding") == "finding"),
                      "claims_not_tested": sum(c["held"] is None for c in claims),
                      "construction_held": sum(c["held"] is True for c in claims if c.get("kind") == "construction"),
                      "construction_failed": sum(c["held"] is False for c in claims if c.get("kind") == "construction"),
                      "figures": [f"{name}/{f}" for f in output.get("figures", [])]})
        sections.setdefault(scenario_chapter(name), []).extend(
            _experiment_section(name, scenario, output, error, seconds, folder))
    total = time.perf_counter() - start
    env = _environment()
    lines = ["# qpclbf_jax — reproduction report", "",
             f"{'Quick' if quick else 'Full'} run of {len(index)} registered thesis experiment(s)"
             + (f" of Chapter {chapter}" if chapter else "") + f" in {total / 60:.1f} min ({jobs} at a time); "
             + ", ".join(f"{k} {v}" for k, v in env.items()) + ".", ""]
    if quick:
        lines += ["> **Quick run**: every horizon is cut to ≤ 5 s and every sweep to ≤ 3 points per axis, so the claims "
                  "below are evaluated on reduced runs. Run `qpclbf reproduce` without `--quick` for the thesis comparison.", ""]
    totals = {k: sum(row[k] for row in index) for k in ("claims_held", "claims_not_held", "claims_not_tested",
                                                        "construction_held", "construction_failed")}
    lines += [f"Findings: **{totals['claims_held']} held, {totals['claims_not_held']} NOT held**; "
              f"{totals['claims_not_tested']} claim(s) not tested (the run cannot evaluate them); sanity checks guaranteed by "
              f"construction: {totals['construction_held']} held, {totals['construction_failed']} failed.", ""]
    lines += ["| experiment | thesis | status | findings held | findings NOT held | not tested | sanity checks | time (s) |",
              "|---|---|---|---|---|---|---|---|"]
    for row in index:
        status = "ok" if row["status"] == "ok" else "**FAILED**"
        sanity = f"{row['construction_held']}/{row['construction_held'] + row['construction_failed']}"
        lines.append(f"| [{row['name']}](#{_anchor(row['title'])}) | {row['figure']} | {status} | {row['claims_held']} | "
                     f"{row['claims_not_held']} | {row['claims_not_tested']} | {sanity} | {row['seconds']:.0f} |")
    lines.append("")
    for ch in sorted(sections):
        lines += [f"## {CHAPTER_TITLES.get(ch, f'Chapter {ch}')}", "", *sections[ch]]
    (out_dir / "report.md").write_text("\n".join(lines) + "\n")
    report = {"quick": quick, "chapter": chapter, "jobs": jobs, "seconds": total, "environment": env, "totals": totals,
              "experiments": index}
    (out_dir / "report.json").write_text(json.dumps(report, indent=1))
    progress(f"wrote {out_dir / 'report.md'} ({len(index)} experiments, {total / 60:.1f} min)")
    return report


def _anchor(title: str) -> str:
    # GitHub-style heading anchor: lower case, punctuation dropped, spaces to hyphens.
    return re.sub(r"[^\w\- ]", "", title.lower()).strip().replace(" ", "-")
