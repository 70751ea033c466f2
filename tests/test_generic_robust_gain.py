"""The projection-adapted robust gain as a layer of the generic QPController (`RobustGainAdaptation`)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qpclbf_jax import simulate
from qpclbf_jax.certificates import TrackingCLF
from qpclbf_jax.controllers import QPIRCLF, QPController, RobustGainAdaptation, error_state_clf
from qpclbf_jax.estimators import KinematicKalmanFilter
from qpclbf_jax.laws import AdaptiveRobustGain, ConcurrentLearning
from qpclbf_jax.plants import ControlAffinePlant, FootLeg
from qpclbf_jax.sim import ConstantReference, RectangularPush, SinusoidReference

# A double integrator: the model of every test below (the QP's u is the chain's virtual input).
DOUBLE_INTEGRATOR = ControlAffinePlant(
    drift=lambda x, p: jnp.stack([x[1], 0.0 * x[1]]),
    input_matrix=lambda x, p: jnp.array([[0.0], [1.0]]),
    state_dim=2, input_dim=1,
)


def _irclf():
    # Chapter 3's QP-IRCLF on the foot-leg, Condition 1 settings (as tests/test_ch3_closed_loop.py).
    eta = jnp.array([1.0, 1.0, 0.01])
    return QPIRCLF(reference=SinusoidReference(0.175, 0.5), model=FootLeg().scaled(1 / 1.4),
                   clf=error_state_clf(jnp.eye(2), 1.0, 1), robust_gain=AdaptiveRobustGain(1.0, 1.0, 3.0, 0.1),
                   learning=ConcurrentLearning(eta, eta), estimator=KinematicKalmanFilter(1e-3, 100.0, 1e-4, 1e-3, lag=50),
                   u_min=-150.0, u_max=150.0, slack_weight=10.0, bound_slack_weight=1.0, dt=1e-3)


@pytest.mark.slow  # slow: ~30 s; the projection bound of the same layer stays in the fast suite
def test_generic_layer_reproduces_the_irclf_gain_path():
    """Along the QP-IRCLF's own closed loop, the layer's K_k equals the IRCLF's (3.34) to round-off.

    The generic CLF is the IRCLF's CARE CLF on the active error chain zeta = [q_a^d - q_a, q_a^d' - q_a'] of a model whose
    last chain state is driven by u with unit gain, so L_gV = -L_EV = -2 zeta^T P E and scale = 1/2 is (3.28)'s
    normalisation.
    """
    irclf = _irclf()
    x0 = jnp.array([0.0, 0.0, -0.0785, 0.0, 0.0, 0.0])
    traj = simulate(FootLeg(), irclf, x0, t_final=0.3, dt=1e-3)
    kr_irclf = np.asarray(traj.discrete_states.robust_gain)  # after sample k: K_{k+1}

    chain = ControlAffinePlant(drift=lambda x, p: jnp.zeros(6), input_matrix=lambda x, p: jnp.zeros((6, 1)).at[5, 0].set(1.0),
                               state_dim=6, input_dim=1)
    generic = QPController(model=chain, clfs=(TrackingCLF(irclf.clf, irclf.reference, indices=(2, 5)),), slack_weights=10.0,
                           layers=(RobustGainAdaptation(irclf.robust_gain, scale=0.5),))

    def step(carry, tx):
        continuous, discrete = carry
        t, x = tx
        controller, model = generic.adapted(continuous, generic.layers[0].before_solve(t, x, (), discrete[0], None, None)[:1])
        psi0_with, _, _ = controller.clfs[0].row(model, t, x)
        psi0_without, _, _ = generic.clfs[0].row(model, t, x)  # its own robust_gain is 0
        _, discrete, _ = generic.sample(t, x, continuous, discrete)
        return (continuous, discrete), (discrete[0].gain, psi0_with - psi0_without)

    _, (kr_generic, robust_term) = jax.lax.scan(step, generic.init(0.0, x0), (traj.ts, traj.xs))
    kr_generic, robust_term = np.asarray(kr_generic), np.asarray(robust_term)
    assert kr_generic[0] == 1.0 and kr_irclf[-1] - 1.0 > 1e-3  # the gain moved: the comparison is not of constants
    np.testing.assert_allclose(kr_generic[1:], kr_irclf[:-1], rtol=0, atol=1e-13)
    # The robust term of the row is the IRCLF's R = K_r ||zeta^T P E|| (3.28).
    ref, ref_dot = jax.vmap(lambda t: jnp.stack(irclf.reference.derivatives(t, 1))[:, 0])(traj.ts).T
    zeta = jnp.stack([ref - traj.xs[:, 2], ref_dot - traj.xs[:, 5]], axis=1)
    zPE = np.abs(np.asarray(zeta @ irclf.clf.P[:, 1]))
    np.testing.assert_allclose(robust_term, kr_generic * zPE, rtol=1e-12, atol=1e-15)


def _pushed_double_integrator(integration, gain_rate):
    # A constant unmodelled push the CLF cannot see keeps the error, and so ||L_gV||, away from 0: the gain keeps
    # climbing into the projection band and must stop at K_max sqrt(1 + nu). The sampled law is forward Euler: it
    # cannot pass that bound while K_r0 * y * dt stays within `law.max_update(dt)` (checked below).
    law = AdaptiveRobustGain(rate=gain_rate, initial=0.5, bound=2.0, tolerance=0.1)
    ctrl = QPController(model=DOUBLE_INTEGRATOR, clfs=(TrackingCLF(error_state_clf(jnp.eye(2), 2.0, 1), ConstantReference(1.0)),),
                        slack_weights=1e3, u_max=20.0, layers=(RobustGainAdaptation(law, integration=integration),))
    traj = simulate(DOUBLE_INTEGRATOR, ctrl, jnp.zeros(2), t_final=10.0, dt=0.01,
                    disturbance=RectangularPush(-3.0, start=0.0, duration=100.0))
    gains = traj.discrete_states[0].gain if integration == "sampled" else traj.controller_states[0]
    if integration == "sampled":
        assert float(jnp.max(traj.discrete_states[0].update)) <= float(law.max_update(0.01))
    return np.asarray(gains), law


@pytest.mark.parametrize("integration", ["sampled", "continuous"])
def test_gain_stays_in_the_projection_bounds(integration):
    gains, law = _pushed_double_integrator(integration, gain_rate=2.0)
    ultimate = float(law.ultimate_bound)
    assert gains.max() > float(law.bound)  # it entered the band where the projection acts ...
    assert gains.max() <= ultimate + 1e-9  # ... and stayed below K_max sqrt(1 + nu) (3.36)
    assert np.all(np.diff(gains) >= -1e-12) and gains.min() >= 0.5  # y >= 0: non-decreasing from K(0)


def test_leakage_lets_the_gain_decay():
    law = AdaptiveRobustGain(rate=1.0, initial=1.0, bound=2.0, tolerance=0.1)
    layer = RobustGainAdaptation(law, leakage=0.5)
    np.testing.assert_allclose(layer.gain_rate(jnp.asarray(1.0), jnp.asarray(0.0)), -0.5, rtol=1e-15)
    np.testing.assert_allclose(layer.gain_rate(jnp.asarray(1.0), jnp.asarray(0.3)), 0.3 - 0.5, rtol=1e-15)


def test_bad_layer_names_the_field():
    law = AdaptiveRobustGain()
    clf = TrackingCLF(error_state_clf(jnp.eye(2), 1.0, 1), ConstantReference(0.0))
    with pytest.raises(ValueError, match="clf_index"):
        QPController(model=DOUBLE_INTEGRATOR, layers=(RobustGainAdaptation(law),))
    with pytest.raises(ValueError, match="clf_index"):
        QPController(model=DOUBLE_INTEGRATOR, clfs=(clf,), slack_weights=1.0, layers=(RobustGainAdaptation(law, clf_index=1),))
    for kwargs, field in (({"integration": "euler"}, "integration"), ({"scale": 0.0}, "scale"), ({"leakage": -1.0}, "leakage"),
                          ({"scale": jnp.ones(2)}, "scale")):
        with pytest.raises(ValueError, match=field):
            RobustGainAdaptation(law, **kwargs)
    with pytest.raises(ValueError, match="law"):
        RobustGainAdaptation(1.0)
