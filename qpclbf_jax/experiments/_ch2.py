"""Chapter 2 registrations: the pendulum (2.86) and the Chapter 2 controllers."""

import jax.numpy as jnp

from ..certificates import rapid_exponential_clf
from ..controllers import QPCLBF, QPCLF
from ..plants import InvertedPendulum
from ._registry import ControllerType, Field, PlantType, fail, register_controller, register_plant

register_plant("pendulum", PlantType(
    fields={"theta": Field("vector", [1.0, -1.0], length=2, doc="coefficients of [sin x1, x2|x2|]"),
            "b": Field("number", 1.0, nonzero=True, doc="control coefficient")},
    build=lambda spec: InvertedPendulum(theta=jnp.asarray(spec["theta"]), b=spec["b"]),
    state_dim=2,
    perturb=lambda plant, delta_theta=0.0, delta_b=0.0: plant.perturbed(delta_theta, delta_b),
    sweep_axes={"delta_theta": -1.0, "delta_b": -1.0},
))

OUTER_LAYER_FIELDS = {
    "gamma": Field("number", 2.0, positive=True, doc="RES-CLF gamma (an inverse rate, spec §9 #2)"),
    "Q": Field("spd", [[1.0, 0.0], [0.0, 1.0]], length=2, doc="CARE weight"),
    "robust_gain": Field("number", 0.0, nonnegative=True, doc="K_r of (2.38)"),
    "slack_weight": Field("number", 100.0, positive=True, doc="l of (2.40)"),
    "u_max": Field("number", 3.0, positive=True, doc="torque bound"),
    "b0": Field("number", 1.0, nonzero=True, doc="nominal control coefficient"),
}
BARRIER_FIELDS = {
    "barrier_gain": Field("number", 100.0, positive=True, doc="alpha_41 = alpha_42 = beta"),
    "v_min": Field("number", -1.0),
    "v_max": Field("number", 1.0),
}


def _check_velocity_bounds(where, spec):
    if not spec["v_max"] > spec["v_min"]:
        fail(f"{where}.v_max", f"expected v_max > v_min = {spec['v_min']}, got {spec['v_max']}")


def _outer(spec, model, reference):
    return dict(reference=reference, model=model, clf=rapid_exponential_clf(jnp.asarray(spec["Q"]), spec["gamma"]),
                robust_gain=spec["robust_gain"], slack_weight=spec["slack_weight"], u_max=spec["u_max"], b0=spec["b0"])


register_controller("qp_clf", ControllerType(
    fields=OUTER_LAYER_FIELDS,
    build=lambda spec, model, reference: QPCLF(**_outer(spec, model, reference)),
))
register_controller("qp_clbf", ControllerType(
    fields={**OUTER_LAYER_FIELDS, **BARRIER_FIELDS},
    build=lambda spec, model, reference: QPCLBF(**_outer(spec, model, reference), barrier_gain=spec["barrier_gain"],
                                                v_min=spec["v_min"], v_max=spec["v_max"]),
    check=_check_velocity_bounds,
))
