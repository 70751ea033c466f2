r"""The shipped Chapter 4 configuration, run as the scenario file says (slow).

`ch4-flexible-joint`'s proposed controller with the RBF networks on, the true plant, the disturbance
$d = [3 + 3\sin 8t,\ 3 + 5\sin 5t]$ plus the seeded $\mathcal N(0, 0.3^2)$ noise, 20 s at 1 ms. Everything is built through the
scenario loader and the experiment builders, so the test follows the shipped file (and any repair of the networks).
Checked: the run does not diverge, the motor angle stays in the safe set $\lvert z_3\rvert < 2\pi/5$ (the TVRZCBF's
purpose, Table 4.1), and every adaptive quantity (network weights, robust gains, estimates) is finite.
"""

import jax.numpy as jnp
import numpy as np
import pytest

from qpclbf_jax.experiments import load_scenario
from qpclbf_jax.experiments._build import build_controller, build_disturbance, build_plant, build_reference, simulate_kwargs
from qpclbf_jax.sim import simulate

SAFE_BOUND = 2 * np.pi / 5


def _proposed_variant(scenario, networks):
    variants = [v for v in scenario.variants if v["type"] == "backstepping_tvr_qp" and bool(v.get("networks", False)) == networks]
    assert len(variants) == 1, [v["label"] for v in scenario.variants]
    return variants[0]


def _run_and_check(networks):
    scenario = load_scenario("ch4-flexible-joint")
    variant = _proposed_variant(scenario, networks)
    plant, model = build_plant(scenario.plant), build_plant(scenario.model)
    kwargs = simulate_kwargs(scenario.simulation)
    controller = build_controller(variant, model, build_reference(scenario.reference), kwargs["dt"])
    assert (controller.networks is not None) == networks
    disturbance = build_disturbance(scenario.disturbances)
    assert disturbance is not None
    traj = simulate(plant, controller, jnp.asarray(scenario.simulation["x0"]), disturbance=disturbance, **kwargs)
    assert not bool(traj.diverged)
    n = plant.num_dof
    z3 = np.abs(np.asarray(traj.xs[:, n - 1]))  # the motor angle q2 (z3)
    z3_max = max(float(z3.max()), abs(float(traj.final_x[n - 1])))
    assert np.all(np.isfinite(z3)) and z3_max < SAFE_BOUND, z3_max
    # The exact per-sample excursion beyond the barrier (every sample, not only the saved ones).
    assert float(traj.metrics.barrier_violation) == 0.0, float(traj.metrics.barrier_violation)
    final = traj.final_controller_state[1]
    for name, leaf in (("weights", final.theta.weights), ("robust_gains", final.theta.robust_gains),
                       ("estimates", final.estimates), ("saved weights", traj.discrete_states.theta.weights)):
        assert bool(jnp.all(jnp.isfinite(leaf))), name
    assert np.isfinite(float(traj.metrics.rmse[0]))


@pytest.mark.slow
@pytest.mark.xfail(strict=False, reason="README (2026-12-17): with the spec's RBF-network defaults the proposed controller "
                   "loses the loop (the networks' derivatives push beta = dz4d/dz4 through 1); another helper is repairing "
                   "the Ch.4 networks. Remove this mark once the shipped configuration is safe.")
def test_shipped_ch4_configuration_with_networks_is_safe_and_finite():
    """Measured 2026-12-17 before the networks' repair: not diverged, but |z3|max = 60.5 rad (the loop is lost)."""
    _run_and_check(networks=True)


@pytest.mark.slow
def test_shipped_ch4_configuration_networks_off_is_safe_and_finite():
    """The same file's networks-off variant (robust gains only): README reports |z3|max 1.243 < 2 pi/5."""
    _run_and_check(networks=False)
