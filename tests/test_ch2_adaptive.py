"""Chapter 2 adaptive controllers: properties the thesis proves, the spec's reference values, gradients."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from qpclbf_jax.certificates import rapid_exponential_clf
from qpclbf_jax.controllers import QPARCLBF, QPARCLF, cl_lyapunov
from qpclbf_jax.plants import InvertedPendulum
from qpclbf_jax.sim import RectangularPush, SinusoidReference, simulate

THETA_STAR = jnp.array([1.0, -1.0])


def make_arclf(**kw):
    args = dict(reference=SinusoidReference(0.5, 1.0), model=InvertedPendulum(), clf=rapid_exponential_clf(jnp.eye(2), 2.0),
                robust_gain=1.2, slack_weight=100.0, u_max=3.0, eta_a=1.0, eta_b=1.0, theta0=jnp.zeros(2))
    args.update(kw)
    return QPARCLF(**args)


def test_e2_1_parameters_converge_and_rmse_matches_spec_prototype():
    traj = simulate(InvertedPendulum(), make_arclf(), jnp.zeros(2), t_final=50.0, dt=1e-3, save_every=100)
    theta = np.asarray(traj.final_controller_state[0])
    assert np.linalg.norm(theta - np.asarray(THETA_STAR)) < 1e-2  # θ̃ → 0 (issue acceptance)
    # spec §7.7 (independent NumPy prototype): RMSE 0.0166 rad and 0.0265 rad/s
    np.testing.assert_allclose(float(traj.metrics.rmse[0]), 0.0166, rtol=0.03)
    np.testing.assert_allclose(float(traj.metrics.rmse_rate[0]), 0.0265, rtol=0.03)
    stack = traj.final_controller_state[1].stack
    assert int(stack.rank()) == 2 and int(stack.count) == 5
    late_v = np.asarray(traj.diagnostics.v_opt[-100:, 0])
    assert np.sqrt(np.mean(late_v**2)) < 1e-3  # v_opt → 0 once rank(Z) = r


def test_cl_lyapunov_function_non_increasing_outside_the_ball():
    """Spec §4.6: with b = b0, d = 0 and the PWMNC limit (l → ∞), V of (2.43) is non-increasing."""
    controller = make_arclf(slack_weight=1e8, robust_gain=0.5)
    traj = simulate(InvertedPendulum(), controller, jnp.array([0.3, 0.0]), t_final=20.0, dt=1e-3, save_every=10)
    theta_tilde = traj.controller_states - THETA_STAR[None]
    xi = jnp.stack([traj.diagnostics.tracking_error[:, 0], traj.diagnostics.tracking_error_rate[:, 0]], -1)
    V = np.asarray(jax.vmap(lambda x, th: cl_lyapunov(controller, x, th))(xi, theta_tilde))
    assert V[-1] < 1e-3 * V[0]
    outside = V[:-1] > 1e-5  # the ultimate-bound ball: O(Δt) target bias and the switching term
    increase = np.diff(V)[outside]
    assert np.max(increase) <= 1e-6 * V[0]


def _arclbf(barrier_gain=100.0, seed=0):
    W1, W2 = QPARCLBF.initial_weights(jax.random.PRNGKey(seed))
    return QPARCLBF(reference=SinusoidReference(0.5, 1.0), clf=rapid_exponential_clf(jnp.eye(2), 1.0), robust_gain=1.2,
                    slack_weight=20.0, u_max=2.0, barrier_gain=barrier_gain, W1_0=W1, W2_0=W2)


def test_arclbf_keeps_velocity_bounds_under_push_with_50_percent_uncertainty():
    plant = InvertedPendulum().perturbed(0.5, 0.5)
    # Rank(H) = 4 within 0.4 s (E2.3), so a push at 8 s hits an identified controller, as at 30 s.
    traj = simulate(plant, _arclbf(barrier_gain=10.0), jnp.zeros(2), t_final=10.0, dt=1e-3, save_every=100,
                    disturbance=RectangularPush(6.0, 8.0, 0.2))
    # The ZCBF rows use ε̂_e one sample late (spec §5.7); the excursion allowed is O(Δt · d).
    assert float(traj.metrics.barrier_violation) <= 1e-2
    assert float(traj.metrics.peak_u[0]) <= 2.0 + 1e-12


def test_nn_network_and_law_shapes():
    c = _arclbf()
    (W1, W2), d = c.init(jnp.asarray(0.0), jnp.zeros(2))
    dW1, dW2 = c.rate(jnp.asarray(0.1), jnp.array([0.1, 0.2]), jnp.zeros(1), (W1, W2), d)
    assert dW1.shape == W1.shape and dW2.shape == W2.shape
    assert float(c.network(W1, W2, c.network_input(jnp.zeros(2), 0.0))) == 0.0  # Ŵ2(0) = 0 ⇒ v_ad(0) = 0


GRID = jnp.array([-0.3, 0.3])


@jax.jit
def surface_mean_cost(gains):
    gamma, robust_gain, eta_a, eta_b = gains
    base = make_arclf(theta0=THETA_STAR)
    controller = eqx.tree_at(lambda c: (c.clf.gamma, c.robust_gain, c.eta_a, c.eta_b), base, (gamma, robust_gain, eta_a, eta_b))

    def cell(dth, db):
        m = simulate(InvertedPendulum().perturbed(dth, db), controller, jnp.zeros(2), t_final=2.0, dt=1e-3).metrics
        return m.rmse[0] + 0.1 * m.rms_u[0]

    dth, db = [a.reshape(-1) for a in jnp.meshgrid(GRID, GRID, indexing="ij")]
    return jnp.mean(jax.vmap(cell)(dth, db))


def test_surface_mean_cost_gradient_matches_finite_differences():
    gains = jnp.array([2.0, 0.6, 1.0, 1.0])
    grad = np.asarray(jax.grad(surface_mean_cost)(gains))
    fd = []
    for i in range(4):
        e = jnp.zeros(4).at[i].set(1e-6)
        fd.append((float(surface_mean_cost(gains + e)) - float(surface_mean_cost(gains - e))) / 2e-6)
    assert np.all(np.abs(grad) > 1e-7), grad
    np.testing.assert_allclose(grad, np.asarray(fd), rtol=1e-4)


def test_arclf_matches_independent_numpy_loop():
    from qpclbf_jax.testing import numpy_arclf_loop

    plant = InvertedPendulum().perturbed(0.2, -0.1)
    traj = simulate(plant, make_arclf(), jnp.zeros(2), t_final=3.0, dt=1e-3)
    ref = numpy_arclf_loop((1.2, -1.2), 0.9, t_final=3.0)
    assert ref["count"] == int(traj.final_controller_state[1].stack.count) == 5
    np.testing.assert_allclose(np.asarray(traj.final_x), ref["xs"][-1], atol=1e-9)
    np.testing.assert_allclose(np.asarray(traj.final_controller_state[0]), ref["thetas"][-1], atol=1e-9)
    np.testing.assert_allclose(np.asarray(traj.controller_states), ref["thetas"][:-1], atol=1e-9)


# ---------------------------------------------------------------- difference targets: which regressor they pair with
JERK, ACCEL0, VEL0 = 0.5, 1.0, 0.0  # x2(t) = v0 + a0 t + j t²/2, so ẋ2(t) = a0 + j t: constant jerk


def _jerk_regressor(x):
    r"""$\Phi(x) = [\sqrt{a_0^2 - 2jv_0 + 2jx_2}]$, and $\dot x_2 = \Phi(x)$ ($\theta^* = 1$, $u = 0$) has constant jerk $j$."""
    return jnp.sqrt(ACCEL0**2 - 2 * JERK * VEL0 + 2 * JERK * x[1:2])


def _jerk_state(t):
    return jnp.array([VEL0 * t + ACCEL0 * t**2 / 2 + JERK * t**3 / 6, VEL0 + ACCEL0 * t + JERK * t**2 / 2])


def test_interval_pairing_is_exact_for_constant_jerk_and_the_backward_one_is_not():
    """The difference (x2,k − x2,k−1)/dt is the interval mean of ẋ2; with ẋ2 linear in t the interval pairing is exact."""
    from qpclbf_jax.controllers._qp_arclf import difference_point

    dt = 0.1  # large on purpose: the backward pairing's O(dt) error is j·dt/2 = 0.025
    for t0 in (0.0, 0.7, 2.3):
        x_prev, x_now = _jerk_state(t0), _jerk_state(t0 + dt)
        target = (x_now[1] - x_prev[1]) / dt
        stored = {p: float(difference_point(_jerk_regressor, p, x_prev, _jerk_regressor(x_prev), x_now)[0])
                  for p in ("interval", "midpoint", "backward")}
        assert abs(stored["interval"] - target) <= 1e-12, (t0, stored, target)
        np.testing.assert_allclose(target - stored["backward"], JERK * dt / 2, rtol=1e-9)
        assert 1e-6 < abs(stored["midpoint"] - target) < 0.05 * JERK * dt / 2  # O(dt²), not exact


def test_arclf_stores_the_paired_regressor_of_each_mode():
    """The controller's committed point is `difference_point` of its `pairing` (the wiring, for each mode)."""
    from qpclbf_jax.controllers._qp_arclf import difference_point

    x_prev, x_now, dt = jnp.array([0.3, -0.4]), jnp.array([0.31, -0.35]), 1e-2
    for pairing in ("interval", "midpoint", "backward"):
        c = make_arclf(pairing=pairing)
        theta, d = c.init(jnp.asarray(0.0), x_prev)
        u, d, _ = c.sample(jnp.asarray(0.0), x_prev, theta, d)
        _, d, _ = c.sample(jnp.asarray(dt), x_now, theta, d)
        phi = difference_point(c.model.regressor, pairing, x_prev, c.model.regressor(x_prev), x_now)
        np.testing.assert_allclose(np.asarray(d.stack.regressors[0, 0]), np.asarray(phi), rtol=1e-14)
        np.testing.assert_allclose(float(d.stack.targets[0, 0]), (float(x_now[1] - x_prev[1])) / dt - float(u[0]), rtol=1e-12)


def test_arclf_pairing_is_validated():
    import pytest

    with pytest.raises(ValueError, match="pairing"):
        make_arclf(pairing="forward")
