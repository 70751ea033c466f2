"""Registries that make the scenario format extensible chapter by chapter.

A chapter module registers its plant types, controller types and runners with a declarative
field list; `parse_scenario` validates every table against it before anything is built, so a
typo, a wrong type, a negative gain or an impossible bound fails with a `ValueError` naming the
field and the expected value.
"""

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np


def fail(where: str, message: str):
    """Raise the uniform scenario error."""
    raise ValueError(f"scenario field `{where}`: {message}")


@dataclass(frozen=True)
class Field:
    """One scenario field.

    Attributes:
        kind: "number", "int", "bool", "string", "vector", "matrix", "spd" (symmetric positive
            definite matrix), "table" (free-form, validated by its consumer), "list" (of strings).
        default: Value when the field is absent; `REQUIRED` makes it mandatory.
        positive, nonnegative, nonzero: Bounds on numbers (elementwise on vectors).
        length: Required length of a vector (or size of a square matrix).
        choices: Allowed strings.
        greater_than: Lower bound (exclusive) on numbers / vector entries.
        doc: One line shown in error messages and docs.
    """

    kind: str
    default: Any = None
    positive: bool = False
    nonnegative: bool = False
    nonzero: bool = False
    length: int | None = None
    choices: tuple[str, ...] | None = None
    greater_than: float | None = None
    doc: str = ""


REQUIRED = object()


def _check_number(where, value, f: Field, integer=False):
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        fail(where, f"expected a number, got {type(value).__name__} {value!r}")
    if integer and not float(value).is_integer():
        fail(where, f"expected an integer, got {value!r}")
    if not math.isfinite(value):
        fail(where, f"expected a finite number, got {value!r}")
    if f.positive and not value > 0:
        fail(where, f"expected a value > 0, got {value!r}")
    if f.nonnegative and not value >= 0:
        fail(where, f"expected a value >= 0, got {value!r}")
    if f.nonzero and value == 0:
        fail(where, "expected a nonzero value, got 0")
    if f.greater_than is not None and not value > f.greater_than:
        fail(where, f"expected a value in ({f.greater_than}, inf), got {value!r}")
    return int(value) if integer else float(value)


def check_field(where: str, value, f: Field):
    """Validate one value against its `Field`; returns the normalised value."""
    if f.kind == "number":
        return _check_number(where, value, f)
    if f.kind == "int":
        return _check_number(where, value, f, integer=True)
    if f.kind == "bool":
        if not isinstance(value, bool):
            fail(where, f"expected true or false, got {value!r}")
        return value
    if f.kind == "string":
        if not isinstance(value, str):
            fail(where, f"expected a string, got {type(value).__name__} {value!r}")
        if f.choices is not None and value not in f.choices:
            fail(where, f"expected one of {list(f.choices)}, got {value!r}")
        return value
    if f.kind == "list":
        if not isinstance(value, list) or not value:
            fail(where, "expected a non-empty list")
        item = Field("string", choices=f.choices)
        return [check_field(f"{where}[{i}]", v, item) for i, v in enumerate(value)]
    if f.kind == "vector":
        if isinstance(value, (int, float)) and not isinstance(value, bool) and f.length is None:
            value = [value]
        if not isinstance(value, list):
            fail(where, f"expected a list of numbers, got {value!r}")
        if f.length is not None and len(value) != f.length:
            fail(where, f"expected a list of {f.length} numbers, got {len(value)}")
        scalar = Field("number", positive=f.positive, nonnegative=f.nonnegative, nonzero=f.nonzero, greater_than=f.greater_than)
        return [check_field(f"{where}[{i}]", v, scalar) for i, v in enumerate(value)]
    if f.kind in ("matrix", "spd"):
        n = f.length
        if not isinstance(value, list) or not value or (n is not None and len(value) != n):
            fail(where, f"expected a {n}x{n} matrix (list of {n} lists)" if n else "expected a matrix (list of lists)")
        n = len(value)
        rows = [check_field(f"{where}[{i}]", row, Field("vector", length=n)) for i, row in enumerate(value)]
        if f.kind == "spd":
            m = np.asarray(rows)
            if not np.allclose(m, m.T):
                fail(where, "expected a symmetric matrix")
            if np.min(np.linalg.eigvalsh(m)) <= 0:
                fail(where, "expected a positive definite matrix")
        return rows
    if f.kind == "table":
        if not isinstance(value, dict):
            fail(where, f"expected a table, got {type(value).__name__}")
        return value
    raise AssertionError(f"unknown field kind {f.kind}")


def check_table(where: str, table, fields: dict[str, Field], extra_allowed: tuple[str, ...] = ()) -> dict:
    """Validate a table: unknown keys are errors, defaults fill missing ones."""
    if not isinstance(table, dict):
        fail(where, f"expected a table, got {type(table).__name__}")
    unknown = sorted(set(table) - set(fields) - set(extra_allowed))
    if unknown:
        from .._validation import did_you_mean

        allowed = sorted(set(fields) | set(extra_allowed))
        fail(f"{where}.{unknown[0]}", f"unknown field{did_you_mean(unknown[0], allowed)}; expected one of {allowed}")
    out = {}
    for name, f in fields.items():
        if name in table:
            out[name] = check_field(f"{where}.{name}", table[name], f)
        elif f.default is REQUIRED:
            fail(f"{where}.{name}", f"required ({f.kind}{': ' + f.doc if f.doc else ''})")
        else:
            out[name] = f.default
    return out


@dataclass
class PlantType:
    """A plant type usable in `[plant]` / `[model]`.

    Attributes:
        fields: Its fields.
        build: `spec -> AbstractPlant`.
        perturb: `(plant, **axis_values) -> plant`, for sweeps over parametric uncertainty.
        sweep_axes: Axis names `perturb` accepts, with their valid lower bound (exclusive).
        state_dim: Length of `x0`.
    """

    fields: dict[str, Field]
    build: Callable
    state_dim: int
    perturb: Callable | None = None
    sweep_axes: dict[str, float] = field(default_factory=dict)


@dataclass
class ControllerType:
    """A controller type usable in `[controller]` / `[[variants]]`.

    Attributes:
        fields: Its fields.
        build: `(spec, model, reference) -> AbstractController`. The runners add the control period
            as `spec["sample_period"]` (for estimators that need it).
        check: Optional cross-field check `(where, spec) -> None` (raises via `fail`).
        extra_metrics: Optional `(trajectory, plant, controller) -> dict[str, scalar]`, jittable,
            computed inside the (vmapped) run from the saved samples, e.g. parameter-error RMSE.
        extra_metric_names: The keys `extra_metrics` returns (usable in `[sweep] metrics`).
        figures: Optional `(scenario, label, trajectory, plant, controller, out_dir) -> list[str]`
            writing controller-specific figures of a single run (filenames returned).
    """

    fields: dict[str, Field]
    build: Callable
    check: Callable | None = None
    extra_metrics: Callable | None = None
    extra_metric_names: tuple[str, ...] = ()
    figures: Callable | None = None


PLANTS: dict[str, PlantType] = {}
CONTROLLERS: dict[str, ControllerType] = {}
RUNNERS: dict[str, Callable] = {}


def register_plant(name: str, plant_type: PlantType):
    """Register a plant type under `name`."""
    PLANTS[name] = plant_type


def register_controller(name: str, controller_type: ControllerType):
    """Register a controller type under `name`."""
    CONTROLLERS[name] = controller_type


def register_runner(name: str):
    """Decorator registering a runner `(scenario, out_dir, progress) -> output dict`."""

    def wrap(fn):
        RUNNERS[name] = fn
        return fn

    return wrap
