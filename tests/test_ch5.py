"""Chapter 5: FCL (5.28)-(5.37), the exponential adaptive QP-CLBF (5.39), Theorem 7, Cases 1-4."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qpclbf_jax.certificates import quadratic_clf
from qpclbf_jax.controllers import (
    FCLQPCLBF,
    estimates_from_theta,
    lyapunov_w,
    theorem7_rate,
    theta_from_estimates,
)
from qpclbf_jax.laws import FilteredConcurrentLearning
from qpclbf_jax.plants import MassDamper, UnderwaterVehicle
from qpclbf_jax.qp import QPStatus
from qpclbf_jax.sim import SinusoidReference, simulate

T, DT = 30.0, 1e-3


def make(case, **overrides):
    """The controller of Case 1-4 with the spec's §11 defaults."""
    if case in (1, 2):
        plant, n, theta0, K = MassDamper(), 1, theta_from_estimates(jnp.array([1.5, 1.5, 1.5]), 1.5), (10.0,)
    else:
        plant, n, theta0, K = UnderwaterVehicle(), 2, theta_from_estimates(jnp.array([1.5]), 1.0), (10.0, 25.0)
    p = theta0.shape[0]
    kw = dict(reference=SinusoidReference(1.0, 1.0), model=plant, clf=quadratic_clf(jnp.eye(n), 1.0),
              law=FilteredConcurrentLearning(gamma=jnp.eye(p)), theta0=theta0, barrier_gains=K,
              enforce_barriers=case in (2, 4))
    kw.update(overrides)
    x0 = jnp.array([0.5]) if n == 1 else jnp.array([0.5, 0.0])
    return plant, FCLQPCLBF(**kw), x0


@pytest.fixture(scope="module")
def case1():
    plant, ctrl, x0 = make(1)
    return plant, ctrl, simulate(plant, ctrl, x0, t_final=T, dt=DT, save_every=10)


@pytest.fixture(scope="module")
def case3():
    plant, ctrl, x0 = make(3)
    return plant, ctrl, simulate(plant, ctrl, x0, t_final=T, dt=DT, save_every=10)


# --- plants and the isolated form ----------------------------------------------------------------
def test_plants_table_5_1_and_isolated_form(getkey):
    md, uv = MassDamper(), UnderwaterVehicle()
    np.testing.assert_allclose(md.theta, [7.0, 0.1, 5.0, 0.25])
    np.testing.assert_allclose(md.a, [0.1 / 7, 5 / 7, 0.25 / 7])
    np.testing.assert_allclose(uv.theta, [7.0, 3.0])
    np.testing.assert_allclose([uv.a[0], uv.b], [3 / 7, 1 / 7])
    # m v' = u - f0 - f1 v - f2 v^2 and m x'' + c x'|x'| = u
    v, u = 0.3, jnp.array([2.0])
    np.testing.assert_allclose(md.vector_field(0.0, jnp.array([v]), u, jnp.zeros(1))[0], (2.0 - 0.1 - 5 * v - 0.25 * v**2) / 7)
    np.testing.assert_allclose(uv.vector_field(0.0, jnp.array([0.1, -0.4]), u, jnp.zeros(1)), [-0.4, (2.0 + 3 * 0.16) / 7])
    # (5.3): Theta^T [x^(n); -phi(X)] = phi(X) u for random states and inputs.
    for plant in (md, uv):
        X = jax.random.normal(getkey(), (plant.order,))
        uu = jax.random.normal(getkey(), (1,))
        xn = plant.vector_field(0.0, X, uu, jnp.zeros(1))[-1]
        Y = jnp.concatenate([xn[None], -plant.regressor(X)])
        np.testing.assert_allclose(plant.theta @ Y, plant.gain_function(X) * uu[0], rtol=1e-12)


def test_validation_names_the_field():
    with pytest.raises(ValueError, match="MassDamper.mass"):
        MassDamper(mass=-1.0)
    with pytest.raises(ValueError, match="filter_constant"):
        FilteredConcurrentLearning(gamma=jnp.eye(2), filter_constant=0.0)
    with pytest.raises(ValueError, match="gamma"):
        FilteredConcurrentLearning(gamma=jnp.ones(3))
    with pytest.raises(ValueError, match="theta0"):
        make(3, theta0=jnp.ones(3))
    with pytest.raises(ValueError, match="barrier_gains"):
        make(3, barrier_gains=(1.0,))
    with pytest.raises(ValueError, match="law.gamma"):
        make(1, law=FilteredConcurrentLearning(gamma=jnp.eye(2)), theta0=jnp.ones(4))
    with pytest.raises(ValueError, match="u_max"):
        make(1, u_max=0.0)


# --- FCL: z = Theta^T Y_f (5.31) -----------------------------------------------------------------
@pytest.mark.parametrize("which", ["case1", "case3"])
def test_filter_identity_holds_along_the_trajectory(which, request):
    plant, ctrl, traj = request.getfixturevalue(which)
    Y_f, z = jax.vmap(ctrl.filtered_regressor)(traj.ts, traj.xs, traj.controller_states)
    assert float(jnp.max(jnp.abs(Y_f))) > 0.1  # the filters are excited
    residual = jnp.max(jnp.abs(z - Y_f @ plant.theta))
    assert residual < 1e-9, residual
    # Can fail: the identity singles out the true Theta.
    assert jnp.max(jnp.abs(z - Y_f @ (1.01 * plant.theta))) > 1e-3


# --- Theorem 7 in Cases 1 and 3 ------------------------------------------------------------------
@pytest.mark.parametrize("which, thesis_time", [("case1", 20.0), ("case3", 10.0)])
def test_parameters_converge_within_the_thesis_time(which, thesis_time, request):
    plant, ctrl, traj = request.getfixturevalue(which)
    a_hat, b_hat = estimates_from_theta(traj.final_controller_state[0].theta_hat)
    assert float(jnp.max(jnp.abs(a_hat - plant.a))) < 1e-3
    assert float(jnp.abs(b_hat - plant.b)) < 1e-3
    rel = jnp.linalg.norm(traj.controller_states.theta_hat - plant.theta[None], axis=1) / jnp.linalg.norm(plant.theta)
    above = np.nonzero(np.asarray(rel) >= 0.01)[0]
    t_1pct = float(traj.ts[above[-1] + 1])
    # thesis: "about 20 s" (Case 1) and "10 s" (Case 3); we measured 18.55 s and 8.38 s (factors 0.93, 0.84).
    assert 0.5 * thesis_time <= t_1pct <= 1.5 * thesis_time, t_1pct
    assert float(jnp.max(jnp.abs(traj.us))) <= 20.0
    assert int(traj.final_controller_state[1].rank()) == plant.theta.shape[0]


@pytest.mark.parametrize("which", ["case1", "case3"])
def test_lyapunov_w_nonincreasing_and_exponential(which, request):
    plant, ctrl, traj = request.getfixturevalue(which)
    W, W_dot = lyapunov_w(plant, ctrl, traj)
    W, W_dot = np.asarray(W), np.asarray(W_dot)
    dW = np.diff(W)
    # Strictly decreasing until W reaches the O(dt) zero-order-hold floor (~1e-7 here); at the floor the
    # one-sample increases stay below 1e-9 W0 (continuous-mode runs decrease everywhere, see the scenarios).
    assert np.max(dW[W[:-1] > 1e-6 * W[0]]) < 0.0
    assert np.max(dW) <= 1e-9 * W[0], np.max(dW)
    # At the samples v_opt is the exact PWMNC: (5.46) W' = -eta V - Theta~^T H Theta~ <= 0.
    assert np.max(W_dot) <= 1e-12
    V = np.asarray(traj.diagnostics.lyapunov)
    stacks = traj.discrete_states
    tilde = np.asarray(traj.controller_states.theta_hat - plant.theta[None])
    H = 2 * float(jnp.abs(plant.b)) * np.asarray(jax.vmap(lambda s: s.information())(stacks))
    predicted = -1.0 * V - np.einsum("ki,kij,kj->k", tilde, H, tilde)
    active = np.asarray(traj.diagnostics.v_opt)[:, 0] != 0  # Phi_0 > 0: the CLF row is active
    np.testing.assert_allclose(W_dot[active], predicted[active], rtol=1e-6, atol=1e-12)
    # log W decays at least linearly once the stack has full rank, at a rate >= beta of (5.48).
    ranks = np.asarray(jax.vmap(lambda s: s.rank())(stacks))
    ts = np.asarray(traj.ts)
    sel = (ranks >= plant.theta.shape[0]) & (W > 1e-14)
    rate = -np.polyfit(ts[sel], np.log(W[sel]), 1)[0]
    beta = float(theorem7_rate(plant, ctrl, jax.tree_util.tree_map(lambda l: l[-1], stacks)))
    assert rate > 0 and rate >= beta, (rate, beta)


# --- input bound, barriers -----------------------------------------------------------------------
def test_input_bound_holds_when_it_binds():
    plant, ctrl, x0 = make(1, u_max=0.5)  # same program as the Case 1 fixture: no new compile
    traj = simulate(plant, ctrl, x0, t_final=T, dt=DT, save_every=10)
    assert float(traj.metrics.peak_u[0]) <= 0.5 * (1 + 1e-9)
    assert float(traj.metrics.saturation_fraction) > 0.05  # the bound was active


@pytest.mark.slow
@pytest.mark.parametrize("case, t_final", [(2, 2.0), (4, 2.0)])
def test_ezcbf_invariance_nominal_continuous(case, t_final):
    """(5.25)-(5.26) on the nominal system (D = 0: Theta-hat = Theta, adaptation off), continuous feedback."""
    plant, _, _ = make(case)
    plant, ctrl, x0 = make(case, theta0=plant.theta, law=FilteredConcurrentLearning(gamma=1e-12 * jnp.eye(plant.theta.shape[0])))
    traj = simulate(plant, ctrl, x0, t_final=t_final, dt=DT, save_every=10, control="continuous")
    h = np.asarray(traj.diagnostics.barrier)
    assert h.min() >= -1e-6, h.min(axis=0)
    assert np.mean(np.asarray(traj.diagnostics.qp_status) == QPStatus.relaxed._value) > 0.05  # the CLF was relaxed
    assert h.min() < 0.02  # the barrier was reached
    assert float(jnp.max(jnp.abs(traj.us))) <= 20.0


# --- gradient wrt (eta, c_f, gamma) --------------------------------------------------------------
def _case1_cost(params):
    eta, c_f, gamma = params
    plant, ctrl, x0 = make(1)
    ctrl = eqx.tree_at(lambda c: (c.clf.rate, c.law.filter_constant, c.law.gamma), ctrl,
                       (eta, c_f, gamma * jnp.eye(4)))
    traj = simulate(plant, ctrl, x0, t_final=1.0, dt=DT, save_every=10)
    err = traj.controller_states.theta_hat - plant.theta[None]
    return jnp.mean(traj.diagnostics.tracking_error**2) + 1e-2 * jnp.mean(jnp.sum(err**2, axis=1))


@pytest.mark.slow  # slow: ~40 s on 2 cores; gradients against finite differences stay in the fast suite for Ch.2, the tuning loop and the generic CBF gain
def test_case1_gradient_matches_finite_differences():
    p0 = jnp.array([1.0, 2.0, 1.0])
    grad = jax.jit(jax.grad(_case1_cost))(p0)
    eps = 1e-5
    steps = jnp.concatenate([eps * jnp.eye(3), -eps * jnp.eye(3)])
    values = jax.jit(jax.vmap(_case1_cost))(p0[None] + steps)
    fd = (values[:3] - values[3:]) / (2 * eps)
    assert bool(jnp.all(jnp.isfinite(grad)))
    np.testing.assert_allclose(grad, fd, rtol=1e-4, atol=1e-9)


# --- slow: full Cases 2 and 4, FCL vs smoother-CL under noise, the scenario runners ------------------
@pytest.mark.slow
@pytest.mark.parametrize("case", [2, 4])
def test_cases_2_4_full_barriers_zoh(case):
    plant, ctrl, x0 = make(case)
    traj = simulate(plant, ctrl, x0, t_final=T, dt=DT, save_every=10)
    h = np.asarray(traj.diagnostics.barrier)
    assert float(jnp.max(jnp.abs(traj.us))) <= 20.0
    if case == 4:
        assert h.min() >= -1e-6, h.min(axis=0)  # spec §10.4: no violation, margin ~0.006
    else:
        # (5.27): with D != 0 the nominal eZCBF rows admit a violation that scales with Theta~;
        # spec §10.4 reports ~0.009 m/s for the ZOH run. Measured, not hidden.
        assert -0.02 < h.min() < 0.0, h.min(axis=0)


@pytest.mark.slow
def test_fcl_beats_smoother_cl_with_noisy_velocity():
    from qpclbf_jax.controllers import SmootherCLQPCLBF
    from qpclbf_jax.estimators import KinematicKalmanFilter
    from qpclbf_jax.sim import GaussianNoise

    noise = GaussianNoise(jax.random.PRNGKey(0), jnp.array([0.0, 0.01]), DT)
    plant, fcl, x0 = make(3, measurement_noise=noise)
    cl = SmootherCLQPCLBF(reference=fcl.reference, model=plant, clf=fcl.clf, law=fcl.law, theta0=fcl.theta0,
                          smoother=KinematicKalmanFilter(dt=DT, velocity_std=0.01), measurement_noise=noise)
    errors = []
    for ctrl in (fcl, cl):
        tr = simulate(plant, ctrl, x0, t_final=T, dt=DT, save_every=1000)
        th = tr.final_controller_state[0]
        th = th.theta_hat if hasattr(th, "theta_hat") else th
        errors.append(float(jnp.linalg.norm(th - plant.theta) / jnp.linalg.norm(plant.theta)))
    assert errors[0] < errors[1], errors  # measured: 0.049 (FCL) vs 0.20 (CL) at std 0.01 m/s


@pytest.mark.slow
def test_ch5_scenarios_quick(tmp_path):
    from qpclbf_jax.experiments import (
        Progress,
        available_scenarios,
        load_scenario,
        run_scenario,
    )

    for name in [n for n in available_scenarios() if n.startswith("ch5-")]:
        out = run_scenario(load_scenario(name), tmp_path, quick=True, progress=Progress(enabled=False))
        assert (tmp_path / f"{name}.json").exists() and out["claims"]
        assert all((tmp_path / f).exists() for f in out["figures"])


# --- beyond the thesis: the robust eZCBF rows cover the (5.27) term D(Θ̃) ----------------------------
def test_robust_ezcbf_margin_bounds_the_5_27_term(getkey):
    r"""Any $v$ the robust rows admit keeps $h^{(r)} + KH \ge 0$ for every $\lvert b\rvert\lVert\tilde\Theta\rVert \le \bar\beta$.

    Case 4's rows (n = r_h = 2) at random states: for each sampled $\tilde\Theta$ on the bound and $v$ in the
    robust interval, $L_F^2h + L_GL_Fh\,(v + D) + KH \ge 0$ with $D = b\tilde\Theta^T\hat Y(v)$; the thesis's rows
    alone admit a $v$ that violates it.
    """
    from qpclbf_jax.certificates import ecbf_lie_derivatives, exponential_cbf_row, robust_input_disturbance_rows
    from qpclbf_jax.controllers._fcl_qp_clbf import _rows_to_interval, box_barriers

    K = jnp.array([10.0, 25.0])
    plant = UnderwaterVehicle()
    worst_robust, worst_nominal = np.inf, np.inf
    for _ in range(20):
        X = jax.random.uniform(getkey(), (2,), minval=-0.6, maxval=0.6)
        x_d_n = jax.random.uniform(getkey(), (), minval=-1.0, maxval=1.0)
        basis = plant.regressor(X)
        beta = float(jax.random.uniform(getkey(), (), minval=0.05, maxval=0.5))

        def f_b(Y, x_d_n=x_d_n):
            return jnp.concatenate([Y[1:], jnp.broadcast_to(x_d_n, (1,))])

        h_d, Lg = ecbf_lie_derivatives(lambda Y: box_barriers(Y, -0.7, 0.7), f_b, lambda Y: jnp.array([0.0, 1.0]), X, 2)
        A, b = exponential_cbf_row(h_d, Lg, K)
        lo_n, up_n, _ = _rows_to_interval(A, b)
        A_r, b_r = robust_input_disturbance_rows(A, b, beta, beta * jnp.linalg.norm(basis), x_d_n)
        lo, up, bad = _rows_to_interval(A_r, b_r)
        if bool(bad) or float(lo) > float(up):
            continue
        for v in np.linspace(float(lo), float(up), 5):
            Y_hat = jnp.concatenate([jnp.reshape(x_d_n + v, (1,)), -basis])
            for _ in range(8):  # |b| Θ̃ on the bound, random direction: D = b Θ̃ᵀŶ
                d = jax.random.normal(getkey(), (2,))
                D = beta * jnp.dot(d / jnp.linalg.norm(d), Y_hat)
                lhs = h_d[:, 2] + Lg * (v + D) + K[0] * h_d[:, 1] + K[1] * h_d[:, 0]
                worst_robust = min(worst_robust, float(jnp.min(lhs)))
        # The thesis's rows: at the end of their interval the worst D of this size breaks (5.26).
        for v in (float(lo_n), float(up_n)):
            if np.isfinite(v):
                Y_hat = jnp.concatenate([jnp.reshape(x_d_n + v, (1,)), -basis])
                D_worst = beta * jnp.linalg.norm(Y_hat)
                lhs = h_d[:, 2] + K[0] * h_d[:, 1] + K[1] * h_d[:, 0] + Lg * v - jnp.abs(Lg) * D_worst
                worst_nominal = min(worst_nominal, float(jnp.min(lhs)))
    assert worst_robust >= -1e-9, worst_robust
    assert worst_nominal < -1e-3, worst_nominal


def test_fcl_stack_bounds_the_parameter_error(case1):
    r"""$\lVert\tilde\Theta\rVert \le \lVert\delta\rVert/\sigma_{min}(Z)$ along Case 1 (z_i = ΘᵀY_f,i exactly), and it is not vacuous."""
    from qpclbf_jax.controllers import ParameterErrorBound

    plant, ctrl, traj = case1
    bound = ParameterErrorBound(jnp.array([1.0, 0.0, 0.0, 0.0]), jnp.array([20.0, 1.0, 10.0, 1.0]))
    theta_hat = traj.controller_states.theta_hat
    est = jax.vmap(bound.error_bound)(theta_hat, traj.discrete_states)
    true = jnp.linalg.norm(theta_hat - plant.theta[None], axis=1)
    assert bool(jnp.all(est >= true * (1 - 1e-6) - 1e-9)), float(jnp.min(est - true))
    sigma = jax.vmap(lambda s: s.sigma_min())(traj.discrete_states)
    used = np.asarray(sigma > bound.sigma_guard)
    assert used.mean() > 0.5 and float(jnp.max((est / jnp.maximum(true, 1e-12))[used])) < 1e3  # the stack bound is in use
    box_only = ParameterErrorBound(bound.theta_lower, bound.theta_upper, use_stack=False)
    assert float(jnp.mean(jax.vmap(box_only.error_bound)(theta_hat, traj.discrete_states))) > float(jnp.mean(est))
