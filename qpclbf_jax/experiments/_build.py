"""Turn a validated `Scenario` into plants, controllers and `simulate` keyword arguments."""

import diffrax
import jax
import jax.numpy as jnp

from ..certificates import rapid_exponential_clf
from ..controllers import QPCLBF, QPCLF
from ..plants import InvertedPendulum
from ..sim import RK4, GaussianNoise, RectangularPush, SinusoidDisturbance, SinusoidReference, SumDisturbance

SOLVER_CLASSES = {
    "rk4": RK4,
    "euler": diffrax.Euler,
    "heun": diffrax.Heun,
    "midpoint": diffrax.Midpoint,
    "tsit5": diffrax.Tsit5,
    "ralston": diffrax.Ralston,
}


def build_plant(spec: dict) -> InvertedPendulum:
    """The plant of a `[plant]` or `[model]` table."""
    return InvertedPendulum(theta=jnp.asarray(spec["theta"]), b=spec["b"])


def build_reference(spec: dict) -> SinusoidReference:
    """The `[reference]` table."""
    return SinusoidReference(spec["amplitude"], spec["angular_frequency"], spec["phase"], spec["offset"])


def build_controller(spec: dict, model, reference):
    """One controller variant."""
    clf = rapid_exponential_clf(jnp.asarray(spec["Q"]), spec["gamma"])
    common = dict(reference=reference, model=model, clf=clf, robust_gain=spec["robust_gain"],
                  slack_weight=spec["slack_weight"], u_max=spec["u_max"], b0=spec["b0"])
    if spec["type"] == "qp_clf":
        return QPCLF(**common)
    if spec["type"] == "qp_clbf":
        return QPCLBF(**common, barrier_gain=spec["barrier_gain"], v_min=spec["v_min"], v_max=spec["v_max"])
    raise ValueError(f"controller type {spec['type']!r} is not implemented")


def build_disturbance(specs: list[dict]):
    """Sum of the `[[disturbance]]` entries, or None."""
    terms = []
    for spec in specs:
        if spec["type"] == "push":
            terms.append(RectangularPush(spec["magnitude"], spec["start"], spec["duration"]))
        elif spec["type"] == "sinusoid":
            terms.append(SinusoidDisturbance(spec["amplitude"], spec["angular_frequency"], spec["phase"], spec["offset"]))
        else:
            terms.append(GaussianNoise(jax.random.PRNGKey(spec["seed"]), spec["std"], spec["period"]))
    if not terms:
        return None
    return terms[0] if len(terms) == 1 else SumDisturbance(tuple(terms))


def simulate_kwargs(sim: dict) -> dict:
    """Keyword arguments of `simulate` from the `[simulation]` table."""
    return dict(t_final=sim["t_final"], dt=sim["dt"], solver=SOLVER_CLASSES[sim["solver"]](),
                substeps=sim["substeps"], save_every=sim["save_every"],
                metrics_window=tuple(sim["metrics_window"]), divergence_bound=sim["divergence_bound"])
