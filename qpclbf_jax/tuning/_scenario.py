"""Closed-loop objectives built from a scenario file: gains × a batch of uncertain plants → one cost."""

import itertools
from collections.abc import Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..sim import simulate
from ._objectives import ClosedLoopCost, aggregate


def product_batch(axes: Mapping[str, list[float]]) -> dict[str, np.ndarray]:
    """The Cartesian product of `axes` as a batch: name → 1-D array, one entry per member (row-major)."""
    names = list(axes)
    combos = list(itertools.product(*(list(np.asarray(axes[n], float).ravel()) for n in names)))
    return {n: np.asarray([c[i] for c in combos]) for i, n in enumerate(names)}


def _variant(scenario, variant):
    labels = [v["label"] for v in scenario.variants]
    if isinstance(variant, int):
        if not 0 <= variant < len(labels):
            raise ValueError(f"scenario_cell_cost: `variant` index must be in [0, {len(labels)}), got {variant}.")
        return scenario.variants[variant]
    if variant not in labels:
        raise ValueError(f"scenario_cell_cost: `variant` must be one of {labels}, got {variant!r}.")
    return scenario.variants[labels.index(variant)]


def scenario_cell_cost(scenario, *, variant: str | int = 0, cost: ClosedLoopCost | None = None,
                       t_final: float | None = None, save_every: int | None = None, checkpoint: str | None = None,
                       ) -> Callable[[Mapping[str, Array], Mapping[str, Array]], Float[Array, ""]]:
    """The cost of one closed-loop run of a scenario variant, as a function of gains and an uncertainty point.

    Args:
        scenario: A `Scenario` (`qpclbf_jax.experiments.load_scenario`).
        variant: The variant's label or index.
        cost: The `ClosedLoopCost` (default: RMSEx only).
        t_final: Override of the scenario's horizon (shorter runs for tuning); must be a whole
            number of `save_every` periods.
        save_every: Override of the scenario's `save_every` (the saved-sample cost terms use it).
        checkpoint: Override of the scenario's `[simulation] checkpoint` (`"none"`, `"block"` or
            `"step"`: the rematerialisation of reverse mode; `"step"` is the fastest gradient on CPU).

    Returns:
        `cell(gains, point) -> J`: `gains` are controller fields (e.g. `gamma`, `robust_gain`,
        `barrier_gain`), `point` the scenario's sweep-style axes (`delta_theta`, `delta_b`,
        `disturbance.0.magnitude`, ...). Pure and differentiable in both.

    Raises:
        ValueError: For an unknown variant, or a gain that is not a field of the variant's controller.
    """
    from ..experiments._build import (
        build_controller,
        build_disturbance,
        build_plant,
        build_reference,
        perturb_plant,
        simulate_kwargs,
    )
    from ..experiments._registry import CONTROLLERS
    from ..experiments._run import _split_point

    spec = _variant(scenario, variant)
    cost = ClosedLoopCost() if cost is None else cost
    sim = dict(scenario.simulation)
    if t_final is not None:
        sim["t_final"] = float(t_final)
        sim["metrics_window"] = [min(sim["metrics_window"][0], float(t_final)), float(t_final)]
    if save_every is not None:
        sim["save_every"] = int(save_every)
    if checkpoint is not None:
        if checkpoint not in ("none", "block", "step"):
            raise ValueError(f"scenario_cell_cost: `checkpoint` must be 'none', 'block' or 'step', got {checkpoint!r}.")
        sim["checkpoint"] = checkpoint
    kwargs = simulate_kwargs(sim)
    plant0, model = build_plant(scenario.plant), build_plant(scenario.model)
    reference = build_reference(scenario.reference)
    x0 = jnp.asarray(sim["x0"])
    fields = set(CONTROLLERS[spec["type"]].fields)

    def cell(gains, point):
        unknown = sorted(set(gains) - fields)
        if unknown:
            raise ValueError(f"scenario_cell_cost: gain {unknown[0]!r} is not a field of controller type "
                             f"{spec['type']!r}; expected one of {sorted(fields)}.")
        plant_axes, controller_axes, disturbance_axes = _split_point(dict(point))
        plant = perturb_plant(scenario.plant, plant0, **plant_axes) if plant_axes else plant0
        controller = build_controller({**spec, **controller_axes, **gains}, model, reference, sim["dt"])
        specs = [dict(d) for d in scenario.disturbances]
        for (index, name), value in disturbance_axes.items():
            specs[int(index)][name] = value
        traj = simulate(plant, controller, x0, disturbance=build_disturbance(specs), **kwargs)
        return cost(traj, plant)

    return cell


def batch_objective(cell: Callable, batch: Mapping[str, Float[Array, " b"]], *, how: str = "mean",
                    temperature: float = 0.05) -> Callable[[Mapping[str, Array]], Float[Array, ""]]:
    """Robust (mean) or worst-case (max / softmax) objective of `cell` over a batch of uncertainty points.

    Args:
        cell: `cell(gains, point) -> J` (e.g. from `scenario_cell_cost`).
        batch: Point name → 1-D array, equal lengths: one entry per batch member (e.g. `product_batch`).
        how: See `aggregate`.
        temperature: See `aggregate`.

    Returns:
        `objective(gains) -> J`: the whole batch is one `jax.vmap`.

    Raises:
        ValueError: For an empty batch or arrays of different lengths.
    """
    arrays = {k: jnp.asarray(v) for k, v in batch.items()}
    sizes = {int(v.shape[0]) if v.ndim == 1 else -1 for v in arrays.values()}
    if not arrays or len(sizes) != 1 or -1 in sizes or 0 in sizes:
        raise ValueError(f"batch_objective: `batch` must map names to non-empty 1-D arrays of one length, got shapes "
                         f"{ {k: v.shape for k, v in arrays.items()} }.")

    def objective(gains):
        costs = jax.vmap(lambda point: cell(gains, point))(arrays)
        return aggregate(costs, how, temperature)

    return objective


def batch_size(batch: Mapping[str, Float[Array, " b"]]) -> int:
    """Number of members of a batch."""
    return int(np.asarray(next(iter(batch.values()))).shape[0])

