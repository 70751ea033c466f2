"""Scenario files: TOML data validated at the boundary, before anything is compiled.

A scenario file has these tables (unknown tables or fields are errors):

- `[scenario]`: `name`, `title`, `figure`, `runner`, `description`;
- `[plant]`: the true plant (`type` plus that type's fields, e.g. `pendulum`: `theta`, `b`);
- `[model]`: the nominal model the controllers use (same form as `[plant]`);
- `[controller]`: `type` and gains; `[[variants]]` lists several controllers to compare, each a
  `label` plus overrides of `[controller]` fields (a variant may change `type`);
- `[reference]`, `[simulation]`, `[[disturbance]]`;
- `[sweep]`: `axes` (the plant type's uncertainty axes: value lists or `{start, stop, num}`) and
  the `metrics` to plot;
- `[experiment]`: runner-specific settings, validated against the runner's table in `EXPERIMENT_FIELDS`
  (unknown keys, types, ranges, required fields) before anything runs;
- `[thesis]`: what the thesis reports, for the report; `[proposals]`: every value the thesis
  leaves unstated, `key = "one-line reason"`; `[notes]` (optional): `key = "one paragraph"` per
  finding that does not hold, its mechanism with the ablation numbers (shown in the report).

Plant and controller types are registered by the chapter modules (see `_registry.py`).
"""

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import math

import numpy as np
import tomllib

from .._validation import did_you_mean, scale_message, uncertainty_message
from ._registry import CONTROLLERS, PLANTS, REQUIRED, RUNNERS, Field, check_field, check_table, fail

METRIC_NAMES = ("rmse", "rmse_rate", "rms_u", "peak_u", "barrier_violation", "barrier_violation_integral",
                "saturation_fraction", "relaxed_fraction")
SOLVERS = ("rk4", "euler", "heun", "midpoint", "tsit5", "ralston")

SCENARIO_FIELDS = {
    "name": Field("string", REQUIRED),
    "title": Field("string", ""),
    "figure": Field("string", ""),
    "runner": Field("string", "single"),
    "description": Field("string", ""),
}
REFERENCE_TYPES = {
    "sinusoid": {"amplitude": Field("vector", [0.5]), "angular_frequency": Field("vector", [1.0], nonnegative=True),
                 "phase": Field("vector", [0.0]), "offset": Field("vector", [0.0])},
    "constant": {"setpoint": Field("vector", [0.0])},
}
SIMULATION_FIELDS = {
    "t_final": Field("number", 50.0, positive=True),
    "dt": Field("number", 1e-3, positive=True),
    "x0": Field("vector", REQUIRED),
    "solver": Field("string", "rk4", choices=SOLVERS),
    "substeps": Field("int", 1, positive=True),
    "save_every": Field("int", 10, positive=True),
    "metrics_window": Field("vector", None, length=2),
    "divergence_bound": Field("number", 1e6, positive=True),
    "control": Field("string", "zoh", choices=("zoh", "continuous")),
    "unroll": Field("int", 1, positive=True, doc="inner-scan unroll (speed knob, same results)"),
    "checkpoint": Field("string", "none", choices=("none", "block", "step"),
                        doc="reverse-mode rematerialisation of simulate: 'step' the fastest gradient on CPU, 'block' the least memory"),
}
# `lost` bounds (a number > 0, `inf` turns the test off; absent: the plant's default, see `AbstractPlant`).
LOST_FIELDS = {
    "lost_bound": "peak tracking error max_k |e_k| over the metrics window above which a run counts as lost",
    "lost_barrier_tolerance": "barrier breach (barrier_violation) above which a run counts as lost",
}
_NOISE_FIELDS = {
    "measurement_noise": Field("bool", True, doc="white noise on [q, qdot] (spec §9 #14)"),
    "noise_position_std": Field("number", 1e-4, nonnegative=True),
    "noise_velocity_std": Field("number", 1e-3, nonnegative=True),
    "noise_seed": Field("int", 0, nonnegative=True),
}
# Per-runner `[experiment]` tables. A runner missing here (registered by a user) keeps a free-form table.
EXPERIMENT_FIELDS = {
    "single": {},
    "surface": {"trajectory_cell": Field("table", {}, doc="axis = value (one grid value per sweep axis): after the sweep, rerun "
                                                        "the first variant at this cell with its trajectory saved (theorem checks); "
                                                        "empty = off")},
    "ch3_table": {**_NOISE_FIELDS, "fall_after": Field("number", 0.5, nonnegative=True, doc="falls count after this time (s)"),
                  "decay_rate_check_factor": Field("number", 0.0, nonnegative=True,
                                                   doc="rerun the proposed variant at this multiple of alpha_Q (Remark 19); 0 = off"),
                  "exact_acceleration_check": Field("bool", False,
                                                    doc="rerun the proposed variant with the true plant's accelerations (an "
                                                        "oracle) and no measurement noise (Theorem 4, Remark 18); needs a "
                                                        "run without disturbances")},
    "ch3_sweep": {**_NOISE_FIELDS,
                  "uncertainty": Field("vector", np.linspace(0.0, 1.0, 11).tolist(), greater_than=-1.0,
                                       doc="model = plant scaled by 1/(1 + value)"),
                  "push": Field("vector", np.linspace(0.0, 60.0, 10).tolist(), doc="push magnitudes (N·m)"),
                  "push_duration": Field("number", 0.1, positive=True)},
    "ch4_table": {},
    "ch4_sweep": {"parameter_error": Field("vector", REQUIRED, nonnegative=True, doc="nominal = true/(1+value)"),
                  "disturbance_scale": Field("vector", REQUIRED, nonnegative=True)},
    "ch5_case": {"also_continuous": Field("bool", False, doc="rerun every variant with control = 'continuous'")},
    "ch5_sweep": {"a0_scale": Field("vector", REQUIRED, positive=True, doc="multipliers of the true a"),
                  "b0_scale": Field("vector", REQUIRED, positive=True, doc="multipliers of the true b"),
                  "seeds": Field("int", REQUIRED, positive=True, doc="noise seeds per (a0, b0)"),
                  "noise_std": Field("vector", REQUIRED, nonnegative=True, doc="per-state sensor noise std"),
                  "tolerance": Field("number", REQUIRED, positive=True, doc="relative parameter error of convergence")},
}
_NONEMPTY_EXPERIMENT_LISTS = ("uncertainty", "push", "parameter_error", "disturbance_scale", "a0_scale", "b0_scale", "noise_std")
DISTURBANCE_TYPES = {
    "push": {"magnitude": Field("vector", REQUIRED), "start": Field("number", 0.0, nonnegative=True),
             "duration": Field("number", 0.2, positive=True)},
    "sinusoid": {"amplitude": Field("vector", REQUIRED), "angular_frequency": Field("vector", [1.0]),
                 "phase": Field("vector", [0.0]), "offset": Field("vector", [0.0])},
    "noise": {"std": Field("vector", REQUIRED, nonnegative=True), "period": Field("number", 1e-3, positive=True),
              "seed": Field("int", 0, nonnegative=True)},
}
TOP_LEVEL = {"scenario", "plant", "model", "controller", "variants", "reference", "simulation", "disturbance", "sweep",
             "experiment", "proposals", "thesis", "notes"}


def _typed(where: str, table, registry: dict, default_type: str | None = None, extra=()):
    """A table with a `type` selecting its field list in `registry`."""
    if not isinstance(table, dict):
        fail(where, f"expected a table, got {type(table).__name__}")
    kind = table.get("type", default_type)
    if kind is None:
        fail(f"{where}.type", f"required; expected one of {sorted(registry)}")
    kind = check_field(f"{where}.type", kind, Field("string", choices=tuple(sorted(registry))))
    fields = registry[kind] if isinstance(registry[kind], dict) else registry[kind].fields
    spec = check_table(where, {k: v for k, v in table.items() if k != "type"}, fields, extra_allowed=extra)
    spec["type"] = kind
    return spec


def _lost_value(where, value, default):
    if value is None:
        return float(default)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or math.isnan(value) or not value > 0:
        fail(where, f"expected a number > 0 (inf turns the test off; absent: the plant's default {default:g}), got {value!r}")
    return float(value)


def _simulation(where, table, state_dim, plant=None):
    if not isinstance(table, dict):
        fail(where, f"expected a table, got {type(table).__name__}")
    lost = {name: table.get(name) for name in LOST_FIELDS}
    sim = check_table(where, {k: v for k, v in table.items() if k not in LOST_FIELDS}, SIMULATION_FIELDS,
                      extra_allowed=tuple(LOST_FIELDS))
    for name in LOST_FIELDS:
        sim[name] = _lost_value(f"{where}.{name}", lost[name], getattr(plant, name, math.inf))
    if len(sim["x0"]) != state_dim:
        fail(f"{where}.x0", f"expected a list of {state_dim} numbers (the plant's state), got {len(sim['x0'])}")
    steps = sim["t_final"] / sim["dt"]
    if abs(steps - round(steps)) > 1e-6 * steps:
        fail(f"{where}.t_final", f"expected a whole number of control periods dt={sim['dt']}, got t_final/dt={steps}")
    if round(steps) % sim["save_every"]:
        fail(f"{where}.save_every", f"expected a divisor of the {round(steps)} control steps, got {sim['save_every']}")
    window = sim["metrics_window"] or [0.0, sim["t_final"]]
    last_sample = sim["t_final"] - sim["dt"]
    if not (0.0 <= window[0] < window[1] <= sim["t_final"] and window[0] <= last_sample + 1e-9):
        fail(f"{where}.metrics_window", f"expected [start, end] with 0 <= start < end <= t_final = {sim['t_final']:g} "
             f"and start <= {last_sample:g} (the last control sample), got {window}")
    sim["metrics_window"] = window
    return sim


def _axis_bounds(where, name, plant_type, variants, disturbances):
    """Which quantity a sweep axis varies, and the Field that bounds its values."""
    if name in plant_type.sweep_axes:
        return Field("vector", greater_than=plant_type.sweep_axes[name])
    parts = name.split(".")
    if parts[0] == "controller" and len(parts) == 2:
        for v in variants:
            f = CONTROLLERS[v["type"]].fields.get(parts[1])
            if f is None or f.kind != "number":
                fail(f"{where}.axes.{name}", f"'{parts[1]}' is not a numeric field of controller type {v['type']!r}")
        f = CONTROLLERS[variants[0]["type"]].fields[parts[1]]
        return Field("vector", positive=f.positive, nonnegative=f.nonnegative, nonzero=f.nonzero)
    if parts[0] == "disturbance" and len(parts) == 3 and parts[1].isdigit():
        i = int(parts[1])
        if i >= len(disturbances):
            fail(f"{where}.axes.{name}", f"there are only {len(disturbances)} [[disturbance]] entries")
        f = DISTURBANCE_TYPES[disturbances[i]["type"]].get(parts[2])
        if f is None or f.kind not in ("number", "vector"):
            fail(f"{where}.axes.{name}", f"'{parts[2]}' is not a numeric field of disturbance type {disturbances[i]['type']!r}")
        return Field("vector", positive=f.positive, nonnegative=f.nonnegative)
    fail(f"{where}.axes.{name}", f"unknown axis; expected one of {sorted(plant_type.sweep_axes)}, "
         "'controller.<numeric field>' or 'disturbance.<index>.<numeric field>'")


def _sweep(where, table, plant_type, variants, disturbances):
    table = check_table(where, table, {"axes": Field("table", REQUIRED), "metrics": Field("list", ["rmse", "rms_u"])})
    axes = table["axes"]
    if not axes or len(axes) > 2:
        fail(f"{where}.axes", "expected one or two axes")
    out = {}
    for name, value in axes.items():
        bounds = _axis_bounds(where, name, plant_type, variants, disturbances)
        if isinstance(value, dict):
            spec = check_table(f"{where}.axes.{name}", value, {"start": Field("number", REQUIRED), "stop": Field("number", REQUIRED),
                                                               "num": Field("int", REQUIRED, positive=True)})
            value = np.round(np.linspace(spec["start"], spec["stop"], spec["num"]), 12).tolist()
        if bounds.greater_than is not None:
            low = min(value) if isinstance(value, list) and value and all(isinstance(v, (int, float)) for v in value) else None
            if low is not None and low <= bounds.greater_than:
                message = scale_message if bounds.greater_than == 0.0 else uncertainty_message
                fail(f"{where}.axes.{name}", message(bounds.greater_than, f"min {low}"))
        values = check_field(f"{where}.axes.{name}", value, bounds)
        if not values:
            fail(f"{where}.axes.{name}", "expected at least one value")
        out[name] = values
    # An extra metric (e.g. Fig. 2.6's parameter error) is plotted for the variants that provide it.
    extra = set.union(*(set(CONTROLLERS[v["type"]].extra_metric_names) for v in variants))
    for i, m in enumerate(table["metrics"]):
        check_field(f"{where}.metrics[{i}]", m, Field("string", choices=tuple(METRIC_NAMES) + tuple(sorted(extra))))
    return {"axes": out, "metrics": table["metrics"]}


@dataclass
class Scenario:
    """A validated scenario: plain data, nothing compiled yet."""

    name: str
    title: str
    figure: str
    runner: str
    description: str
    plant: dict
    model: dict
    variants: list[dict]
    reference: dict
    simulation: dict
    disturbances: list[dict]
    sweep: dict | None
    experiment: dict
    proposals: dict[str, str]
    thesis: dict[str, Any] = field(default_factory=dict)
    source: str = ""
    notes: dict[str, str] = field(default_factory=dict)


def parse_scenario(data: dict, source: str = "<dict>") -> Scenario:
    """Validate a scenario mapping (as read from TOML).

    Raises:
        ValueError: Naming the first offending field and what was expected.
    """
    from . import _chapters  # noqa: F401  (registers every chapter's plants, controllers and runners)

    if not isinstance(data, dict):
        fail("<root>", "expected a table")
    unknown = sorted(set(data) - TOP_LEVEL)
    if unknown:
        fail(unknown[0], f"unknown field{did_you_mean(unknown[0], TOP_LEVEL)}; expected one of {sorted(TOP_LEVEL)}")
    if "scenario" not in data:
        fail("scenario", "required table missing")
    head = check_table("scenario", data["scenario"], SCENARIO_FIELDS)
    if head["runner"] not in RUNNERS:
        fail("scenario.runner", f"expected one of {sorted(RUNNERS)}, got {head['runner']!r}")
    if "plant" not in data:
        fail("plant", "required table missing")
    plant = _typed("plant", data["plant"], PLANTS)
    plant_type = PLANTS[plant["type"]]
    model = _typed("model", data.get("model", {"type": plant["type"]}), PLANTS)
    if "controller" not in data:
        fail("controller", "required table missing")
    base = data["controller"]
    if not isinstance(base, dict):
        fail("controller", "expected a table")
    # The base table is validated on its own first, so its errors name `controller.<field>`.
    base_spec = _typed("controller", base, CONTROLLERS)
    if CONTROLLERS[base_spec["type"]].check is not None:
        CONTROLLERS[base_spec["type"]].check("controller", base_spec)
    variants_in = data.get("variants", [{}])
    if not isinstance(variants_in, list) or not variants_in:
        fail("variants", "expected a non-empty array of tables [[variants]]")
    variants, labels = [], set()
    for i, overrides in enumerate(variants_in):
        if not isinstance(overrides, dict):
            fail(f"variants[{i}]", "expected a table")
        where = f"variants[{i}]" if "variants" in data else "controller"
        merged = {**base, **overrides}
        if "type" in overrides and overrides["type"] in CONTROLLERS:
            # A variant of another type keeps only the base fields that type has (its own typos still fail).
            allowed = set(CONTROLLERS[overrides["type"]].fields) | {"type", "label"}
            merged = {k: v for k, v in merged.items() if k in allowed or k in overrides}
        label = merged.pop("label", None) or merged.get("type", f"variant{i}")
        if not isinstance(label, str):
            fail(f"{where}.label", "expected a string")
        if label in labels:
            fail(f"{where}.label", f"duplicate label {label!r}")
        labels.add(label)
        ctrl = _typed(where, merged, CONTROLLERS)
        check = CONTROLLERS[ctrl["type"]].check
        if check is not None:
            check(where, ctrl)
        ctrl["label"] = label
        variants.append(ctrl)
    proposals = data.get("proposals", {})
    if not isinstance(proposals, dict):
        fail("proposals", "expected a table of one-line reasons")
    for key, reason in proposals.items():
        check_field(f"proposals.{key}", reason, Field("string"))
    notes = data.get("notes", {})
    if not isinstance(notes, dict):
        fail("notes", "expected a table of paragraphs, key = \"text\"")
    for key, text in notes.items():
        check_field(f"notes.{key}", text, Field("string"))
    disturbances_in = data.get("disturbance", [])
    if isinstance(disturbances_in, dict):
        disturbances_in = [disturbances_in]
    if not isinstance(disturbances_in, list):
        fail("disturbance", "expected an array of tables [[disturbance]]")
    disturbances = [_typed(f"disturbance[{i}]", d, DISTURBANCE_TYPES) for i, d in enumerate(disturbances_in)]
    sweep = _sweep("sweep", data["sweep"], plant_type, variants, disturbances) if "sweep" in data else None
    if head["runner"] == "surface" and sweep is None:
        fail("sweep", "required for runner 'surface'")
    thesis = data.get("thesis", {})
    if not isinstance(thesis, dict):
        fail("thesis", "expected a table")
    experiment = _experiment("experiment", data.get("experiment", {}), head["runner"])
    if head["runner"] == "surface":
        _check_trajectory_cell("experiment.trajectory_cell", experiment["trajectory_cell"], sweep)
    if head["runner"] == "ch3_table" and experiment["exact_acceleration_check"]:
        if disturbances:
            fail("experiment.exact_acceleration_check", "the oracle knows no disturbance (d = 0), so its accelerations are "
                 f"exact only without one; expected no [[disturbance]], got {len(disturbances)}")
        if not any(v["type"] == "qp_irclf" for v in variants):
            fail("experiment.exact_acceleration_check", "expected a variant of type 'qp_irclf' to rerun")
    true_plant = plant_type.build(plant)  # plain arrays, nothing compiled: its sizes and `lost` defaults
    simulation = _simulation("simulation", data.get("simulation", {}), plant_type.state_dim, true_plant)
    reference = _typed("reference", data.get("reference", {}), REFERENCE_TYPES, default_type="sinusoid")
    _check_reference(reference, true_plant)
    _check_disturbances(disturbances, true_plant, simulation)
    if head["runner"] == "ch5_sweep" and len(experiment["noise_std"]) not in (1, plant_type.state_dim):
        fail("experiment.noise_std", f"expected 1 or {plant_type.state_dim} entries (the plant's state), "
             f"got {len(experiment['noise_std'])}")
    return Scenario(
        name=head["name"], title=head["title"] or head["name"], figure=head["figure"], runner=head["runner"],
        description=head["description"], plant=plant, model=model, variants=variants, reference=reference,
        simulation=simulation, disturbances=disturbances, sweep=sweep, experiment=experiment, proposals=dict(proposals),
        thesis=thesis, source=source, notes=dict(notes),
    )


def _check_trajectory_cell(where, cell, sweep):
    """`trajectory_cell`: one value per sweep axis, each a value of that axis's grid (so the rerun is a cell of the sweep)."""
    if not cell:
        return
    axes = sweep["axes"]
    for name, value in cell.items():
        if name not in axes:
            fail(f"{where}.{name}", f"unknown axis; expected one of {sorted(axes)}")
        check_field(f"{where}.{name}", value, Field("number"))
        if not any(abs(value - a) <= 1e-9 * max(1.0, abs(a)) for a in axes[name]):
            fail(f"{where}.{name}", f"expected a value of the axis grid {axes[name]}, got {value!r}")
    missing = sorted(set(axes) - set(cell))
    if missing:
        fail(f"{where}.{missing[0]}", f"required (one value per sweep axis: {sorted(axes)})")


def _experiment(where, table, runner):
    """The runner's `[experiment]` table (`EXPERIMENT_FIELDS`), defaults filled in."""
    if not isinstance(table, dict):
        fail(where, f"expected a table, got {type(table).__name__}")
    if runner not in EXPERIMENT_FIELDS:
        return dict(table)
    fields = EXPERIMENT_FIELDS[runner]
    if table and not fields:
        key = sorted(table)[0]
        fail(f"{where}.{key}", f"unknown field; runner {runner!r} takes no [experiment] settings (expected an empty table)")
    spec = check_table(where, table, fields)
    for name in _NONEMPTY_EXPERIMENT_LISTS:
        if name in spec and not spec[name]:
            fail(f"{where}.{name}", f"expected a non-empty list of numbers ({fields[name].doc or 'the axis values'})")
    return spec


def tracked_outputs(plant) -> int:
    """Number of tracked outputs of a plant: one per input (Ch.2/5: the position; Ch.3/4: the active coordinates)."""
    return int(plant.input_dim)


def _check_reference(reference, plant):
    """Every reference field has one entry per tracked output (or one, broadcast): none is silently dropped."""
    p = tracked_outputs(plant)
    for name, value in reference.items():
        if name == "type":
            continue
        if len(value) not in {1, p}:
            fail(f"reference.{name}", f"expected a list of {p} number(s) (one per tracked output of plant "
                 f"{type(plant).__name__}), got {len(value)}")


def _check_disturbances(disturbances, plant, sim):
    """Disturbance sizes against the plant's disturbance channels, push times against the horizon."""
    d = int(plant.disturbance_dim)
    for i, spec in enumerate(disturbances):
        where = f"disturbance[{i}]"
        if spec["type"] == "push":
            if len(spec["magnitude"]) != d:
                fail(f"{where}.magnitude", f"expected a list of {d} number(s) (one per disturbance channel of plant "
                     f"{type(plant).__name__}), got {len(spec['magnitude'])}")
            if not spec["start"] < sim["t_final"]:
                fail(f"{where}.start", f"expected a start time in [0, t_final = {sim['t_final']:g}) (the push must act "
                     f"within the horizon), got {spec['start']}")
        else:
            for name, value in spec.items():
                if name in ("type", "period", "seed") or not isinstance(value, list):
                    continue
                if len(value) not in {1, d}:
                    fail(f"{where}.{name}", f"expected a list of 1 or {d} number(s) (the disturbance channels of plant "
                         f"{type(plant).__name__}), got {len(value)}")


SCENARIO_DIR = Path(__file__).parent / "scenarios"


def available_scenarios() -> list[str]:
    """Names of the scenario files shipped with the package."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load and validate a shipped scenario (by name) or a TOML file (by path).

    Raises:
        ValueError: For an unknown scenario name, a TOML syntax error, or an invalid field.
    """
    path = Path(name_or_path)
    if path.suffix != ".toml" and not path.exists():  # a shipped name (names contain dots: "e2.2-...")
        path = SCENARIO_DIR / f"{name_or_path}.toml"
        if not path.exists():
            raise ValueError(f"unknown scenario {str(name_or_path)!r}; shipped scenarios: {available_scenarios()}")
    elif not path.exists():
        raise ValueError(f"scenario file {str(path)!r} does not exist")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"scenario file {path.name}: TOML syntax error: {err}") from err
    return parse_scenario(data, source=str(path))


