r"""Chapter 4 (4.53): the smoother-based CL targets, the weights' projection repair, and the shipped configuration.

The fixed-point smoother of one scalar error signal must give the Rauch-Tung-Striebel (fixed-interval) smoothed
derivative at the fixed point: both are the conditional mean of $\dot e_l$ given $e_0..e_{l+N_s}$ under the same model.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qpclbf_jax.estimators._kalman import SignalSmoother


def _rts_reference(ys, dt, q, sigma, prior_mean, prior_cov, l, lag):
    """NumPy Kalman filter over ys[0..l+lag] then an RTS backward pass to sample l: [e, e-dot, e-ddot]_{l|l+lag}."""
    A = np.array([[1.0, dt, dt**2 / 2], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    Q = q * np.array([[dt**5 / 20, dt**4 / 8, dt**3 / 6], [dt**4 / 8, dt**3 / 3, dt**2 / 2], [dt**3 / 6, dt**2 / 2, dt]])
    H = np.array([1.0, 0.0, 0.0])
    m, P = prior_mean.copy(), prior_cov.copy()
    means, covs, pmeans, pcovs = [], [], [], []
    for k in range(l + lag + 1):
        mp, Pp = A @ m, A @ P @ A.T + Q
        S = H @ Pp @ H + sigma**2
        K = Pp @ H / S
        m, P = mp + K * (ys[k] - H @ mp), (np.eye(3) - np.outer(K, H)) @ Pp
        means.append(m), covs.append(P), pmeans.append(mp), pcovs.append(Pp)
    ms = means[-1]
    Ps = covs[-1]
    for k in range(l + lag - 1, l - 1, -1):
        G = covs[k] @ A.T @ np.linalg.inv(pcovs[k + 1])
        ms = means[k] + G @ (ms - pmeans[k + 1])
        Ps = covs[k] + G @ (Ps - pcovs[k + 1]) @ G.T
    return ms


def test_signal_smoother_equals_rts_smoothed_derivative():
    jax.config.update("jax_enable_x64", True)
    dt, lag, q, sigma = 1e-3, 50, 100.0, 1e-4
    ts = np.arange(400) * dt
    rng = np.random.default_rng(3)
    ys = np.sin(7 * ts) + 0.3 * ts**2 + sigma * rng.standard_normal(ts.size)
    sm = SignalSmoother(dt, q, sigma, lag=lag)
    state = sm.init(jnp.asarray(ys[0]))
    l = 120
    step = jax.jit(lambda st, y, s: sm.update(st, y, s))
    smoothed = None
    for k in range(ts.size):
        state, done, s_smooth, _ = step(state, jnp.asarray(ys[k]), jnp.asarray(k == l))
        if bool(done):
            smoothed = np.asarray(s_smooth)
            assert k == l + lag
            break
    assert smoothed is not None
    # The filter was started one sample before ys[0] with the init's mean and covariance as its posterior.
    prior_mean = np.array([ys[0], 0.0, 0.0])
    prior_cov = np.diag([sigma**2, 1.0, 1.0])
    ref = _rts_reference(ys, dt, q, sigma, prior_mean, prior_cov, l, lag)
    np.testing.assert_allclose(smoothed, ref, rtol=1e-6, atol=1e-9)
    # and the smoothed rate is close to the true derivative 7 cos(7t) + 0.6 t (not the filtered, lagging one)
    assert abs(smoothed[1] - (7 * np.cos(7 * ts[l]) + 0.6 * ts[l])) < 5e-2


def _flexible_joint_controller(**kw):
    from qpclbf_jax.controllers._backstepping import BacksteppingTVRQP, StrictFeedbackModel, random_networks
    from qpclbf_jax.estimators import KinematicKalmanFilter
    from qpclbf_jax.plants._flexible_joint import FlexibleJoint
    from qpclbf_jax.sim import SinusoidReference

    plant = FlexibleJoint()
    nets = random_networks(jax.random.PRNGKey(0), 2, 25, [1.2, 3.0, 1.26, 6.0])
    ctrl = BacksteppingTVRQP(
        reference=SinusoidReference(jnp.pi / 4, 2.0),
        model=StrictFeedbackModel(plant.scaled(1 / 1.4)),
        networks=nets,
        estimator=KinematicKalmanFilter(1e-3, 100.0, 1e-4, 1e-3, lag=1),
        gains=jnp.full(3, 20.0),
        clf_rate=40.0,
        widths=jnp.ones(4),
        gain_rates=jnp.full(4, 5.0),
        gain_leakage=jnp.full(4, 0.01),
        **kw,
    )
    return plant, ctrl


def test_weight_projection_keeps_every_network_inside_its_bound():
    """The repair: with `weight_bound`, ||P_s|| <= bound sqrt(1 + nu) however hard the law (4.51) pushes outwards."""
    jax.config.update("jax_enable_x64", True)
    bound = jnp.array([2.0, 5.0, 50.0])
    _, ctrl = _flexible_joint_controller(weight_bound=bound, weight_tolerance=0.1)
    k, r = 3, ctrl.networks.num_features
    rng = np.random.default_rng(0)
    z = jnp.array([0.3, -0.5, 0.2, 1.0])
    phi = ctrl.networks.features(z)
    H = jnp.zeros((k, r, r))
    b = jnp.asarray(1e5 * rng.standard_normal((k, r)))  # CL sums with huge targets: the unbounded law runs away
    step = jax.jit(lambda w, e: ctrl.weight_step(w, phi, e, (H, b)))
    w = jnp.zeros((k, r))
    norms = []
    for i in range(300):
        w = step(w, jnp.asarray(1e3 * rng.standard_normal(k)))
        norms.append(np.linalg.norm(np.asarray(w), axis=-1))
    norms = np.array(norms)
    assert np.all(norms <= np.asarray(bound) * np.sqrt(1.1) * (1 + 1e-12)), norms.max(0)
    assert np.all(norms.max(0) > 0.9 * np.asarray(bound))  # the bound is reached, so the check is not vacuous
    # Without the bound the same law leaves it by orders of magnitude.
    _, free = _flexible_joint_controller()
    w_free = jax.jit(lambda w, e: free.weight_step(w, phi, e, (H, b)))(jnp.zeros((k, r)), jnp.full(k, 1e3))
    assert np.all(np.linalg.norm(np.asarray(w_free), axis=-1) > 10 * np.asarray(bound))


@pytest.mark.slow  # the nested JVPs of the flexible joint take a minute to compile
def test_smoother_cl_targets_equal_the_smoothed_error_rates():
    r"""(4.53): every finalised target is the RTS-smoothed $\hat{\dot e}_{s,l|l+N_s}$ of the recorded $e_s$ plus $\nu_{s,l}$,
    and it is the value the stack stores."""
    jax.config.update("jax_enable_x64", True)
    from qpclbf_jax.sim import simulate

    plant, ctrl = _flexible_joint_controller(enforce_barriers=False)
    assert ctrl.cl_targets == "smoother"
    tr = simulate(plant, ctrl, jnp.array([0.2, 0.2, 0.0, 0.0]), t_final=0.2, dt=1e-3, save_every=1)
    ds = tr.discrete_states
    errors = np.asarray(ds.errors)  # e_1..e_4 of every sample (saved after the sample)
    fin = np.asarray(ds.finalised)
    smoothed = np.asarray(ds.smoothed_targets)
    offsets = np.asarray(ds.pending.offsets)
    lag, sigma = ctrl.target_lag, float(ctrl.target_noise_std)
    jerk = np.broadcast_to(np.asarray(ctrl.target_jerk), (3,))
    prior_mean, prior_cov = np.zeros(3), np.diag([10.0**2, 1e3**2, 1e3**2])
    checked = 0
    for j in range(3):
        for n_done, k in enumerate(np.nonzero(fin[:, j])[0]):
            l = k - lag
            ref = _rts_reference(errors[:, j + 1], 1e-3, jerk[j], sigma, prior_mean, prior_cov, l, lag)
            assert smoothed[k, j] - offsets[k, j] == pytest.approx(ref[1], rel=1e-6, abs=1e-8), (j, k)
            if n_done == 0:  # the first point always passes the novelty test: the stack holds exactly this target
                stored = np.asarray(ds.stacks.targets)[k, j, :, 0][np.asarray(ds.stacks.mask)[k, j]]
                np.testing.assert_allclose(stored, [smoothed[k, j]], rtol=0, atol=1e-12)
            checked += 1
    assert checked >= 3  # at least one finalised point per network in 0.2 s


@pytest.mark.slow  # full size: 20 s at 1 ms with three networks (about 2.5 CPU-minutes, 20 wall-minutes on a loaded 2-core box)
def test_shipped_networks_on_configuration_stays_safe_with_the_disturbance():
    """The scenario's networks-on repair variant, full horizon, with d1, d2 and the noise: |z3| < 2 pi/5, weights bounded."""
    jax.config.update("jax_enable_x64", True)
    from qpclbf_jax.experiments._build import (
        build_controller,
        build_disturbance,
        build_plant,
        build_reference,
        simulate_kwargs,
    )
    from qpclbf_jax.experiments._schema import load_scenario
    from qpclbf_jax.sim import simulate

    sc = load_scenario("ch4-flexible-joint")
    variant = next(v for v in sc.variants if v["type"] == "backstepping_tvr_qp" and v["networks"] and v["weight_bound"])
    kw = simulate_kwargs(sc.simulation)
    ctrl = build_controller(variant, build_plant(sc.model), build_reference(sc.reference), kw["dt"])
    tr = simulate(build_plant(sc.plant), ctrl, jnp.asarray(sc.simulation["x0"]), disturbance=build_disturbance(sc.disturbances), **kw)
    assert not bool(tr.diverged)
    assert float(jnp.max(jnp.abs(tr.xs[:, 1]))) < 2 * np.pi / 5  # x = [q1, q2, q1-dot, q2-dot]: z3 = q2
    assert float(tr.metrics.barrier_violation) <= 1e-6
    norms = np.linalg.norm(np.asarray(tr.discrete_states.theta.weights), axis=-1).max(0)
    assert np.all(norms <= np.asarray(variant["weight_bound"]) * np.sqrt(1 + variant["weight_tolerance"]) * (1 + 1e-9)), norms
