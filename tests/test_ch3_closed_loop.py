"""Chapter 3 closed loop: QP-IRCLF on the foot-leg (Condition 1 settings, short horizon, no noise)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qpclbf_jax.controllers import QPIRCLF, QPRCLF, error_state_clf
from qpclbf_jax.estimators import KinematicKalmanFilter
from qpclbf_jax.experiments import load_scenario
from qpclbf_jax.laws import AdaptiveRobustGain, ConcurrentLearning
from qpclbf_jax.plants import FootLeg
from qpclbf_jax.sim import SinusoidReference, simulate

X0 = jnp.array([0.0, 0.0, -0.0785, 0.0, 0.0, 0.0])
PLANT = FootLeg()


def make_proposed(alpha_q=1.0, kr0=1.0, eta=1.0):
    eta_vec = eta * jnp.array([1.0, 1.0, 0.01])
    return QPIRCLF(reference=SinusoidReference(0.175, 0.5), model=FootLeg().scaled(1 / 1.4),
                   clf=error_state_clf(jnp.eye(2), alpha_q, 1), robust_gain=AdaptiveRobustGain(kr0, 1.0, 3.0, 0.1),
                   learning=ConcurrentLearning(eta_vec, eta_vec), estimator=KinematicKalmanFilter(1e-3, 100.0, 1e-4, 1e-3, lag=50),
                   u_min=-150.0, u_max=150.0, slack_weight=10.0, bound_slack_weight=1.0, dt=1e-3)


@pytest.fixture(scope="module")
def trajectory():
    return simulate(PLANT, make_proposed(), X0, t_final=3.0, dt=1e-3, save_every=10)


def test_mass_matrix_spd_along_the_trajectory(trajectory):
    M = jax.jit(jax.vmap(lambda x: PLANT.mass_matrix(x[:3])))(trajectory.xs)
    np.testing.assert_allclose(np.asarray(M), np.asarray(jnp.swapaxes(M, 1, 2)), atol=0)
    assert float(jnp.min(jnp.linalg.eigvalsh(M))) > 0
    assert not bool(trajectory.diverged)


def test_robust_gain_bounded_and_non_decreasing(trajectory):
    kr = np.asarray(trajectory.discrete_states.robust_gain)
    assert np.all(kr <= 3.0 * np.sqrt(1.1)) and np.all(np.diff(kr) >= 0) and kr[-1] > 1.0


def test_learning_records_and_tracks(trajectory):
    final = trajectory.final_controller_state[1]
    assert int(final.stack.count) >= 3 and int(final.stack.rank()) == 3
    e = np.abs(np.asarray(trajectory.diagnostics.tracking_error[:, 0]))
    assert e[-50:].max() < 0.5 * e[:10].max() + 0.02  # the tracking error decays from the 0.0785 rad offset
    F = np.asarray(jax.vmap(PLANT.spring_forces)(trajectory.xs[:, :3], trajectory.xs[:, 3:]))
    assert F[np.asarray(trajectory.ts) > 0.5].min() > 0  # the foot stays on the ground


def test_bad_construction_names_the_field():
    with pytest.raises(ValueError, match="u_min"):
        eqx.tree_at(lambda c: c.u_min, make_proposed(), jnp.zeros(2)).__check_init__()
    with pytest.raises(ValueError, match="eta_instant"):
        QPIRCLF(**{**{f: getattr(make_proposed(), f) for f in ("reference", "model", "clf", "robust_gain", "estimator")},
                   "learning": ConcurrentLearning(jnp.ones(2), jnp.ones(3)), "u_min": -1.0, "u_max": 1.0})
    with pytest.raises(ValueError, match="model"):
        QPRCLF(reference=SinusoidReference(), model=None, clf=error_state_clf(jnp.eye(2), 1.0, 1),
               estimator=KinematicKalmanFilter(1e-3), u_min=-1.0, u_max=1.0)


def test_ch3_scenarios_parse_and_reject_bad_fields(tmp_path):
    for name in ("ch3-c1-foot-leg", "ch3-c2-foot-leg-push", "ch3-c3-crane", "ch3-c4-crane-push", "ch3-sweep-foot-leg"):
        scenario = load_scenario(name)
        types = [v["type"] for v in scenario.variants]
        assert {"qp_irclf", "adaptive_qp_rclf", "qp_rclf"} <= set(types) and scenario.proposals
        # The proposed controller records with the prediction-error rule; C1/C2 keep the literal rule as a second variant.
        assert scenario.variants[0]["recording"] == "prediction_error"
        literal = [v for v in scenario.variants if v["type"] == "qp_irclf" and v["recording"] == "novelty"]
        assert len(literal) == (1 if "foot-leg" in name and "sweep" not in name else 0)
    from pathlib import Path

    text = Path(load_scenario("ch3-c1-foot-leg").source).read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("Kr_init = 1.0", "Kr_init = 5.0"))
    with pytest.raises(ValueError, match="Kr_init"):
        load_scenario(bad)


@pytest.mark.slow
def test_condition_1_cost_gradients_match_finite_differences():
    """∂J/∂(α_Q, K_r0, η) by reverse mode through simulate vs central differences (Condition 1, 0.3 s)."""

    @jax.jit
    def cost(p):
        traj = simulate(PLANT, make_proposed(p[0], p[1], p[2]), X0, t_final=0.3, dt=1e-3, save_every=300)
        m = traj.metrics
        return jnp.sum(m.rmse**2) + jnp.sum(m.rmse_rate**2) + 1e-6 * jnp.sum(m.rms_u**2) + traj.final_controller_state[1].robust_gain

    p0 = jnp.array([1.0, 1.0, 1.0])
    grad = np.asarray(jax.jit(jax.grad(cost))(p0))
    h = 1e-5
    fd = np.array([(float(cost(p0.at[i].add(h))) - float(cost(p0.at[i].add(-h)))) / (2 * h) for i in range(3)])
    assert np.all(np.abs(grad) > 0)
    np.testing.assert_allclose(grad, fd, rtol=1e-4, atol=1e-9)
