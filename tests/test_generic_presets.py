"""The thesis's controllers built through the generic QPController reproduce the specialised classes."""

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

from qpclbf_jax import simulate
from qpclbf_jax.certificates import quadratic_clf, rapid_exponential_clf
from qpclbf_jax.controllers import (
    FCLQPCLBF,
    QPARCLF,
    QPCLF,
    QPController,
    fcl_qp_clbf,
    qp_arclf,
    qp_clf,
    theta_from_estimates,
)
from qpclbf_jax.estimators import KinematicKalmanFilter
from qpclbf_jax.laws import FilteredConcurrentLearning
from qpclbf_jax.plants import InvertedPendulum, MassDamper
from qpclbf_jax.sim import SinusoidReference

# E2.2 (e2.2-arclf-surface.toml): gamma = 2, Q = I, l = 100, u_max = 3, b0 = 1, K_r = 1.2, eta = 1, theta0 = theta_nom.
E22 = dict(reference=SinusoidReference(0.5, 1.0), model=InvertedPendulum(), clf=rapid_exponential_clf(jnp.eye(2), 2.0),
           robust_gain=1.2, slack_weight=100.0, u_max=3.0)
ARCLF = dict(E22, eta_a=1.0, eta_b=1.0, theta0=jnp.array([1.0, -1.0]))


def _flat(tree):
    return jax.flatten_util.ravel_pytree(tree)[0]


def _assert_same_run(plant, specialised, generic, x0, t_final):
    a = simulate(plant, specialised, x0, t_final=t_final, dt=1e-3)
    b = simulate(plant, generic, x0, t_final=t_final, dt=1e-3)
    assert isinstance(generic, QPController)
    np.testing.assert_allclose(b.xs, a.xs, rtol=0, atol=1e-10)
    np.testing.assert_allclose(b.us, a.us, rtol=0, atol=1e-10)
    np.testing.assert_allclose(_flat(b.controller_states), _flat(a.controller_states), rtol=0, atol=1e-10)
    np.testing.assert_array_equal(b.diagnostics.qp_status, a.diagnostics.qp_status)
    np.testing.assert_allclose(b.diagnostics.slack, a.diagnostics.slack, rtol=0, atol=1e-10)
    np.testing.assert_allclose(b.metrics.rmse, a.metrics.rmse, rtol=0, atol=1e-10)
    return a


def test_qp_clf_preset_reproduces_qpclf_on_an_e22_cell():
    # A cell where the CLF slack is active, so the slack branch of the QP is exercised.
    tr = _assert_same_run(InvertedPendulum().perturbed(0.3, -0.4), QPCLF(**E22), qp_clf(**E22), jnp.array([1.5, 0.0]), 2.0)
    print("max |u|", float(jnp.max(jnp.abs(tr.us))), "max slack", float(jnp.max(tr.diagnostics.slack)))
    assert float(jnp.max(tr.diagnostics.slack)) > 1e-6


def test_qp_arclf_preset_reproduces_qparclf_on_the_e22_nominal_cell():
    _assert_same_run(InvertedPendulum(), QPARCLF(**ARCLF), qp_arclf(**ARCLF), jnp.zeros(2), 2.0)


def test_qp_arclf_preset_reproduces_qparclf_on_a_perturbed_e22_cell():
    _assert_same_run(InvertedPendulum().perturbed(-0.5, 0.5), QPARCLF(**ARCLF), qp_arclf(**ARCLF), jnp.zeros(2), 2.0)


@pytest.mark.slow
def test_qp_arclf_preset_reproduces_qparclf_in_smoother_mode():
    opts = dict(ARCLF, derivative="smoother", smoother=KinematicKalmanFilter(1e-3, 10.0, 1e-3, 1e-3, lag=20))
    _assert_same_run(InvertedPendulum().perturbed(0.3, -0.2), QPARCLF(**opts), qp_arclf(**opts), jnp.zeros(2), 3.0)


# Ch.5 Case 1 (ch5-case1-mass-damper.toml) at a short horizon.
CASE1 = dict(reference=SinusoidReference([1.0], [1.0]), model=MassDamper(), clf=quadratic_clf(jnp.eye(1), 1.0),
             law=FilteredConcurrentLearning(gamma=jnp.eye(4), filter_constant=2.0, capacity=10, threshold=0.05),
             theta0=theta_from_estimates(jnp.array([1.5, 1.5, 1.5]), jnp.asarray(1.5)), u_max=20.0)


@pytest.mark.slow  # slow: ~25 s; the QP-CLF and QP-ARCLF presets stay in the fast suite
def test_fcl_qp_clbf_preset_reproduces_fclqpclbf_case1():
    tr = _assert_same_run(MassDamper(), FCLQPCLBF(**CASE1), fcl_qp_clbf(**CASE1), jnp.array([0.5]), 2.0)
    assert int(tr.final_controller_state[1].count) >= 2  # the stack records: the FCL term acts


@pytest.mark.slow
def test_fcl_qp_clbf_preset_reproduces_fclqpclbf_with_barriers():
    # Case 2's eZCBF rows (exponential Barriers of relative degree n on the certainty-equivalent model).
    opts = dict(CASE1, enforce_barriers=True, barrier_lower=-0.7, barrier_upper=0.7, barrier_gains=jnp.array([10.0]))
    _assert_same_run(MassDamper(), FCLQPCLBF(**opts), fcl_qp_clbf(**opts), jnp.array([0.5]), 3.0)
