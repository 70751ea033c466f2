"""The generic control-affine layer: plants, barriers of any relative degree, the QP controller."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qpclbf_jax import simulate
from qpclbf_jax.certificates import Barrier, Lyapunov, ecbf_gains_from_poles
from qpclbf_jax.controllers import ConcurrentLearning, NominalFunction, QPController
from qpclbf_jax.plants import (
    ControlAffinePlant,
    FlexibleJoint,
    InvertedPendulum,
    MassDamper,
    OverheadCrane,
    control_affine_view,
    euler_lagrange,
)

# ---------------------------------------------------------------------- a nonlinear third-order chain
CHAIN = ControlAffinePlant(
    drift=lambda x, p: jnp.stack([x[1], x[2], -jnp.sin(x[0]) - x[1] ** 3]),
    input_matrix=lambda x, p: jnp.stack([0.0 * x[0], 0.0 * x[0], 1.0 + x[0] ** 2])[:, None],
    state_dim=3, input_dim=1,
)


def _hand_derivatives(x):
    """h = cos x1 on CHAIN: [h, h', h'', h'''] along f and L_g L_f^2 h, derived by hand."""
    x1, x2, x3 = x
    s, c = jnp.sin(x1), jnp.cos(x1)
    h = c
    h1 = -s * x2
    h2 = -c * x2**2 - s * x3
    h3 = 2 * s * x2**3 - 3 * c * x2 * x3 + s**2
    return jnp.stack([h, h1, h2, h3]), -s * (1 + x1**2)


def test_lie_derivatives_by_jvp_match_hand_derived_for_relative_degree_1_2_3():
    x = jnp.array([0.7, -0.4, 0.9])
    derivs, lg3 = _hand_derivatives(x)
    row = eqx.filter_jit(lambda barrier, x: barrier.row(CHAIN, x))
    g = 1 + x[0] ** 2
    # Relative degree 1: h = x3; 2: h = x2; 3: h = cos x1 (plus x1 for a second check).
    cases = [
        (lambda y, p: y[2], 1, jnp.array([x[2], -jnp.sin(x[0]) - x[1] ** 3]), g),
        (lambda y, p: y[1], 2, jnp.array([x[1], x[2], -jnp.sin(x[0]) - x[1] ** 3]), g),
        (lambda y, p: jnp.cos(y[0]), 3, derivs, lg3),
    ]
    for h, r, hand, hand_lg in cases:
        poles = jnp.arange(1.0, r + 1.0) * 1.5
        K = ecbf_gains_from_poles(poles)
        expected_b = hand[r] + jnp.sum(K[::-1] * hand[:r])  # h^(r) + k1 h^(r-1) + ... + kr h
        A_e, b_e = row(Barrier(h, K, relative_degree=r, form="exponential"), x)
        # The high-order chain with linear alpha_i(s) = p_i s is the same row (Xiao-Belta = Nguyen-Sreenath).
        A_h, b_h = row(Barrier(h, poles, relative_degree=r), x)
        for A, b in ((A_e, b_e), (A_h, b_h)):
            np.testing.assert_allclose(A, -jnp.reshape(hand_lg, (1, 1)), rtol=1e-12)
            np.testing.assert_allclose(b, jnp.reshape(expected_b, (1,)), rtol=1e-12)


def test_high_order_chain_uses_each_class_k_function_at_its_level():
    # h = sin x2 (relative degree 2 on CHAIN) with cubic alpha_i(s) = k_i s^3, derived by hand.
    x = jnp.array([0.3, 0.2, -0.5])
    x1, x2, x3 = x
    k1, k2 = 2.0, 3.0
    psi1 = jnp.cos(x2) * x3 + k1 * jnp.sin(x2) ** 3
    Lf_psi1 = -jnp.sin(x2) * x3**2 + jnp.cos(x2) * (-jnp.sin(x1) - x2**3) + 3 * k1 * jnp.sin(x2) ** 2 * jnp.cos(x2) * x3
    Lg_psi1 = jnp.cos(x2) * (1 + x1**2)
    barrier = Barrier(lambda y, p: jnp.sin(y[1]), [k1, k2], relative_degree=2, class_k=lambda s, k: k * s**3)
    A, b = barrier.row(CHAIN, x)
    np.testing.assert_allclose(b[0], Lf_psi1 + k2 * psi1**3, rtol=1e-12)
    np.testing.assert_allclose(A[0, 0], -Lg_psi1, rtol=1e-12)


# ---------------------------------------------------------------------- plants
def test_control_affine_views_reproduce_the_thesis_plants():
    for plant, uncertain in ((InvertedPendulum(), True), (MassDamper(), True), (OverheadCrane(), False), (FlexibleJoint(), False)):
        view = control_affine_view(plant, uncertain)
        x = jnp.linspace(0.1, 0.5, plant.state_dim)
        u, d = 0.3 * jnp.ones(plant.input_dim), 0.2 * jnp.ones(plant.disturbance_dim)
        field = eqx.filter_jit(lambda p, x, u, d: p.vector_field(0.0, x, u, d))
        np.testing.assert_allclose(field(view, x, u, d), field(plant, x, u, d), atol=1e-12)


def test_euler_lagrange_cart_pole_matches_its_equations():
    def lagrangian(q, qd, p):
        mc, mp, l = p
        T = 0.5 * (mc + mp) * qd[0] ** 2 + mp * l * qd[0] * qd[1] * jnp.cos(q[1]) + 0.5 * mp * l**2 * qd[1] ** 2
        return T - mp * 9.81 * l * jnp.cos(q[1])

    params = jnp.array([1.0, 0.3, 0.5])
    plant = euler_lagrange(lagrangian, lambda q, p: jnp.array([[1.0], [0.0]]), 2, 1, params)
    x, u = jnp.array([0.2, 0.4, -0.3, 0.5]), jnp.array([1.5])
    mc, mp, l = params
    s, c = jnp.sin(x[1]), jnp.cos(x[1])
    M = jnp.array([[mc + mp, mp * l * c], [mp * l * c, mp * l**2]])
    rhs = jnp.array([u[0] + mp * l * s * x[3] ** 2, mp * 9.81 * l * s])
    expected = jnp.concatenate([x[2:], jnp.linalg.solve(M, rhs)])
    np.testing.assert_allclose(eqx.filter_jit(plant.vector_field)(0.0, x, u, jnp.zeros(1)), expected, rtol=1e-12)


def test_malformed_plant_and_barrier_name_the_field():
    with pytest.raises(ValueError, match="ControlAffinePlant.input_matrix"):
        ControlAffinePlant(drift=lambda x, p: x, input_matrix=lambda x, p: jnp.ones((3,)), state_dim=2, input_dim=1)
    with pytest.raises(ValueError, match="ControlAffinePlant.theta"):
        ControlAffinePlant(drift=lambda x, p: x, input_matrix=lambda x, p: jnp.ones((2, 1)), regressor=lambda x, p: jnp.ones((2, 3)),
                           state_dim=2, input_dim=1)
    with pytest.raises(ValueError, match="Barrier.h"):
        QPController(model=CHAIN, barriers=(Barrier(lambda x, p: x[:2], 1.0),))
    with pytest.raises(ValueError, match="Barrier.gains"):
        Barrier(lambda x, p: x[0], [1.0], relative_degree=2)


# ---------------------------------------------------------------------- safety filter
SINGLE_INTEGRATOR = ControlAffinePlant(drift=lambda x, p: jnp.zeros_like(x), input_matrix=lambda x, p: jnp.eye(2),
                                       state_dim=2, input_dim=2)
DISC = Barrier(lambda x, p: jnp.sum((x - p) ** 2) - 1.0, 2.0, params=jnp.array([2.0, 0.0]))
NOMINAL = NominalFunction(lambda t, x, p: p - x, params=jnp.array([4.0, 0.3]))


def test_safety_filter_equals_the_analytic_one_constraint_solution():
    xs = jax.random.uniform(jax.random.PRNGKey(0), (64, 2), minval=-1.0, maxval=4.0)
    xs = xs[jnp.sum((xs - DISC.params[None, :]) ** 2, axis=1) > 1.05]

    def analytic(x):  # min |u - u_nom|^2 s.t. a u <= b, a = -grad h, b = alpha h
        u_nom = NOMINAL(0.0, x, None)
        a = -2 * (x - DISC.params)
        b = 2.0 * (jnp.sum((x - DISC.params) ** 2) - 1.0)
        return u_nom - a * jnp.maximum(0.0, a @ u_nom - b) / (a @ a)

    expected = jax.vmap(analytic)(xs)
    for solver in ("auto", "active_set"):
        ctrl = QPController(model=SINGLE_INTEGRATOR, barriers=(DISC,), nominal=NOMINAL, solver=solver)
        assert ctrl._path() == {"auto": "halfspace", "active_set": "active_set"}[solver]
        us = eqx.filter_jit(jax.vmap(lambda x, c: c.sample(jnp.zeros(()), x, (), ())[0], (0, None)))(xs, ctrl)
        np.testing.assert_allclose(us, expected, atol=1e-10)
        assert np.any(np.abs(us - jax.vmap(lambda x: NOMINAL(0.0, x, None))(xs)).max(axis=1) > 1e-3)  # the filter acts


# ---------------------------------------------------------------------- adaptive cruise control
MASS, V_LEAD, V_DES = 1650.0, 14.0, 24.0


def _acc_plant(mass=MASS, drag=(0.1, 5.0, 0.25)):
    return ControlAffinePlant(
        drift=lambda x, p: jnp.stack([-(p[1] + p[2] * x[0] + p[3] * x[0] ** 2) / p[0], 0.0 * x[0], x[1] - x[0]]),
        input_matrix=lambda x, p: jnp.stack([1.0 / p[0], 0.0 * p[0], 0.0 * p[0]])[:, None] + 0.0 * x[0],
        params=jnp.array([mass, *drag]), state_dim=3, input_dim=1,
    )


def _acc_filter(plant, gains):
    barrier = Barrier(lambda x, p: x[2] - p, gains, relative_degree=2, params=10.0)  # D >= 10 m
    nominal = NominalFunction(lambda t, x, p: p * (V_DES - x[0]), params=jnp.asarray(2000.0))
    return QPController(model=plant, barriers=(barrier,), nominal=nominal, u_max=0.6 * MASS * 9.81)


def test_high_order_cbf_keeps_the_following_distance_with_the_exact_model_continuous_feedback():
    plant = _acc_plant()
    ctrl = _acc_filter(plant, [0.8, 0.8])
    tr = simulate(plant, ctrl, jnp.array([20.0, V_LEAD, 40.0]), t_final=20.0, dt=0.01, control="continuous")
    h = tr.diagnostics.barrier[:, 0]
    assert float(h.min()) >= -1e-6, float(h.min())
    assert float(h.min()) < 1.0  # the barrier is reached: the filter acts
    assert not bool(tr.diverged)


def test_gradient_of_a_closed_loop_cost_wrt_a_cbf_gain_matches_finite_differences():
    plant = _acc_plant()

    def cost(k):
        ctrl = _acc_filter(plant, jnp.stack([k, 0.8]))
        tr = simulate(plant, ctrl, jnp.array([20.0, V_LEAD, 40.0]), t_final=6.0, dt=0.01)
        return jnp.mean((tr.xs[:, 0] - V_DES) ** 2)

    k0, eps = 0.8, 1e-5
    grad = jax.grad(cost)(k0)
    fd = (cost(k0 + eps) - cost(k0 - eps)) / (2 * eps)
    assert abs(float(grad)) > 1e-3
    np.testing.assert_allclose(grad, fd, rtol=1e-5)


def test_concurrent_learning_targets_are_consistent_with_the_true_parameters():
    # Drag coefficients unknown: v' = (u - theta . [1, v, v^2]) / m, theta learned on row 0.
    plant = _acc_plant()
    model = ControlAffinePlant(
        drift=lambda x, p: jnp.stack([0.0 * x[0], 0.0 * x[0], x[1] - x[0]]),
        input_matrix=plant.input_matrix, params=plant.params,
        regressor=lambda x, p: jnp.zeros((3, 3)).at[0].set(-jnp.stack([1.0 + 0 * x[0], x[0], x[0] ** 2]) / p[0]),
        theta=jnp.array([0.0, 2.0, 0.1]), state_dim=3, input_dim=1,
    )
    clf = Lyapunov(lambda t, x, p: (x[0] - p) ** 2, rate=0.5, params=V_DES)
    layer = ConcurrentLearning(theta0=model.theta, eta_a=0.0, eta_b=1e-3, rows=(0,), capacity=6, record_threshold=1e-8)
    ctrl = QPController(model=model, clfs=(clf,), slack_weights=100.0, input_weight=jnp.array([MASS**-2]),
                        nominal=NominalFunction(lambda t, x, p: jnp.zeros(1)), u_max=0.6 * MASS * 9.81, layers=(layer,))
    tr = simulate(plant, ctrl, jnp.array([10.0, V_LEAD, 500.0]), t_final=4.0, dt=0.01)
    stack = tr.final_controller_state[1][0].stack
    theta_true = jnp.array([0.1, 5.0, 0.25])
    residuals = jnp.where(stack.mask[:, None], stack.residuals(theta_true), 0.0)
    assert int(stack.count) >= 3
    assert float(tr.xs[-1, 0]) > 17.0  # accelerating: the pairing matters
    # midpoint pairing under ZOH: O(dt^2) per target, 1.6e-8 m/s^2 here (the backward pairing leaves 1.1e-4)
    assert float(jnp.max(jnp.abs(residuals))) < 1e-6, float(jnp.max(jnp.abs(residuals)))


def test_gains_are_traced_leaves_no_recompile():
    plant = _acc_plant()

    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def u_of(ctrl):
        return ctrl.sample(jnp.zeros(()), jnp.array([20.0, V_LEAD, 30.0]), (), ())[0]

    ctrl = _acc_filter(plant, [0.8, 0.8])
    u_of(ctrl)
    u_of(eqx.tree_at(lambda c: c.barriers[0].gains, ctrl, jnp.array([0.5, 1.2])))


def test_controller_without_rows_returns_the_nominal_control():
    ctrl = QPController(model=CHAIN)
    u, _, diag = eqx.filter_jit(ctrl.sample)(jnp.zeros(()), jnp.zeros(3), (), ())
    np.testing.assert_array_equal(u, jnp.zeros(1))
    assert diag.barrier.shape == (0,)


def test_two_clfs_and_a_polytope_take_the_active_set_path_and_match_scipy():
    from scipy.optimize import minimize

    a, b, rate, l = jnp.array([1.0, 0.0]), jnp.array([0.0, 2.0]), 1.5, jnp.array([3.0, 10.0])
    clfs = (Lyapunov(lambda t, x, p: jnp.sum((x - p) ** 2), rate=rate, params=a),
            Lyapunov(lambda t, x, p: jnp.sum((x - p) ** 2), rate=rate, params=b))
    A_u = jnp.array([[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]])  # |u1| + |u2| <= 1
    ctrl = QPController(model=SINGLE_INTEGRATOR, clfs=clfs, slack_weights=l, input_polytope=(A_u, jnp.ones(4)))
    assert ctrl._path() == "active_set"
    x = jnp.array([-0.5, 0.7])
    u, _, diag = eqx.filter_jit(ctrl.sample)(jnp.zeros(()), x, (), ())

    # The same QP from hand-derived rows: L_gV_i = 2 (x - c_i), L_fV_i = 0; z = [u, rho].
    H = np.diag([2.0, 2.0, 2 * float(l[0]), 2 * float(l[1])])
    objective, jac = (lambda z: 0.5 * z @ H @ z), (lambda z: H @ z)

    cons = [{"type": "ineq", "fun": lambda z, c=c, i=i: z[2 + i] - (2 * np.dot(np.asarray(x - c), z[:2]) + rate * float(jnp.sum((x - c) ** 2)))}
            for i, c in enumerate((a, b))]
    cons.append({"type": "ineq", "fun": lambda z: 1.0 - np.asarray(A_u) @ z[:2]})
    ref = minimize(objective, np.array([0.0, 0.0, 10.0, 10.0]), jac=jac, constraints=cons, method="SLSQP",
                   options={"ftol": 1e-13, "maxiter": 500})
    assert ref.success, ref.message
    np.testing.assert_allclose(u, ref.x[:2], atol=1e-6)
    assert float(jnp.sum(jnp.abs(u))) == pytest.approx(1.0, abs=1e-9)  # the polytope is active
    assert int(diag.qp_status) == 0
