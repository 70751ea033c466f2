"""Chapter 3 with more than one actuated coordinate: the hoisting crane (n_a = 2) and its QP-IRCLF run."""

import pytest

import jax
import jax.numpy as jnp
import numpy as np

from qpclbf_jax.experiments._build import build_controller, build_plant, build_reference
from qpclbf_jax.experiments._ch3 import coordinate_metrics
from qpclbf_jax.experiments._schema import load_scenario
from qpclbf_jax.plants import HoistingCrane
from qpclbf_jax.sim import simulate


def test_hoisting_crane_regressor_matches_its_active_rows():
    # Y(q, qdot, qddot) theta must equal the row-wise active drift (3.6) the generic layer derives from M and V.
    plant = HoistingCrane(payload_mass=2.5, hoist_mass=0.7)
    keys = jax.random.split(jax.random.PRNGKey(3), 3)
    q = jnp.array([0.4, -0.2, 1.3]) + 0.1 * jax.random.normal(keys[0], (3,))
    qd, qdd = jax.random.normal(keys[1], (3,)), jax.random.normal(keys[2], (3,))
    assert plant.num_active == 2 and plant.regressor(q, qd, qdd).shape == (2, 2)
    np.testing.assert_allclose(plant.regressor(q, qd, qdd) @ plant.parameters(), plant.active_drift(q, qd, qdd), rtol=1e-12)
    m, M, mh = 2.5, 10.0, 0.7
    np.testing.assert_allclose(plant.control_map(q), [1 / (M + m), 1 / (m + mh)], rtol=1e-12)


@pytest.mark.slow  # slow: ~30 s; CI's quick reproduction runs the hoisting-crane scenario end to end
def test_hoisting_crane_qp_irclf_tracks_both_active_coordinates():
    scenario = load_scenario("ch3-hoisting-crane-two-inputs")
    plant, model = build_plant(scenario.plant), build_plant(scenario.model)
    reference = build_reference(scenario.reference)
    controller = build_controller(scenario.variants[0], model, reference, 1e-3)
    traj = simulate(plant, controller, jnp.asarray(scenario.simulation["x0"]), t_final=3.0, dt=1e-3, save_every=10)
    assert traj.us.shape[-1] == 2 and np.ptp(np.asarray(traj.us)[:, 1]) > 1.0  # both inputs act
    V = np.asarray(traj.diagnostics.lyapunov)
    assert V[-1] < 0.1 * V[0], (V[0], V[-1])  # the CLF of the 4-dim error state falls by 10x in 3 s
    m = coordinate_metrics(plant, traj)
    e = np.abs(np.asarray(traj.diagnostics.tracking_error))
    late = np.asarray(traj.ts) >= 1.5
    np.testing.assert_allclose([m["tail_error_a1"], m["tail_error_a2"]], e[late].max(axis=0))
    assert m["l_min"] > 0.5
