"""Turn a validated `Scenario` into plants, controllers and `simulate` keyword arguments."""

import diffrax
import jax
import jax.numpy as jnp

from ..sim import RK4, ConstantReference, GaussianNoise, RectangularPush, SinusoidDisturbance, SinusoidReference, SumDisturbance
from ._registry import CONTROLLERS, PLANTS

SOLVER_CLASSES = {
    "rk4": RK4,
    "euler": diffrax.Euler,
    "heun": diffrax.Heun,
    "midpoint": diffrax.Midpoint,
    "tsit5": diffrax.Tsit5,
    "ralston": diffrax.Ralston,
}


def build_plant(spec: dict):
    """The plant of a `[plant]` or `[model]` table."""
    return PLANTS[spec["type"]].build(spec)


def perturb_plant(plant_spec: dict, plant, **axis_values):
    """Apply a sweep point to a plant (the plant type's `perturb`)."""
    return PLANTS[plant_spec["type"]].perturb(plant, **axis_values)


def build_reference(spec: dict):
    """The `[reference]` table."""
    if spec["type"] == "constant":
        return ConstantReference(jnp.asarray(spec["setpoint"]))
    return SinusoidReference(jnp.asarray(spec["amplitude"]), jnp.asarray(spec["angular_frequency"]),
                             jnp.asarray(spec["phase"]), jnp.asarray(spec["offset"]))


def build_controller(spec: dict, model, reference, sample_period: float):
    """One controller variant (the control period is passed as `spec["sample_period"]`)."""
    return CONTROLLERS[spec["type"]].build({**spec, "sample_period": sample_period}, model, reference)


def build_disturbance(specs: list[dict]):
    """Sum of the `[[disturbance]]` entries, or None."""
    terms = []
    for spec in specs:
        if spec["type"] == "push":
            terms.append(RectangularPush(jnp.asarray(spec["magnitude"]), spec["start"], spec["duration"]))
        elif spec["type"] == "sinusoid":
            terms.append(SinusoidDisturbance(jnp.asarray(spec["amplitude"]), jnp.asarray(spec["angular_frequency"]),
                                             jnp.asarray(spec["phase"]), jnp.asarray(spec["offset"])))
        else:
            terms.append(GaussianNoise(jax.random.PRNGKey(spec["seed"]), jnp.asarray(spec["std"]), spec["period"]))
    if not terms:
        return None
    return terms[0] if len(terms) == 1 else SumDisturbance(tuple(terms))


def simulate_kwargs(sim: dict) -> dict:
    """Keyword arguments of `simulate` from the `[simulation]` table."""
    return dict(t_final=sim["t_final"], dt=sim["dt"], solver=SOLVER_CLASSES[sim["solver"]](),
                substeps=sim["substeps"], save_every=sim["save_every"], control=sim["control"], unroll=sim["unroll"],
                checkpoint=False if sim["checkpoint"] == "none" else sim["checkpoint"],
                metrics_window=tuple(sim["metrics_window"]), divergence_bound=sim["divergence_bound"],
                lost_bound=sim.get("lost_bound"), lost_barrier_tolerance=sim.get("lost_barrier_tolerance"))
