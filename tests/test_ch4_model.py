"""Chapter 4: plant, strict-feedback form, last-step coefficient, baseline coordinates, laws and validation (fast, no closed
loop)."""

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tomllib

from qpclbf_jax.certificates import rapid_exponential_clf
from qpclbf_jax.controllers._backstepping import BacksteppingTVRQP, StrictFeedbackModel, kernel_barrier_gain, to_x, to_z
from qpclbf_jax.controllers._qp_clbf_fl import linearising_coordinates
from qpclbf_jax.estimators import KinematicKalmanFilter
from qpclbf_jax.experiments._schema import load_scenario, parse_scenario
from qpclbf_jax.plants._flexible_joint import DoubleFlexibleJoint, FlexibleJoint
from qpclbf_jax.plants._underactuated import AbstractUnderactuatedPlant
from qpclbf_jax.sim import SinusoidReference


def _controller(plant, gains=20.0, networks=None, num_gains=None, **kw):
    m = 2 * plant.num_dof
    num_gains = m - 1 if num_gains is None else num_gains
    return BacksteppingTVRQP(
        reference=SinusoidReference(jnp.pi / 4, 2.0),
        model=StrictFeedbackModel(plant),
        networks=networks,
        estimator=KinematicKalmanFilter(1e-3, 100.0, 1e-4, 1e-3, lag=1),
        gains=jnp.full(num_gains, gains),
        clf_rate=2 * gains,
        widths=jnp.ones(m),
        gain_rates=jnp.full(m, 5.0),
        gain_leakage=jnp.full(m, 0.01),
        **kw,
    )


def test_flexible_joint_matches_4_117_and_euler_lagrange():
    plant = FlexibleJoint(inertias=(1.3, 0.7), stiffness=(12.0,), gravity_torque=5.0)
    q, qdot, u, d = jnp.array([0.3, -0.4]), jnp.array([0.5, 1.1]), jnp.array([2.0]), jnp.array([0.1, -0.2])
    qddot = plant.accelerations(q, qdot, u, d)
    expected = jnp.array([(d[0] - 5.0 * jnp.sin(q[0]) - 12.0 * (q[0] - q[1])) / 1.3, (u[0] + d[1] + 12.0 * (q[0] - q[1])) / 0.7])
    np.testing.assert_allclose(qddot, expected, rtol=1e-12)
    # The diagonal shortcut agrees with the generic Euler-Lagrange derivation (Christoffel C, M^-1).
    np.testing.assert_allclose(qddot, AbstractUnderactuatedPlant.accelerations(plant, q, qdot, u, d), rtol=1e-12)
    x = jnp.array([0.2, -0.1, 0.3, 0.4])
    np.testing.assert_allclose(to_x(to_z(x)), x)
    np.testing.assert_allclose(to_z(x), [0.2, 0.3, -0.1, 0.4])


def test_known_functions_and_beta_flexible_joint():
    """(4.118) and spec §3.3: beta = 1 - K/I without networks; b_eff = K/(I J)."""
    plant = FlexibleJoint(inertias=(1.0, 1.0), stiffness=(15.0,), gravity_torque=9.81)
    model = StrictFeedbackModel(plant)
    z = jnp.array([0.3, 0.2, -0.1, 0.5])
    fk = model.known_functions(z)
    np.testing.assert_allclose(fk[0], -(9.81 * jnp.sin(0.3) + 15.0 * (0.3 + 0.1)) - (-0.1), rtol=1e-12)
    np.testing.assert_allclose(fk[1], 15.0 * (0.3 + 0.1), rtol=1e-12)
    ctrl = _controller(plant, enforce_barriers=False)
    _, st = ctrl.init(jnp.asarray(0.0), to_x(z))

    def run(t, z):
        _, v, _, _, errors, ex = ctrl.evaluate(t, z, st.theta, ctrl.cl_moments(st.stacks), 0.0)
        return v, jnp.stack(errors), {"beta": ex["beta"], "b_eff": ex["b_eff"]}

    v, errors, ex = jax.jit(run)(jnp.asarray(0.4), z)
    np.testing.assert_allclose(ex["beta"], 1.0 - 15.0, rtol=1e-10)
    np.testing.assert_allclose(ex["b_eff"], 15.0, rtol=1e-10)
    # TVRCLF PWMNC closed form (spec §5): unconstrained QP gives v = -lambda/2 e_2n - k_r,2n tanh(e_2n/a) (k_r = 0 here).
    np.testing.assert_allclose(v, -0.5 * 40.0 * errors[-1], rtol=1e-6)


def test_e1_dynamics_and_virtual_inputs_for_n3():
    """(4.12): de1/dt = -k1 e1 + e2 - kr1 tanh(e1/a1) along the true (nominal) field, for the n = 3 chain."""
    plant = DoubleFlexibleJoint()
    ctrl = _controller(plant, gains=5.0, enforce_barriers=False)
    z = jnp.array([0.3, 0.2, 0.25, -0.1, 0.1, 0.4])
    _, st = ctrl.init(jnp.asarray(0.0), to_x(z))
    th = st.theta
    moments = ctrl.cl_moments(st.stacks)
    fns, errors_upto = ctrl.virtual_input_functions(moments)
    assert len(fns) == 6
    t = jnp.asarray(0.7)
    errors = jax.jit(lambda z, t: jnp.stack(errors_upto(6)(z, t, th)))(z, t)
    zdot = ctrl.model.nominal_field(z, jnp.asarray(0.0))
    e1_dot = zdot[0] - jax.jvp(lambda s: ctrl.reference.value(s)[0], (t,), (1.0,))[1]
    np.testing.assert_allclose(e1_dot, -5.0 * errors[0] + errors[1], rtol=1e-10)
    # Even step 2 (4.16) with exact model, no disturbance, no networks: de2/dt = -k2 e2 + e3 - kr2 tanh (kr = 0).
    def e2(z, t, th):
        return z[1] - fns[1](z, t, th)

    rates = ctrl._laws(z, t, th, [errors[0]], moments, 1)
    e2_dot = jax.jvp(e2, (z, t, th), (zdot, jnp.ones_like(t), rates))[1]
    np.testing.assert_allclose(e2_dot, -5.0 * errors[1] + errors[2], rtol=1e-9)


def test_linearising_coordinates_match_spong_closed_form():
    """Spec §12: y3, y4 and ydot4 = a + b u for the flexible joint, from the AD construction."""
    I, J, mgl, K = 1.2, 0.8, 7.0, 13.0
    model = StrictFeedbackModel(FlexibleJoint(inertias=(I, J), stiffness=(K,), gravity_torque=mgl))
    z = jnp.array([0.4, -0.3, 0.1, 0.7])
    y, a, b = linearising_coordinates(model, z)
    q1, q1d, q2, q2d = z
    np.testing.assert_allclose(y[2], -mgl / I * jnp.sin(q1) - K / I * (q1 - q2), rtol=1e-12)
    np.testing.assert_allclose(y[3], -mgl / I * jnp.cos(q1) * q1d - K / I * (q1d - q2d), rtol=1e-12)
    a_ref = mgl / I * jnp.sin(q1) * (q1d**2 + mgl / I * jnp.cos(q1) + K / I) + K / I * (q1 - q2) * (
        K / I + K / J + mgl / I * jnp.cos(q1)
    )
    np.testing.assert_allclose(a, a_ref, rtol=1e-10)
    np.testing.assert_allclose(b, K / (I * J), rtol=1e-12)


def test_res_clf_of_the_baseline_solves_the_scaled_care():
    """Spec §12 check: F'P_e + P_e F - P_e G G' P_e / e + D_e Q D_e / e = 0 and the eigenvalues of P."""
    clf = rapid_exponential_clf(jnp.eye(4), 0.1)
    np.testing.assert_allclose(np.linalg.eigvalsh(np.asarray(clf.P)), [0.587, 1.008, 2.978, 21.50], rtol=2e-3)
    F, G, Pe, De = clf.F, jnp.reshape(clf.G, (4, 1)), clf.P_gamma, clf.D_gamma
    res = F.T @ Pe + Pe @ F - Pe @ G @ G.T @ Pe / 0.1 + De @ De / 0.1
    assert float(jnp.max(jnp.abs(res))) < 1e-7 * float(jnp.max(jnp.abs(Pe)))


def test_kernel_barrier_gain_4_63():
    np.testing.assert_allclose(kernel_barrier_gain(0.0, 2.0, 0.05), 0.0)
    np.testing.assert_allclose(kernel_barrier_gain(0.05, 2.0, 0.05), 2.0 * (1 - np.exp(-0.5)), rtol=1e-12)
    assert float(kernel_barrier_gain(1.0, 2.0, 0.05)) == pytest.approx(2.0)


def test_gain_step_never_passes_the_projection_bound():
    """(4.46) at the samples: from any k_r in [0, bound] and any e, the step stays in [0, k_max sqrt(1+nu)]."""
    ctrl = _controller(FlexibleJoint())
    bound = float(ctrl.gain_ultimate_bound)
    rng = np.random.default_rng(0)
    gains = jnp.asarray(rng.uniform(0.0, bound, (2000, 4)))
    errors = jnp.asarray(rng.normal(0.0, 1.0, (2000, 4)) * 10.0 ** rng.uniform(-3, 4, (2000, 4)))
    new = jax.vmap(ctrl.gain_step)(gains, errors)
    assert float(new.max()) <= bound * (1 + 1e-12)
    assert float(new.min()) >= 0.0
    # and it is the forward-Euler step of (4.46) wherever that one stays below k_r,max
    small = jnp.asarray([[1.0, 2.0, 3.0, 4.0]])
    e = jnp.asarray([[0.1, -0.2, 0.3, 0.0]])
    y = e * jnp.tanh(e)
    np.testing.assert_allclose(jax.vmap(ctrl.gain_step)(small, e), small + 1e-3 * 5.0 * (y - 0.01 * small), rtol=1e-12)


def test_validation_names_the_field():
    with pytest.raises(ValueError, match="gains must have shape"):
        _controller(FlexibleJoint(), num_gains=2)
    with pytest.raises(ValueError, match="alpha_hdot"):
        _controller(FlexibleJoint(), alpha_hdot=5.0, alpha_h=100.0)
    with pytest.raises(ValueError, match="stiffness"):
        FlexibleJoint(stiffness=(-1.0,))
    with pytest.raises(ValueError, match="inertias must have shape"):
        FlexibleJoint(inertias=(1.0, 1.0, 1.0))


def test_scenarios_parse_and_reject_bad_fields():
    sc = load_scenario("ch4-flexible-joint")
    assert [v["type"] for v in sc.variants].count("backstepping_tvr_qp") >= 1
    assert "noise" in sc.proposals
    load_scenario("ch4-sweep-flexible-joint")
    data = tomllib.loads(pathlib.Path(sc.source).read_text())
    data["controller"]["alpha_h"] = 500.0
    with pytest.raises(ValueError, match="controller.alpha_h"):
        parse_scenario(data)
    data["controller"]["alpha_h"] = 100.0
    data["controller"]["Kb0"] = -1.0
    with pytest.raises(ValueError, match="controller.Kb0"):
        parse_scenario(data)
