"""Run a scenario end to end: simulate, write JSON + PNG, print a table, evaluate claims."""

import dataclasses
import inspect
import json
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .._compile import jit
from .._progress import Progress
from ..sim import simulate
from ..sweep import grid_sweep, plot_surfaces
from ._build import build_controller, build_disturbance, build_plant, build_reference, perturb_plant, simulate_kwargs
from ._claims import evaluate_claims
from ._registry import CONTROLLERS, RUNNERS, register_runner
from ._results import atomic_write_text, result_run, scenario_hashes

METRIC_LABELS = {
    "rmse": "RMSEx (rad)",
    "rmse_rate": "RMSE of velocity (rad/s)",
    "rms_u": "RMSu (N·m)",
    "peak_u": "peak |u| (N·m)",
    "barrier_violation": "Δv (rad/s)",
    "barrier_violation_integral": "∫ violation dt",
    "saturation_fraction": "saturation fraction",
    "relaxed_fraction": "relaxed-QP fraction",
    "rmse_theta": "RMSE of θ̂ − θ_true",
    "rmse_eps": "RMSE of ε̂_e over stored points",
}


QUICK_HORIZON = 5.0


def _is_event_time(name: str) -> bool:
    """An `[experiment]` key holding event onsets (scaled with the horizon in quick runs): `start`, `*_start`, `*_onset`."""
    return name == "start" or name.endswith("_start") or name.endswith("_onset")


def _scaled_event(start: float, duration: float | None, scale: float, horizon: float):
    """An event's onset scaled with the horizon; its duration kept unless the scaled event would overrun it."""
    start = start * scale
    if duration is None:
        return start, None
    return start, (duration if start + duration <= horizon else duration * scale)


def event_windows(scenario) -> list[tuple[float, float]]:
    """`(start, end)` of every timed event of a scenario: each `push` disturbance, each `[experiment]` onset."""
    windows = [(float(d["start"]), float(d["start"] + d["duration"])) for d in scenario.disturbances if d["type"] == "push"]
    for name, value in (scenario.experiment or {}).items():
        if _is_event_time(name):
            windows += [(float(v), float(v)) for v in np.atleast_1d(np.asarray(value, float))]
    return windows


def quick_version(scenario):
    """A reduced copy for smoke runs: horizon ≤ 5 s and at most 3 points per sweep axis.

    Quick runs test what full runs test: every timed event (a `push` disturbance's onset, an
    `[experiment]` key named `start`, `*_start` or `*_onset`) is moved by the same factor as the
    horizon, so it happens inside the shortened run; a push keeps its duration (its impulse is what
    the claims test) unless the scaled push would overrun the horizon, then its duration is scaled
    too. Claims that still cannot be evaluated (no barrier approached, a window past the horizon)
    are reported "not tested" by the claims themselves.
    """
    scenario = dataclasses.replace(scenario)
    sim = dict(scenario.simulation)
    t_final = min(sim["t_final"], QUICK_HORIZON)
    scale = t_final / sim["t_final"]
    steps = round(t_final / sim["dt"])
    save_every = sim["save_every"] if steps % sim["save_every"] == 0 else 1
    sim.update(t_final=t_final, save_every=save_every, metrics_window=[min(sim["metrics_window"][0], t_final / 2), t_final])
    scenario.simulation = sim
    disturbances = []
    for d in scenario.disturbances:
        d = dict(d)
        if d["type"] == "push":
            d["start"], d["duration"] = _scaled_event(d["start"], d["duration"], scale, t_final)
        disturbances.append(d)
    scenario.disturbances = disturbances
    if scenario.experiment:
        experiment = dict(scenario.experiment)
        for name, value in experiment.items():
            if _is_event_time(name):
                values = np.asarray(value, float) * scale
                experiment[name] = values.tolist() if np.ndim(value) else float(values)
        scenario.experiment = experiment
    if scenario.sweep is not None:
        axes = {k: (v if len(v) <= 3 else [v[0], v[len(v) // 2], v[-1]]) for k, v in scenario.sweep["axes"].items()}
        scenario.sweep = {**scenario.sweep, "axes": axes}
    return scenario


def _to_numpy(metrics: dict) -> dict:
    out = {}
    for name, value in metrics.items():
        value = np.asarray(value)
        # Single-output/single-input metrics are reported as scalars per cell.
        if value.ndim >= 1 and value.shape[-1] == 1 and name not in ("diverged", "lost", "num_samples"):
            value = value[..., 0]
        out[name] = value
    return out


def _environment():
    return {"jax": jax.__version__, "python": platform.python_version(), "device": str(jax.devices()[0]),
            "x64": bool(jax.config.jax_enable_x64), "date": time.strftime("%Y-%m-%d %H:%M:%S")}


def _run_metrics(variant, traj, plant, controller):
    """`Metrics` as a dict, plus the controller type's extra metrics (jittable)."""
    out = {f.name: getattr(traj.metrics, f.name) for f in dataclasses.fields(traj.metrics)}
    extra = CONTROLLERS[variant["type"]].extra_metrics
    if extra is not None:
        out.update(extra(traj, plant, controller))
    return out


def _split_point(point):
    plant_axes = {k: v for k, v in point.items() if "." not in k}
    controller_axes = {k.split(".", 1)[1]: v for k, v in point.items() if k.startswith("controller.")}
    disturbance_axes = {tuple(k.split(".")[1:]): v for k, v in point.items() if k.startswith("disturbance.")}
    return plant_axes, controller_axes, disturbance_axes


def _chunk_progress(progress, label):
    chunks = getattr(progress, "chunks", None)
    return chunks(label) if chunks is not None else None


@register_runner("surface")
def run_surface(scenario, out_dir: Path, progress: Progress, batch_size: int | None = None):
    """The surface runner: every variant over the sweep grid, one vmapped call per variant (or `batch_size` cells per call).

    The grid's axes may be plant uncertainty, controller gains and disturbance parameters.
    """
    plant0, model = build_plant(scenario.plant), build_plant(scenario.model)
    reference = build_reference(scenario.reference)
    kwargs = simulate_kwargs(scenario.simulation)
    x0 = jnp.asarray(scenario.simulation["x0"])
    axes = {k: jnp.asarray(v) for k, v in scenario.sweep["axes"].items()}
    num_cells = int(np.prod([len(v) for v in axes.values()]))
    steps = round(scenario.simulation["t_final"] / scenario.simulation["dt"])
    results, timings = {}, {}

    def cell_run(variant, **point):
        plant_axes, controller_axes, disturbance_axes = _split_point(point)
        plant = perturb_plant(scenario.plant, plant0, **plant_axes) if plant_axes else plant0
        # Swept gains enter the build as traced values: one compile for the whole grid.
        controller = build_controller({**variant, **controller_axes}, model, reference, scenario.simulation["dt"])
        specs = [dict(d) for d in scenario.disturbances]
        for (index, name), value in disturbance_axes.items():
            specs[int(index)][name] = value
        disturbance = build_disturbance(specs)
        return simulate(plant, controller, x0, disturbance=disturbance, **kwargs), plant, controller

    for i, variant in enumerate(scenario.variants):

        def cell(variant=variant, **point):
            traj, plant, controller = cell_run(variant, **point)
            return _run_metrics(variant, traj, plant, controller)

        calls = "one vmapped call" if batch_size is None else f"vmapped batches of {min(batch_size, num_cells)}"
        progress(f"variant {i + 1}/{len(scenario.variants)} '{variant['label']}': {num_cells} cells x {steps} steps "
                 f"in {calls} (compiling, then running)...")
        start = time.perf_counter()
        grid = grid_sweep(cell, axes, batch_size=batch_size, progress=_chunk_progress(progress, f"  '{variant['label']}'"))
        jax.block_until_ready(grid.outputs)
        elapsed = time.perf_counter() - start
        timings[variant["label"]] = {"seconds_including_compile": elapsed,
                                     "sim_steps_per_second": num_cells * steps / elapsed}
        progress(f"  done in {elapsed:.1f} s ({num_cells * steps / elapsed:,.0f} sim-steps/s incl. compile)")
        results[variant["label"]] = _to_numpy(grid.outputs)
    axis_values = {k: np.asarray(v) for k, v in axes.items()}
    names = list(axis_values)
    figures = []
    for metric in scenario.sweep["metrics"]:
        path = out_dir / f"{scenario.name}_{metric}.png"
        surfaces = [(label, res[metric]) for label, res in results.items() if metric in res]
        if len(names) == 1:  # a line: plot it as a one-row surface
            x, y, surfaces = axis_values[names[0]], np.zeros(1), [(lbl, z[:, None]) for lbl, z in surfaces]
            y_name = "-"
        else:
            x, y, y_name = axis_values[names[0]], axis_values[names[1]], names[1]
        spread = any(np.nanmax(r[metric]) / max(np.nanmin(r[metric]), 1e-12) > 50 for r in results.values() if metric in r)
        plot_surfaces(x, y, surfaces, x_label=names[0], y_label=y_name, z_label=METRIC_LABELS.get(metric, metric),
                      title=f"{scenario.title} ({scenario.figure})", path=path, log_z=metric == "rmse" and spread)
        figures.append(path.name)
    output = {"axes": {k: v.tolist() for k, v in axis_values.items()}, "results": results, "timings": timings,
              "figures": figures}
    point = (scenario.experiment or {}).get("trajectory_cell") or {}
    if point:
        # The sweep keeps no trajectories (memory): the first variant once more at one cell, saved, for the
        # theorem checks of the claims. One un-vmapped run (its own compile).
        variant = scenario.variants[0]
        where = ", ".join(f"{k} = {v:+g}" for k, v in point.items())
        progress(f"trajectory cell ({where}): '{variant['label']}' once more with its trajectory saved...")
        start = time.perf_counter()
        traj, _, _ = cell_run(variant, **{k: jnp.asarray(float(v)) for k, v in point.items()})
        jax.block_until_ready(traj)
        timings[f"{variant['label']} at the trajectory cell"] = {"seconds_including_compile": time.perf_counter() - start}
        index = tuple(int(np.argmin(np.abs(axis_values[k] - point[k]))) for k in names)
        on_grid = all(np.isclose(axis_values[k][j], point[k]) for k, j in zip(names, index, strict=True))
        output["trajectory_cell"] = {"label": variant["label"], "point": {k: float(v) for k, v in point.items()},
                                     "grid_index": list(index) if on_grid else None,
                                     "rmse": float(np.ravel(traj.metrics.rmse)[0])}
        output["trajectories"] = {variant["label"]: traj}
    return output


@register_runner("single")
def run_single(scenario, out_dir: Path, progress: Progress):
    """The single-run runner: each variant once, with trajectory plots."""
    from ._plots import plot_trajectories

    plant, model = build_plant(scenario.plant), build_plant(scenario.model)
    reference = build_reference(scenario.reference)
    disturbance = build_disturbance(scenario.disturbances)
    kwargs = simulate_kwargs(scenario.simulation)
    x0 = jnp.asarray(scenario.simulation["x0"])
    results, trajectories, timings, figures = {}, {}, {}, []
    for i, variant in enumerate(scenario.variants):
        controller = build_controller(variant, model, reference, scenario.simulation["dt"])
        progress(f"variant {i + 1}/{len(scenario.variants)} '{variant['label']}': simulating...")
        start = time.perf_counter()
        traj = simulate(plant, controller, x0, disturbance=disturbance, **kwargs)
        metrics = jit(lambda tr, c, v=variant: _run_metrics(v, tr, plant, c))(traj, controller)
        jax.block_until_ready((traj, metrics))
        timings[variant["label"]] = {"seconds_including_compile": time.perf_counter() - start}
        results[variant["label"]] = _to_numpy(metrics)
        trajectories[variant["label"]] = traj
        extra_figures = CONTROLLERS[variant["type"]].figures
        if extra_figures is not None:
            figures += extra_figures(scenario, variant["label"], traj, plant, controller, out_dir)
    path = out_dir / f"{scenario.name}_trajectories.png"
    plot_trajectories(scenario, trajectories, reference, path)
    return {"results": results, "timings": timings, "figures": [path.name] + figures, "trajectories": trajectories}


def _jsonable(value):
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, (np.floating, float)):
        v = float(value)
        return v if np.isfinite(v) else None
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def _flag_counts(res) -> str:
    """'diverged / lost' run counts of one variant's result ('-' where the runner has no such flag)."""
    count = lambda name: str(int(np.sum(np.asarray(res[name], dtype=bool)))) if name in res else "-"
    return f"{count('diverged')} / {count('lost')}"


def format_table(scenario, output) -> str:
    """A plain-text table of the results (what the CLI prints)."""
    lines = [f"{scenario.title} — {scenario.figure}".strip(" —"), ""]
    if scenario.runner == "surface":
        axes = output["axes"]
        metrics = scenario.sweep["metrics"]
        labels = [METRIC_LABELS.get(m, m) for m in metrics]
        widths = [max(26, len(lbl) + 2) for lbl in labels]
        name_w = max(28, max(len(v) for v in output["results"]) + 2)
        header = f"{'variant':<{name_w}}" + "".join(f"{lbl:>{w}}" for lbl, w in zip(labels, widths, strict=True)) + f"{'diverged / lost':>18}"
        lines += ["min / median / max over the grid (diverged runs, whose metrics are NaN, left out):", header]
        for label, res in output["results"].items():
            row = f"{label:<{name_w}}"
            for m, w in zip(metrics, widths, strict=True):
                if m not in res:
                    row += f"{'—':>{w}}"
                    continue
                v = res[m]
                row += f"{f'{np.nanmin(v):.3g} / {np.nanmedian(v):.3g} / {np.nanmax(v):.3g}':>{w}}"
            row += f"{_flag_counts(res):>18}"
            lines.append(row)
        first = metrics[0]
        names = list(axes)
        for label, res in output["results"].items():
            values = np.asarray(res[first])
            if len(names) == 1:
                lines += ["", f"{METRIC_LABELS.get(first, first)} of '{label}' along {names[0]}:",
                          "  " + "".join(f"{a:>8.3g}" for a in axes[names[0]]), "  " + "".join(f"{v:>8.3f}" for v in values)]
                continue
            lines += ["", f"{METRIC_LABELS.get(first, first)} of '{label}' (rows {names[0]}, columns {names[1]}):",
                      f"  {'':>7}" + "".join(f"{b:>7.3g}" for b in axes[names[1]])]
            for i, a in enumerate(axes[names[0]]):
                lines.append(f"  {a:>+7.3g}" + "".join(f"{values[i, j]:>7.3f}" for j in range(len(axes[names[1]]))))
    else:
        names = ["rmse", "rmse_rate", "rms_u", "peak_u", "barrier_violation", "relaxed_fraction"]
        name_w = max(28, max(len(v) for v in output["results"]) + 2)
        lines.append(f"{'variant':<{name_w}}" + "".join(f"{METRIC_LABELS.get(m, m):>26}" for m in names)
                     + f"{'diverged / lost':>18}")
        for label, res in output["results"].items():
            lines.append(f"{label:<{name_w}}" + "".join(f"{float(np.ravel(res[m])[0]):>26.4g}" for m in names)
                         + f"{_flag_counts(res):>18}")
    if output.get("claims"):
        lines += ["", "claims (evaluated on our numbers):"]
        if output.get("quick"):
            lines.append("  (quick run: reduced horizon and grid, so these are NOT the thesis comparison)")
        verdict = {True: "held", False: "NOT held", None: "not tested"}
        for c in output["claims"]:
            tag = " (sanity check)" if c.get("kind") == "construction" else ""
            lines.append(f"  [{verdict[c['held']]}]{tag} {c['claim']} — {c['detail']}")
    return "\n".join(lines)


def run_scenario(scenario, out_dir, *, quick: bool = False, progress: Progress | None = None, force: bool = False,
                 batch_size: int | None = None, command: str | None = None) -> dict:
    """Run `scenario`, write `<name>.json` and PNGs into `out_dir`, and return the output dict.

    The folder is checked before any compute; files are staged and moved into place when the run has
    finished, and `out_dir/manifest.json` records the run (see `qpclbf_jax.experiments._results`).

    Args:
        scenario: A `Scenario` (see `load_scenario`).
        out_dir: Folder for the results (created).
        quick: Run `quick_version(scenario)` instead (≤ 5 s horizon, ≤ 3 points per axis).
        progress: Progress reporter; a stderr one by default.
        force: Overwrite a result of the same name already in `out_dir` (refused otherwise).
        batch_size: Cells per vmapped call for runners that sweep a grid (`qpclbf run --batch`); default: one call.
        command: Command line recorded in the manifest (default: `sys.argv`).

    Raises:
        ValueError: For an unusable `out_dir`, an existing result without `force`, a `batch_size` the
            runner does not take, or a run that would not fit in memory.
    """
    progress = progress or Progress()
    if quick:
        scenario = quick_version(scenario)
    runner = RUNNERS[scenario.runner]
    options = {}
    if batch_size is not None:
        if not isinstance(batch_size, int) or isinstance(batch_size, bool) or batch_size < 1:
            raise ValueError(f"run: --batch (batch_size) must be an int >= 1, got {batch_size!r}.")
        if "batch_size" not in inspect.signature(runner).parameters:
            batched = sorted(n for n, r in RUNNERS.items() if "batch_size" in inspect.signature(r).parameters)
            raise ValueError(f"run: --batch (batch_size) applies to the runners {batched}; scenario {scenario.name!r} "
                             f"uses runner {scenario.runner!r}.")
        options["batch_size"] = batch_size
    block = {"name": scenario.name, "title": scenario.title, "figure": scenario.figure,
             "description": scenario.description, "source": Path(scenario.source).name, "quick": quick,
             "simulation": scenario.simulation, "variants": scenario.variants, "plant": scenario.plant,
             "model": scenario.model, "reference": scenario.reference, "disturbances": scenario.disturbances,
             "proposals": scenario.proposals, "thesis": scenario.thesis}
    info = {"kind": "run", "scenario": scenario.name, "quick": quick, **scenario_hashes(_jsonable(block), scenario.source)}
    with result_run(out_dir, scenario.name, files=[f"{scenario.name}.json"], force=force, command=command,
                    info=info) as staging:
        output = runner(scenario, staging, progress, **options)
        output["claims"] = evaluate_claims(scenario, output)
        output["quick"] = quick
        document = {"scenario": block, "environment": _environment(), **output}
        document.pop("trajectories", None)
        atomic_write_text(staging / f"{scenario.name}.json", json.dumps(_jsonable(document), indent=1))
    output["table"] = format_table(scenario, output)
    return output
