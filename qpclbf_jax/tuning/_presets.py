"""Tuning presets of the thesis scenarios (`qpclbf tune SCENARIO`) and their runner.

Each preset names the scenario variant, the gains tuned and their ranges, the cost, the batch of
uncertain plants the cost is averaged over, and the grid search it is compared with. The comparison
is at an equal number of closed-loop simulations: the grid evaluates the batch once per grid point,
gradient tuning once per step (forward and reverse mode), with as many steps as the grid has points.
"""

import dataclasses
import json
import math
import time
from pathlib import Path

import jax
import numpy as np
import optax

from ._fit import plot_history, save_history, tune
from ._gains import GainSpace, LogPositive
from ._objectives import ClosedLoopCost
from ._scenario import batch_objective, batch_size, product_batch, scenario_cell_cost
from ._search import grid_search


@dataclasses.dataclass(frozen=True)
class TuningPreset:
    """One scenario's tuning problem (plain data).

    Attributes:
        scenario: Shipped scenario name.
        variant: Label of the variant tuned.
        initial: Starting gains (the scenario's values).
        grid: The comparison grid, gain → values.
        cost: `ClosedLoopCost` weights.
        batch: Uncertainty axes whose Cartesian product is the batch of plants.
        t_final: Horizon of each run (s).
        save_every: Saved-sample period (in control steps) for the saved-sample cost terms.
        learning_rate: Adam step in the log-gains.
        quick: Overrides for `--quick` (smaller horizon, batch and grid).
        note: Why the problem is posed this way.
    """

    scenario: str
    variant: str
    initial: dict
    grid: dict
    cost: dict
    batch: dict
    t_final: float
    save_every: int
    learning_rate: float = 0.2
    quick: dict = dataclasses.field(default_factory=dict)
    note: str = ""


_E22_COST = {"rmse": 1.0, "rms_u": 0.1, "peak_u": 0.05}
_E22_NOTE = ("robust (γ, K_r) over the 3×3 Δθ×Δb corners-and-centre batch; RMSEx alone decreases monotonically as "
             "γ → 0 and K_r grows (the optimum would sit on the grid's corner), so the cost also charges control effort "
             "and a smooth peak torque — the trade-off a designer tunes.")
_QUICK_E22 = {"t_final": 2.0, "batch": {"delta_theta": [-0.5, 0.5], "delta_b": [-0.5, 0.5]},
              "grid": {"gamma": [0.5, 2.0], "robust_gain": [0.6, 2.4]}}

PRESETS: dict[str, TuningPreset] = {
    "e2.2-arclf-surface": TuningPreset(
        scenario="e2.2-arclf-surface", variant="QP-ARCLF (proposed)", initial={"gamma": 2.0, "robust_gain": 1.2},
        grid={"gamma": [0.25, 0.5, 1.0, 2.0], "robust_gain": [0.3, 0.6, 1.2, 2.4]}, cost=_E22_COST,
        batch={"delta_theta": [-0.5, 0.0, 0.5], "delta_b": [-0.5, 0.0, 0.5]}, t_final=10.0, save_every=10,
        quick=_QUICK_E22, note=_E22_NOTE),
    "e2.2-baseline-surface": TuningPreset(
        scenario="e2.2-baseline-surface", variant="QP-CLF robust (Kr=1.2)", initial={"gamma": 2.0, "robust_gain": 1.2},
        grid={"gamma": [0.25, 0.5, 1.0, 2.0], "robust_gain": [0.3, 0.6, 1.2, 2.4]}, cost=_E22_COST,
        batch={"delta_theta": [-0.5, 0.0, 0.5], "delta_b": [-0.5, 0.0, 0.5]}, t_final=10.0, save_every=10,
        quick=_QUICK_E22, note=_E22_NOTE),
    "e2.4-dbeta-grid": TuningPreset(
        scenario="e2.4-dbeta-grid", variant="QP-CLBF robust (Kr=1.2)", initial={"barrier_gain": 100.0, "gamma": 1.0},
        grid={"barrier_gain": [1.0, 5.0, 10.0, 20.0, 50.0, 100.0], "gamma": [0.5, 1.0, 2.0]},
        cost={"rmse": 1.0, "rms_u": 0.1, "peak_u": 0.05, "barrier": 10.0},
        batch={"disturbance.0.magnitude": [3.0, 4.0, 5.0, 6.0]}, t_final=40.0, save_every=10,
        quick={"t_final": 2.0, "batch": {"disturbance.0.magnitude": [3.0, 6.0]},
               "grid": {"barrier_gain": [5.0, 100.0], "gamma": [0.5, 1.0]}},
        note=("(β, γ) of the robust QP-CLBF over the four push magnitudes of Fig. 2.9 (push at 30 s, runs of 40 s); "
              "barrier violation charged through the smooth penalty. The quick version (2 s) never reaches the push.")),
}


def available_presets() -> list[str]:
    """Scenario names with a tuning preset."""
    return sorted(PRESETS)


def _effective(preset: TuningPreset, quick: bool) -> TuningPreset:
    return dataclasses.replace(preset, **preset.quick) if quick else preset


def run_tuning(name: str, out_dir: str | Path, *, quick: bool = False, max_steps: int | None = None,
               learning_rate: float | None = None, progress=None) -> dict:
    """Tune a scenario's gains by gradient and compare with the grid search at an equal simulation count.

    Writes `<out>/<scenario>_tuning.json` (history, grid costs, comparison) and two PNGs: the tuning
    history with the grid's best cost, and the grid's cost map with the tuning path.

    Args:
        name: A scenario with a preset (`available_presets()`).
        out_dir: Output folder (created).
        quick: Reduced horizon, batch and grid (smoke runs, CI).
        max_steps: Gradient steps; default: the number of grid points (equal simulation count).
        learning_rate: Override of the preset's Adam step (finite, > 0); the value used is recorded in the JSON.
        progress: Optional callable taking status messages (also turns the tuning progress bar on).

    Raises:
        ValueError: For a scenario without a preset, `max_steps < 1` or an invalid `learning_rate`.
    """
    from ..experiments import load_scenario

    if name not in PRESETS:
        raise ValueError(f"qpclbf tune: no tuning preset for scenario {name!r}; presets exist for {available_presets()}.")
    if learning_rate is not None and not (isinstance(learning_rate, (int, float)) and not isinstance(learning_rate, bool)
                                          and math.isfinite(learning_rate) and learning_rate > 0):
        raise ValueError(f"qpclbf tune: --lr (learning_rate) must be a finite number > 0, got {learning_rate!r}.")
    if max_steps is not None and (not isinstance(max_steps, int) or isinstance(max_steps, bool) or max_steps < 1):
        raise ValueError(f"qpclbf tune: --steps (max_steps) must be an int >= 1, got {max_steps!r}.")
    say = progress or (lambda message: None)
    preset = _effective(PRESETS[name], quick)
    if learning_rate is not None:  # recorded with the preset in the JSON: the value used, not the default
        preset = dataclasses.replace(preset, learning_rate=float(learning_rate))
    scenario = load_scenario(preset.scenario)
    cost = ClosedLoopCost(**preset.cost)
    cell = scenario_cell_cost(scenario, variant=preset.variant, cost=cost, t_final=preset.t_final, save_every=preset.save_every)
    batch = product_batch(preset.batch)
    objective = batch_objective(cell, batch)
    members = batch_size(batch)
    num_grid = int(np.prod([len(v) for v in preset.grid.values()]))
    steps = num_grid if max_steps is None else int(max_steps)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)

    say(f"grid search: {num_grid} gain points x {members} plants = {num_grid * members} closed-loop runs of {preset.t_final} s")
    start = time.perf_counter()
    grid = grid_search(objective, {k: np.asarray(v, float) for k, v in preset.grid.items()})
    grid_seconds = time.perf_counter() - start
    say(f"  best grid point {grid.gains}: J = {grid.cost:.5g} ({grid_seconds:.1f} s incl. compile)")

    say(f"gradient tuning: {steps} Adam steps x {members} plants = {steps * members} closed-loop runs (forward + reverse)")
    space = GainSpace({k: LogPositive() for k in preset.initial})
    start = time.perf_counter()
    result = tune(objective, preset.initial, space=space, optimizer=optax.adam(preset.learning_rate),
                  max_steps=steps, patience=steps, progress=progress is not None)
    tune_seconds = time.perf_counter() - start
    say(f"  best tuned gains {result.gains}: J = {result.cost:.5g} ({tune_seconds:.1f} s incl. compile)")
    comparison = {
        "grid_best_cost": grid.cost, "grid_best_gains": grid.gains, "tuned_cost": result.cost, "tuned_gains": result.gains,
        "initial_cost": result.initial_cost,
        "tuned_beats_grid": bool(result.cost < grid.cost),
        "relative_improvement_over_grid": (grid.cost - result.cost) / grid.cost,
        "closed_loop_runs": {"grid": num_grid * members, "tuning": result.num_evaluations * members},
        "seconds_including_compile": {"grid": grid_seconds, "tuning": tune_seconds},
    }
    base = f"{scenario.name}_tuning"
    history_png = plot_history(result, out_dir / f"{base}_history.png", grid_best=grid.cost,
                               title=f"{scenario.title}: {preset.variant} (gradient vs best of {num_grid}-point grid)")
    map_png = _plot_grid_and_path(grid, result, out_dir / f"{base}_map.png", title=f"{scenario.name}: grid cost and tuning path")
    grid_json = {"axes": {k: v.tolist() for k, v in grid.axes.items()}, "costs": grid.costs.tolist()}
    extra = {"scenario": scenario.name, "variant": preset.variant, "quick": quick, "learning_rate": preset.learning_rate,
             "preset": dataclasses.asdict(preset),
             "comparison": comparison, "grid": grid_json,
             "figures": [history_png.name, map_png.name],
             "environment": {"jax": jax.__version__, "device": str(jax.devices()[0]), "x64": bool(jax.config.jax_enable_x64)}}
    path = save_history(result, out_dir / f"{base}.json", extra=extra)
    return {**extra, "json": path, "result": result}


def _plot_grid_and_path(grid, result, path, *, title):
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    names = list(grid.axes)
    fig, ax = plt.subplots(figsize=(6, 4.6))
    path_x = [h["gains"][names[0]] for h in result.history]
    if len(names) == 1:
        ax.plot(grid.axes[names[0]], grid.costs, "s-", label="grid")
        ax.plot(path_x, [h["cost"] for h in result.history], "o-", ms=3, label="gradient tuning")
        ax.set_xscale("log")
        ax.set_xlabel(names[0])
        ax.set_ylabel("J")
    else:
        x, y = grid.axes[names[0]], grid.axes[names[1]]
        mesh = ax.pcolormesh(np.arange(len(x)), np.arange(len(y)), grid.costs.reshape(len(x), len(y), -1)[:, :, 0].T,
                             shading="nearest", cmap="viridis")
        fig.colorbar(mesh, ax=ax, label="J")
        # The tuning path in grid-index coordinates (log-interpolated between grid values).
        interp = lambda v, axis: np.interp(np.log(v), np.log(axis), np.arange(len(axis)))
        ax.plot(interp(np.asarray(path_x), x), interp(np.asarray([h["gains"][names[1]] for h in result.history]), y),
                "w.-", label="gradient tuning")
        ax.set_xticks(range(len(x)), [f"{v:g}" for v in x])
        ax.set_yticks(range(len(y)), [f"{v:g}" for v in y])
        ax.set_xlabel(names[0])
        ax.set_ylabel(names[1])
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def format_tuning(output: dict) -> str:
    """A plain-text summary of `run_tuning`'s output (what the CLI prints)."""
    c = output["comparison"]
    rounded = {k: round(v, 4) for k, v in c["tuned_gains"].items()}
    verdict = "beats" if c["tuned_beats_grid"] else "does NOT beat"
    lines = [f"{output['scenario']} — {output['variant']}" + (" (quick)" if output["quick"] else ""),
             f"  initial gains        J = {c['initial_cost']:.5g}",
             f"  best of grid         J = {c['grid_best_cost']:.5g}  at {json.dumps(c['grid_best_gains'])}  "
             f"({c['closed_loop_runs']['grid']} runs, {c['seconds_including_compile']['grid']:.1f} s)",
             f"  gradient-tuned       J = {c['tuned_cost']:.5g}  at {json.dumps(rounded)}  "
             f"({c['closed_loop_runs']['tuning']} runs, {c['seconds_including_compile']['tuning']:.1f} s)",
             f"  gradient tuning {verdict} the grid ({100 * c['relative_improvement_over_grid']:+.2f} %)"]
    return "\n".join(lines)
