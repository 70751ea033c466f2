"""Scenario files: TOML data validated at the boundary, before anything is compiled.

A scenario file has these tables (unknown tables or fields are errors):

- `[scenario]`: `name`, `title`, `figure`, `runner` (`"single"` or `"surface"`), `description`;
- `[plant]`: the true plant (`type = "pendulum"`, `theta`, `b`);
- `[model]`: the nominal model the controllers use (same fields as `[plant]`);
- `[controller]`: `type` and gains; `[[variants]]` lists several controllers to compare, each a
  `label` plus overrides of `[controller]` fields;
- `[reference]`, `[simulation]`, `[[disturbance]]`;
- `[sweep]`: for the surface runner, `axes` (`delta_theta`, `delta_b` value lists or
  `{start, stop, num}`) and which `metrics` to plot;
- `[proposals]`: every value the thesis leaves unstated, `key = "one-line reason"`.
"""

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

CONTROLLER_TYPES = ("qp_clf", "qp_clbf")
SOLVERS = ("rk4", "euler", "heun", "midpoint", "tsit5", "ralston")
RUNNERS = ("single", "surface")
METRIC_NAMES = ("rmse", "rmse_rate", "rms_u", "peak_u", "barrier_violation", "barrier_violation_integral",
                "saturation_fraction", "relaxed_fraction")
SWEEP_AXES = ("delta_theta", "delta_b")


def _fail(where: str, message: str):
    raise ValueError(f"scenario field `{where}`: {message}")


def _number(where, value, *, positive=False, nonnegative=False, nonzero=False, integer=False):
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        _fail(where, f"expected a number, got {type(value).__name__} {value!r}")
    if integer and not (isinstance(value, int) or float(value).is_integer()):
        _fail(where, f"expected an integer, got {value!r}")
    if not math.isfinite(value):
        _fail(where, f"expected a finite number, got {value!r}")
    if positive and not value > 0:
        _fail(where, f"expected a value > 0, got {value!r}")
    if nonnegative and not value >= 0:
        _fail(where, f"expected a value >= 0, got {value!r}")
    if nonzero and value == 0:
        _fail(where, "expected a nonzero value, got 0")
    return int(value) if integer else float(value)


def _vector(where, value, length=None):
    if not isinstance(value, list) or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        _fail(where, f"expected a list of numbers, got {value!r}")
    if length is not None and len(value) != length:
        _fail(where, f"expected a list of {length} numbers, got {len(value)}")
    if not all(math.isfinite(v) for v in value):
        _fail(where, f"expected finite numbers, got {value!r}")
    return [float(v) for v in value]


def _string(where, value, choices=None):
    if not isinstance(value, str):
        _fail(where, f"expected a string, got {type(value).__name__} {value!r}")
    if choices is not None and value not in choices:
        _fail(where, f"expected one of {list(choices)}, got {value!r}")
    return value


def _table(where, value):
    if not isinstance(value, dict):
        _fail(where, f"expected a table, got {type(value).__name__}")
    return value


def _known(where, table, allowed):
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        _fail(f"{where}.{unknown[0]}", f"unknown field; expected one of {sorted(allowed)}")


def _spd(where, value, n):
    if not isinstance(value, list) or len(value) != n:
        _fail(where, f"expected a {n}x{n} matrix (list of {n} lists)")
    rows = [_vector(f"{where}[{i}]", row, n) for i, row in enumerate(value)]
    m = np.asarray(rows)
    if not np.allclose(m, m.T):
        _fail(where, "expected a symmetric matrix")
    if np.min(np.linalg.eigvalsh(m)) <= 0:
        _fail(where, "expected a positive definite matrix")
    return rows


PLANT_FIELDS = {"type", "theta", "b"}
CONTROLLER_FIELDS = {"type", "gamma", "Q", "robust_gain", "slack_weight", "u_max", "b0", "barrier_gain", "v_min", "v_max"}
REFERENCE_FIELDS = {"type", "amplitude", "angular_frequency", "phase", "offset"}
SIMULATION_FIELDS = {"t_final", "dt", "x0", "solver", "substeps", "save_every", "metrics_window", "divergence_bound"}
DISTURBANCE_FIELDS = {"push": {"type", "magnitude", "start", "duration"},
                      "sinusoid": {"type", "amplitude", "angular_frequency", "phase", "offset"},
                      "noise": {"type", "std", "period", "seed"}}
SCENARIO_FIELDS = {"name", "title", "figure", "runner", "description"}
TOP_LEVEL = {"scenario", "plant", "model", "controller", "variants", "reference", "simulation", "disturbance", "sweep",
             "proposals", "thesis"}


def _plant(where, table):
    table = _table(where, table)
    _known(where, table, PLANT_FIELDS)
    _string(f"{where}.type", table.get("type", "pendulum"), ("pendulum",))
    return {"type": "pendulum", "theta": _vector(f"{where}.theta", table.get("theta", [1.0, -1.0]), 2),
            "b": _number(f"{where}.b", table.get("b", 1.0), nonzero=True)}


def _controller(where, table):
    table = _table(where, table)
    _known(where, table, CONTROLLER_FIELDS | {"label"})
    kind = _string(f"{where}.type", table.get("type"), CONTROLLER_TYPES) if "type" in table else _fail(
        f"{where}.type", f"required; expected one of {list(CONTROLLER_TYPES)}")
    out = {"type": kind}
    out["gamma"] = _number(f"{where}.gamma", table.get("gamma", 2.0), positive=True)
    out["Q"] = _spd(f"{where}.Q", table.get("Q", [[1.0, 0.0], [0.0, 1.0]]), 2)
    out["robust_gain"] = _number(f"{where}.robust_gain", table.get("robust_gain", 0.0), nonnegative=True)
    out["slack_weight"] = _number(f"{where}.slack_weight", table.get("slack_weight", 100.0), positive=True)
    out["u_max"] = _number(f"{where}.u_max", table.get("u_max", 3.0), positive=True)
    out["b0"] = _number(f"{where}.b0", table.get("b0", 1.0), nonzero=True)
    if kind == "qp_clbf":
        out["barrier_gain"] = _number(f"{where}.barrier_gain", table.get("barrier_gain", 100.0), positive=True)
        out["v_min"] = _number(f"{where}.v_min", table.get("v_min", -1.0))
        out["v_max"] = _number(f"{where}.v_max", table.get("v_max", 1.0))
        if not out["v_max"] > out["v_min"]:
            _fail(f"{where}.v_max", f"expected v_max > v_min = {out['v_min']}, got {out['v_max']}")
    else:
        for key in ("barrier_gain", "v_min", "v_max"):
            if key in table:
                _fail(f"{where}.{key}", f"only meaningful for type 'qp_clbf', not {kind!r}")
    return out


def _reference(where, table):
    table = _table(where, table)
    _known(where, table, REFERENCE_FIELDS)
    _string(f"{where}.type", table.get("type", "sinusoid"), ("sinusoid",))
    return {"type": "sinusoid",
            "amplitude": _number(f"{where}.amplitude", table.get("amplitude", 0.5)),
            "angular_frequency": _number(f"{where}.angular_frequency", table.get("angular_frequency", 1.0), nonnegative=True),
            "phase": _number(f"{where}.phase", table.get("phase", 0.0)),
            "offset": _number(f"{where}.offset", table.get("offset", 0.0))}


def _simulation(where, table):
    table = _table(where, table)
    _known(where, table, SIMULATION_FIELDS)
    out = {"t_final": _number(f"{where}.t_final", table.get("t_final", 50.0), positive=True),
           "dt": _number(f"{where}.dt", table.get("dt", 1e-3), positive=True),
           "x0": _vector(f"{where}.x0", table.get("x0", [0.0, 0.0]), 2),
           "solver": _string(f"{where}.solver", table.get("solver", "rk4"), SOLVERS),
           "substeps": _number(f"{where}.substeps", table.get("substeps", 1), positive=True, integer=True),
           "save_every": _number(f"{where}.save_every", table.get("save_every", 10), positive=True, integer=True),
           "divergence_bound": _number(f"{where}.divergence_bound", table.get("divergence_bound", 1e6), positive=True)}
    steps = out["t_final"] / out["dt"]
    if abs(steps - round(steps)) > 1e-6 * steps:
        _fail(f"{where}.t_final", f"expected a whole number of control periods dt={out['dt']}, got t_final/dt={steps}")
    if round(steps) % out["save_every"]:
        _fail(f"{where}.save_every", f"expected a divisor of the {round(steps)} control steps, got {out['save_every']}")
    window = table.get("metrics_window", [0.0, out["t_final"]])
    window = _vector(f"{where}.metrics_window", window, 2)
    if not window[0] < window[1]:
        _fail(f"{where}.metrics_window", f"expected [start, end] with start < end, got {window}")
    out["metrics_window"] = window
    return out


def _disturbances(where, value):
    if isinstance(value, dict):
        value = [value]
    if not isinstance(value, list):
        _fail(where, "expected an array of tables [[disturbance]]")
    out = []
    for i, item in enumerate(value):
        w = f"{where}[{i}]"
        item = _table(w, item)
        kind = _string(f"{w}.type", item.get("type"), tuple(DISTURBANCE_FIELDS))
        _known(w, item, DISTURBANCE_FIELDS[kind])
        if kind == "push":
            out.append({"type": kind, "magnitude": _number(f"{w}.magnitude", item.get("magnitude", 0.0)),
                        "start": _number(f"{w}.start", item.get("start", 0.0), nonnegative=True),
                        "duration": _number(f"{w}.duration", item.get("duration", 0.2), positive=True)})
        elif kind == "sinusoid":
            out.append({"type": kind, "amplitude": _number(f"{w}.amplitude", item.get("amplitude", 0.0)),
                        "angular_frequency": _number(f"{w}.angular_frequency", item.get("angular_frequency", 1.0)),
                        "phase": _number(f"{w}.phase", item.get("phase", 0.0)),
                        "offset": _number(f"{w}.offset", item.get("offset", 0.0))})
        else:
            out.append({"type": kind, "std": _number(f"{w}.std", item.get("std", 0.0), nonnegative=True),
                        "period": _number(f"{w}.period", item.get("period", 1e-3), positive=True),
                        "seed": _number(f"{w}.seed", item.get("seed", 0), nonnegative=True, integer=True)})
    return out


def _axis(where, value):
    if isinstance(value, dict):
        _known(where, value, {"start", "stop", "num"})
        start = _number(f"{where}.start", value.get("start"))
        stop = _number(f"{where}.stop", value.get("stop"))
        num = _number(f"{where}.num", value.get("num"), positive=True, integer=True)
        values = np.round(np.linspace(start, stop, num), 12).tolist()
    else:
        values = _vector(where, value)
        if not values:
            _fail(where, "expected at least one value")
    if min(values) <= -1.0:
        _fail(where, f"multiplicative uncertainty must lie in (-1, inf) (the plant's sign must not flip), got min {min(values)}")
    return values


def _sweep(where, table):
    table = _table(where, table)
    _known(where, table, {"axes", "metrics"})
    axes = _table(f"{where}.axes", table.get("axes", {}))
    _known(f"{where}.axes", axes, SWEEP_AXES)
    if set(axes) != set(SWEEP_AXES):
        _fail(f"{where}.axes", f"expected both axes {list(SWEEP_AXES)}")
    metrics = table.get("metrics", ["rmse", "rms_u"])
    if not isinstance(metrics, list) or not metrics:
        _fail(f"{where}.metrics", f"expected a non-empty list from {list(METRIC_NAMES)}")
    for i, m in enumerate(metrics):
        _string(f"{where}.metrics[{i}]", m, METRIC_NAMES)
    return {"axes": {name: _axis(f"{where}.axes.{name}", axes[name]) for name in SWEEP_AXES}, "metrics": metrics}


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
    proposals: dict[str, str]
    thesis: dict[str, Any] = field(default_factory=dict)
    source: str = ""


def parse_scenario(data: dict, source: str = "<dict>") -> Scenario:
    """Validate a scenario mapping (as read from TOML).

    Raises:
        ValueError: Naming the first offending field and what was expected.
    """
    data = _table("<root>", data)
    _known("<root>", data, TOP_LEVEL)
    if "scenario" not in data:
        _fail("scenario", "required table missing")
    head = _table("scenario", data["scenario"])
    _known("scenario", head, SCENARIO_FIELDS)
    name = _string("scenario.name", head.get("name"))
    runner = _string("scenario.runner", head.get("runner", "single"), RUNNERS)
    if "controller" not in data:
        _fail("controller", "required table missing")
    base = _table("controller", data["controller"])
    variants_in = data.get("variants", [{}])
    if not isinstance(variants_in, list) or not variants_in:
        _fail("variants", "expected a non-empty array of tables [[variants]]")
    variants, labels = [], set()
    for i, overrides in enumerate(variants_in):
        overrides = _table(f"variants[{i}]", overrides)
        merged = {**base, **overrides}
        label = merged.pop("label", None) or base.get("type", f"variant{i}")
        if not isinstance(label, str):
            _fail(f"variants[{i}].label", "expected a string")
        if label in labels:
            _fail(f"variants[{i}].label", f"duplicate label {label!r}")
        labels.add(label)
        ctrl = _controller(f"variants[{i}]" if "variants" in data else "controller", merged)
        ctrl["label"] = label
        variants.append(ctrl)
    proposals = _table("proposals", data.get("proposals", {}))
    for key, reason in proposals.items():
        _string(f"proposals.{key}", reason)
    sweep = _sweep("sweep", data["sweep"]) if "sweep" in data else None
    if runner == "surface" and sweep is None:
        _fail("sweep", "required for runner 'surface'")
    return Scenario(
        name=name,
        title=_string("scenario.title", head.get("title", name)),
        figure=_string("scenario.figure", head.get("figure", "")),
        runner=runner,
        description=_string("scenario.description", head.get("description", "")),
        plant=_plant("plant", data.get("plant", {})),
        model=_plant("model", data.get("model", {})),
        variants=variants,
        reference=_reference("reference", data.get("reference", {})),
        simulation=_simulation("simulation", data.get("simulation", {})),
        disturbances=_disturbances("disturbance", data.get("disturbance", [])),
        sweep=sweep,
        proposals=dict(proposals),
        thesis=_table("thesis", data.get("thesis", {})),
        source=source,
    )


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
