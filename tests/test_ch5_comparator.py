"""The spec's non-adaptive Ch.5 comparator (§9 [P]): the FCL QP-CLBF with its estimate held at the initial guess."""

import pytest

import jax.numpy as jnp
import numpy as np

from qpclbf_jax.experiments._build import build_plant, build_reference
from qpclbf_jax.experiments._ch5 import HeldEstimate, _build_controller, comparator_claims
from qpclbf_jax.experiments._schema import load_scenario
from qpclbf_jax.sim import simulate


@pytest.mark.slow  # slow: ~22 s; CI's quick reproduction runs the comparator in Cases 1-2
def test_comparator_variant_builds_and_holds_its_estimate():
    for name in ("ch5-case1-mass-damper", "ch5-case2-mass-damper-barriers"):
        scenario = load_scenario(name)
        assert any(v["type"] == "held_estimate_qp_clbf" for v in scenario.variants), name
    scenario = load_scenario("ch5-case1-mass-damper")
    plant, model = build_plant(scenario.plant), build_plant(scenario.model)
    reference = build_reference(scenario.reference)
    fcl_spec, held_spec = scenario.variants[0], next(v for v in scenario.variants if v["type"] == "held_estimate_qp_clbf")
    held = _build_controller(held_spec, model, reference, 1e-3)
    assert isinstance(held, HeldEstimate)
    x0 = jnp.asarray(scenario.simulation["x0"])
    runs = {k: simulate(plant, _build_controller(spec, model, reference, 1e-3), x0, t_final=2.0, dt=1e-3, save_every=10)
            for k, spec in (("fcl", fcl_spec), ("held", held_spec))}
    theta0 = np.asarray(held.controller.theta0)
    held_theta = np.asarray(runs["held"].controller_states.theta_hat)
    assert np.array_equal(held_theta, np.broadcast_to(theta0, held_theta.shape))
    # The same QP with adaptation on moves its estimate, so the test can tell the two apart.
    assert np.max(np.abs(np.asarray(runs["fcl"].controller_states.theta_hat) - theta0)) > 1e-2
    out = {"results": {"FCL": {"param_error_final": 0.1, "control": "zoh", "tracking_rms_last_10s": 0.01, "tracking_rms": 0.1},
                       "held": {"estimate_change": float(np.max(np.abs(held_theta - theta0))), "param_error_held": 0.9,
                                "control": "zoh", "tracking_rms_last_10s": 0.3, "tracking_rms": 0.4}}}
    claims = comparator_claims(False)(scenario, out)
    assert [c["held"] for c in claims] == [True, True] and claims[0]["kind"] == "construction"
    out["results"]["held"]["tracking_rms_last_10s"] = 0.001  # the finding can fail
    assert comparator_claims(False)(scenario, out)[1]["held"] is False
