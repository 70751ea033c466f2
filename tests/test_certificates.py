"""Tests for qpclbf_jax.certificates: CARE, RES-CLF (2.27)-(2.33), CLF/CBF rows, PWMNC (2.39)."""

import equinox as eqx
import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from jax.test_util import check_grads

import qpclbf_jax.certificates as cert

SQRT3 = np.sqrt(3.0)


def _random_care(rng, n, m):
    """A well-conditioned stabilisable CARE problem (A, B, Q, R)."""
    A = rng.normal(size=(n, n)) / np.sqrt(n)
    B = rng.normal(size=(n, m))
    M = rng.normal(size=(n, n))
    N = rng.normal(size=(m, m))
    return A, B, M @ M.T / n + 0.5 * np.eye(n), N @ N.T / m + np.eye(m)


def _random_care_batch(seed, batch, n, m):
    rng = np.random.default_rng(seed)
    return tuple(np.stack(x) for x in zip(*[_random_care(rng, n, m) for _ in range(batch)], strict=True))


_solve_care_batched = jax.jit(jax.vmap(cert.solve_care))
_residual_batched = jax.vmap(cert.care_residual)


# ---------------------------------------------------------------- CARE


@pytest.mark.parametrize("n, m, batch", [(4, 2, 16), (12, 3, 4)])
def test_care_residual_and_scipy(n, m, batch):
    A, B, Q, R = _random_care_batch(n, batch, n, m)
    P = np.asarray(_solve_care_batched(A, B, Q, R))
    res = np.abs(np.asarray(_residual_batched(A, B, Q, R, P))).max(axis=(1, 2))
    assert np.all(res <= 1e-10), res
    for i in range(batch):
        P_ref = scipy.linalg.solve_continuous_are(A[i], B[i], Q[i], R[i])
        np.testing.assert_allclose(P[i], P_ref, rtol=1e-9, atol=1e-9)
        np.testing.assert_array_equal(P[i], P[i].T)
        K = np.linalg.solve(R[i], B[i].T @ P[i])
        assert np.linalg.eigvals(A[i] - B[i] @ K).real.max() < 0  # stabilising solution


def test_care_closed_form_double_integrator():
    F, G = cert.integrator_chain(2)
    q = np.array([[1.0, 1.0], [4.0, 0.5], [0.1, 9.0], [2.5, 1e-3]])
    P_general = jax.vmap(lambda qd: cert.solve_care(F, G, jnp.diag(qd), jnp.eye(1)))(q)
    P_closed = jax.vmap(cert.care_integrator_chain)(q)
    np.testing.assert_allclose(P_general, P_closed, rtol=1e-12, atol=1e-12)
    # Q = I: P = [[sqrt3, 1], [1, sqrt3]] with eigenvalues sqrt3 -+ 1 (spec §3 step 2).
    np.testing.assert_allclose(P_closed[0], [[SQRT3, 1.0], [1.0, SQRT3]], rtol=1e-14)
    np.testing.assert_allclose(np.linalg.eigvalsh(P_closed[0]), [SQRT3 - 1, SQRT3 + 1], rtol=1e-14)
    # r = 1: -P^2 + q = 0.
    np.testing.assert_allclose(cert.care_integrator_chain(jnp.array([4.0])), [[2.0]])
    F1, G1 = cert.integrator_chain(1)
    np.testing.assert_allclose(cert.solve_care(F1, G1, 4.0 * jnp.eye(1), jnp.eye(1)), [[2.0]], rtol=1e-13)


def test_care_gradients_vs_finite_differences():
    A, B, Q, R = _random_care(np.random.default_rng(1), 3, 2)
    # A, B directly; Q and R through a symmetric parametrisation (they are validated as symmetric).
    sym = lambda S: S + S.T
    f = lambda A, B, SQ, SR: cert.solve_care(A, B, Q + sym(SQ), R + sym(SR))
    zQ, zR = np.zeros_like(Q), np.zeros_like(R)
    check_grads(f, (A, B, zQ, zR), order=1, modes=["fwd", "rev"], eps=1e-6, atol=1e-6, rtol=1e-6)

    # Explicit central differences of a scalar loss along random symmetric directions.
    rng = np.random.default_rng(2)
    W = rng.normal(size=Q.shape)
    loss = lambda A, B, Q, R: jnp.sum(W * cert.solve_care(A, B, Q, R))
    grads = jax.grad(loss, argnums=(0, 1, 2, 3))(A, B, Q, R)
    args = [A, B, Q, R]
    eps = 1e-6
    for i, g in enumerate(grads):
        d = rng.normal(size=args[i].shape)
        if i >= 2:
            d = d + d.T
        plus = [a + eps * d if j == i else a for j, a in enumerate(args)]
        minus = [a - eps * d if j == i else a for j, a in enumerate(args)]
        fd = (loss(*plus) - loss(*minus)) / (2 * eps)
        np.testing.assert_allclose(np.sum(np.asarray(g) * d), fd, rtol=1e-6, atol=1e-8)


def test_care_grad_of_vmap():
    A, B, Q, R = _random_care_batch(3, 3, 3, 1)
    loss = lambda A: jnp.sum(jax.vmap(cert.solve_care)(A, B, Q, R) ** 2)
    g = jax.grad(loss)(A)
    d = np.random.default_rng(4).normal(size=A.shape)
    fd = (loss(A + 1e-6 * d) - loss(A - 1e-6 * d)) / 2e-6
    np.testing.assert_allclose(np.sum(np.asarray(g) * d), fd, rtol=1e-6)


# ---------------------------------------------------------------- RES-CLF


def _identity_227(clf):
    F, G = clf.F, jnp.reshape(clf.G, (clf.F.shape[0], -1))
    Pg, D, g = clf.P_gamma, clf.D_gamma, clf.gamma
    return F.T @ Pg + Pg @ F - Pg @ G @ G.T @ Pg / g + D @ clf.Q @ D / g


@pytest.mark.parametrize("n, m", [(2, 1), (3, 1), (4, 2)])
def test_resclf_identity_227(n, m):
    rng = np.random.default_rng(n + m)
    M = rng.normal(size=(n, n))
    Q = M @ M.T / n + 0.5 * np.eye(n)
    G = None if m == 1 else cert.integrator_chain(n // m, m)[1]
    gammas = jnp.array([0.5, 1.0, 2.0, 7.5])
    residual = jax.vmap(lambda g: _identity_227(cert.rapid_exponential_clf(Q, g, G=G)))(gammas)
    assert np.abs(np.asarray(residual)).max() <= 1e-12


def test_resclf_worked_example():
    clf = cert.rapid_exponential_clf(jnp.eye(2), 2.0)
    np.testing.assert_allclose(clf.P, [[SQRT3, 1.0], [1.0, SQRT3]], rtol=1e-13)
    np.testing.assert_allclose(clf.P_gamma, [[SQRT3 / 4, 0.5], [0.5, SQRT3]], rtol=1e-13)
    np.testing.assert_allclose(clf.D_gamma, np.diag([0.5, 1.0]))
    np.testing.assert_allclose(clf.alpha3, 1.0 / (1.0 + SQRT3), rtol=1e-13)  # ≈ 0.366025, not from P_gamma
    np.testing.assert_allclose(clf.decay_rate, 1.0 / (2.0 * (1.0 + SQRT3)), rtol=1e-13)
    xi = jnp.array([0.3, -1.2])
    np.testing.assert_allclose(clf.value(xi), xi @ clf.P_gamma @ xi)
    assert clf.lie_derivatives(xi)[1].shape == ()  # scalar input by default


def test_resclf_lie_derivatives_match_autodiff():
    Q = np.diag([2.0, 0.5, 1.0, 3.0])
    F, G = cert.integrator_chain(2, 2)
    clf = cert.rapid_exponential_clf(Q, 0.7, F=F, G=G)
    xi = jnp.array([0.3, -1.0, 0.5, 2.0])
    LFV, LGV = clf.lie_derivatives(xi)
    gradV = jax.grad(clf.value)(xi)
    np.testing.assert_allclose(LFV, gradV @ (F @ xi), rtol=1e-13)
    np.testing.assert_allclose(LGV, gradV @ G, rtol=1e-13)
    assert LGV.shape == (2,)


def test_resclf_gamma_gradient():
    xi = jnp.array([0.4, -0.9])
    Q = jnp.diag(jnp.array([1.0, 2.0]))

    def loss(gamma):
        clf = cert.rapid_exponential_clf(Q, gamma)
        psi0, psi1 = clf.rclf_row(xi, 1.5)
        return psi0 + psi1**2 + clf.value(xi)

    for g0 in (0.5, 2.0):
        fd = (loss(g0 + 1e-6) - loss(g0 - 1e-6)) / 2e-6
        np.testing.assert_allclose(jax.grad(loss)(g0), fd, rtol=1e-7)
    # gamma as a leaf of a prebuilt module.
    clf = cert.rapid_exponential_clf(Q, 2.0)
    check_grads(lambda g: eqx.tree_at(lambda c: c.gamma, clf, g).value(xi), (2.0,), order=1, modes=["rev"])


def test_resclf_gamma_change_does_not_retrace():
    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def psi(clf, xi):
        return clf.rclf_row(xi, 1.0)

    xi = jnp.array([1.0, 0.5])
    for g in (0.5, 1.0, 3.0):
        psi(cert.rapid_exponential_clf(jnp.eye(2), g), xi)


# ---------------------------------------------------------------- CLF rows


def test_psi1_zero_implies_psi0_nonpositive():
    """Spec §3: where Psi1 = 0, Psi0 <= 0 for any Kr >= 0, so the PWMNC never divides by zero."""
    rng = np.random.default_rng(5)
    xis, krs = rng.normal(size=(200, 2)) * 3.0, rng.uniform(0.0, 10.0, size=200)
    for gamma, Q in [(2.0, np.eye(2)), (0.3, np.diag([3.0, 0.2])), (5.0, np.array([[2.0, 0.5], [0.5, 1.0]]))]:
        clf = cert.rapid_exponential_clf(Q, gamma)
        w = clf.P_gamma @ clf.G  # Psi1 = 2 xi^T w

        def one(xi, kr, clf=clf, w=w):
            xi = xi - w * (w @ xi) / (w @ w)  # project onto ker(G^T P_gamma)
            psi0, psi1 = clf.rclf_row(xi, kr)
            return psi0, psi1, clf.value(xi), cert.pwmnc(psi0, psi1)

        psi0, psi1, V, m = jax.vmap(one)(xis, krs)
        assert np.abs(psi1).max() < 1e-12
        assert np.all(psi0 <= 1e-12 * (1.0 + V))
        np.testing.assert_array_equal(m, 0.0)


def test_feasible_input_satisfies_233():
    """Spec §3: v = -(1/gamma) G^T P_gamma xi satisfies the CLF condition (2.33) for every xi."""
    clf = cert.rapid_exponential_clf(jnp.diag(jnp.array([1.0, 4.0])), 0.8)
    xis = np.random.default_rng(6).normal(size=(300, 2)) * 5.0

    def margin(xi):
        psi0, psi1 = clf.rclf_row(xi, 0.0)
        v = -(clf.G @ clf.P_gamma @ xi) / clf.gamma
        return psi0 + psi1 * v, clf.value(xi)

    lhs, V = jax.vmap(margin)(xis)
    assert np.all(lhs <= 1e-12 * (1.0 + V))
    # ... and the robust row is tighter by exactly Kr |L_G V|.
    psi0_r, psi1 = clf.rclf_row(xis[0], 2.0)
    psi0, _ = clf.rclf_row(xis[0], 0.0)
    np.testing.assert_allclose(psi0_r - psi0, 2.0 * abs(psi1), rtol=1e-13)


def test_rclf_row_and_standard_form():
    LGV = jnp.array([2.0, -1.0])
    psi0, psi1 = cert.rclf_row(1.0, LGV, 3.0, 0.5, cert.robust_term_norm(LGV, 2.0))
    np.testing.assert_allclose(psi0, 1.0 + 1.5 + 2.0 * np.sqrt(5.0))
    np.testing.assert_allclose(psi1, [2.0, -1.0])
    A, b = cert.clf_row_standard(psi0, psi1)
    v, rho = np.array([0.3, -0.7]), 0.9
    np.testing.assert_allclose(A @ np.r_[v, rho] - b, [psi0 + psi1 @ v - rho])
    A1, b1 = cert.clf_row_standard(psi0, psi1, slack_first=True)
    np.testing.assert_allclose(A1 @ np.r_[rho, v] - b1, [psi0 + psi1 @ v - rho])
    A0, b0 = cert.clf_row_standard(psi0, psi1, with_slack=False)
    assert A0.shape == (1, 2) and b0.shape == (1,)
    # scalar psi1 (Chapter 2 table): [Psi1, -1], c = -Psi0.
    A2, b2 = cert.clf_row_standard(jnp.asarray(2.0), jnp.asarray(3.0))
    np.testing.assert_allclose(A2, [[3.0, -1.0]])
    np.testing.assert_allclose(b2, [-2.0])
    # robust term is gradient-safe at L_G V = 0
    assert np.isfinite(jax.grad(cert.robust_term_norm)(jnp.zeros(2), 1.0)).all()


def test_quadratic_clf_chapter3_block_form():
    F, G = cert.integrator_chain(2, 2)
    clf = cert.quadratic_clf(jnp.eye(4), 1.0, F=F, G=G)
    P1 = np.array([[SQRT3, 1.0], [1.0, SQRT3]])
    np.testing.assert_allclose(clf.P, np.kron(P1, np.eye(2)), rtol=1e-12, atol=1e-12)  # ch3 spec §4.3 test vector
    zeta = jnp.array([0.1, -0.2, 0.3, 0.4])
    psi0, psi1 = clf.rclf_row(zeta, robust_term=0.7)
    LFV, LGV = clf.lie_derivatives(zeta)
    np.testing.assert_allclose(psi0, LFV + clf.value(zeta) + 0.7)
    np.testing.assert_allclose(psi1, 2.0 * G.T @ clf.P @ zeta)


# ---------------------------------------------------------------- PWMNC

_pwmnc = jax.jit(cert.pwmnc)


@settings(max_examples=60, deadline=None)
@given(
    st.floats(1e-3, 1e3),
    st.lists(st.floats(-1e2, 1e2), min_size=3, max_size=3).filter(lambda v: np.linalg.norm(v) > 1e-3),
)
def test_pwmnc_active_constraint(psi0, psi1):
    psi1 = jnp.asarray(psi1)
    m = _pwmnc(jnp.asarray(psi0), psi1)
    np.testing.assert_allclose(psi0 + psi1 @ m, 0.0, atol=1e-12 * psi0)
    # min-norm: ||m|| is the distance from 0 to the half-space psi0 + psi1^T u <= 0.
    np.testing.assert_allclose(jnp.linalg.norm(m), psi0 / jnp.linalg.norm(psi1), rtol=1e-12)


def test_pwmnc_inactive_and_degenerate():
    np.testing.assert_array_equal(cert.pwmnc(-1.0, jnp.array([1.0, 2.0])), 0.0)
    np.testing.assert_array_equal(cert.pwmnc(0.0, 2.0), 0.0)
    np.testing.assert_array_equal(cert.pwmnc(5.0, 0.0), 0.0)  # Psi1 = 0: no division
    np.testing.assert_array_equal(cert.pwmnc(5.0, jnp.zeros(3)), 0.0)
    np.testing.assert_array_equal(cert.pwmnc(5.0, 1e-13), 0.0)  # |Psi1|^2 < 1e-24
    np.testing.assert_allclose(cert.pwmnc(2.0, 4.0), -0.5)
    assert cert.pwmnc(2.0, 4.0).shape == () and cert.pwmnc(2.0, jnp.ones(2)).shape == (2,)


def test_pwmnc_gradients():
    for psi1 in (jnp.asarray(0.0), jnp.zeros(2)):  # no NaN at Psi1 = 0
        g0, g1 = jax.grad(lambda a, b: jnp.sum(cert.pwmnc(a, b)), argnums=(0, 1))(1.0, psi1)
        assert np.isfinite(g0) and np.all(np.isfinite(g1))
    check_grads(cert.pwmnc, (0.7, jnp.array([0.5, -2.0])), order=1, modes=["fwd", "rev"])


# ---------------------------------------------------------------- CBF rows and Lie derivatives


def test_lie_derivatives_match_jacobian():
    h_fn = lambda x: jnp.array([1.0 - x @ x, jnp.sin(x[0]) * x[2]])
    f_fn = lambda x: jnp.array([x[1], -x[0] + x[2] ** 2, jnp.cos(x[1])])
    g_fn = lambda x: jnp.array([[1.0, x[0]], [0.0, 1.0], [x[2], 0.5]])
    x = jnp.array([0.3, -0.4, 1.1])
    h, Lfh, Lgh = cert.lie_derivatives(h_fn, f_fn, g_fn, x)
    J = jax.jacfwd(h_fn)(x)
    np.testing.assert_allclose(h, h_fn(x))
    np.testing.assert_allclose(Lfh, J @ f_fn(x), rtol=1e-13)
    np.testing.assert_allclose(Lgh, J @ g_fn(x), rtol=1e-13)
    # scalar barrier, vector g: Lgh scalar
    _, _, Lgh1 = cert.lie_derivatives(lambda x: x @ x, f_fn, lambda x: jnp.ones(3), x)
    np.testing.assert_allclose(Lgh1, 2.0 * jnp.sum(x))


def test_zcbf_row_signs():
    A, b = cert.zcbf_row(0.5, -1.0, jnp.array([2.0, -3.0]), 4.0)
    np.testing.assert_allclose(A, [[-2.0, 3.0]])
    np.testing.assert_allclose(b, [-1.0 + 2.0])  # Lfh + alpha h
    u = jnp.array([0.1, 0.2])
    # A u <= b  <=>  Lfh + Lgh u >= -alpha h
    assert bool(A @ u <= b) == bool(-1.0 + jnp.array([2.0, -3.0]) @ u >= -4.0 * 0.5)
    A2, b2 = cert.zcbf_row(jnp.array([1.0, 2.0]), jnp.array([0.0, 1.0]), jnp.array([1.0, -1.0]), lambda h: h**3)
    np.testing.assert_allclose(A2, [[-1.0], [1.0]])
    np.testing.assert_allclose(b2, [1.0, 9.0])


def _safety_filter(A, b, u_nom):
    # Closest input to u_nom with a^T u <= b (one row): the PWMNC of the shifted row.
    a, c = A[0], b[0]
    return u_nom + cert.pwmnc(a @ u_nom - c, a)


@pytest.mark.parametrize("sign, safe", [(1.0, True), (-1.0, False)])
def test_zcbf_keeps_single_integrator_safe(sign, safe):
    """x' = u, h = 1 - a^T x; the ZCBF-filtered controller keeps h >= 0 (and a flipped row does not)."""
    a_vec, alpha, dt = jnp.array([0.6, 0.8]), 2.0, 1e-2
    h_fn = lambda x: 1.0 - a_vec @ x
    f_fn = lambda x: jnp.zeros(2)
    g_fn = lambda x: jnp.eye(2)

    def step(x, _):
        h, Lfh, Lgh = cert.lie_derivatives(h_fn, f_fn, g_fn, x)
        A, b = cert.zcbf_row(h, Lfh, Lgh, alpha)
        u = _safety_filter(sign * A, sign * b, 3.0 * (jnp.array([4.0, 4.0]) - x))
        return x + dt * u, h

    _, hs = jax.lax.scan(step, jnp.zeros(2), None, length=400)
    if safe:
        assert hs.min() >= -1e-9  # exact for a linear h under explicit Euler when alpha dt < 1
        assert hs[-1] < 1e-3  # the nominal controller does push against the boundary
    else:
        assert hs.min() < -0.1


def test_zcbf_circle_with_class_k():
    dt = 1e-3
    h_fn = lambda x: 1.0 - x @ x

    def step(x, _):
        h, Lfh, Lgh = cert.lie_derivatives(h_fn, lambda x: jnp.zeros(2), lambda x: jnp.eye(2), x)
        A, b = cert.zcbf_row(h, Lfh, Lgh, lambda h: 5.0 * h + h**3)
        return x + dt * _safety_filter(A, b, jnp.array([3.0, 1.0])), h

    _, hs = jax.lax.scan(step, jnp.array([0.0, 0.2]), None, length=1500)
    assert hs.min() >= -1e-4 and hs[-1] < 1e-2


def test_ecbf_gains_and_worked_rows():
    np.testing.assert_allclose(cert.ecbf_gains_from_poles(jnp.array([5.0, 5.0])), [10.0, 25.0])
    np.testing.assert_allclose(cert.ecbf_gains_from_poles(jnp.array([1.0, 2.0, 3.0])), [6.0, 11.0, 6.0])
    # Underwater vehicle (ch5 spec §4.1): X = [x, x'], F_b = [X2, xdd_d], G_b = [0, 1], h1 = xbar - x
    # gives the row v <= -xdd_d - k1 x' + k2 (xbar - x); h2 = x - xlow gives v >= -xdd_d - k1 x' - k2 (x - xlow).
    xbar, xlow, xdd_d, K = 2.0, -1.0, 0.3, jnp.array([10.0, 25.0])
    X = jnp.array([1.2, -0.4])
    f_fn = lambda X: jnp.array([X[1], xdd_d])
    g_fn = lambda X: jnp.array([0.0, 1.0])
    h_fn = lambda X: jnp.array([xbar - X[0], X[0] - xlow])
    hd, Lg = cert.ecbf_lie_derivatives(h_fn, f_fn, g_fn, X, 2)
    np.testing.assert_allclose(hd, [[xbar - X[0], -X[1], -xdd_d], [X[0] - xlow, X[1], xdd_d]])
    A, b = cert.exponential_cbf_row(hd, Lg, K)
    np.testing.assert_allclose(A, [[1.0], [-1.0]])
    np.testing.assert_allclose(b[0], -xdd_d - K[0] * X[1] + K[1] * (xbar - X[0]))
    np.testing.assert_allclose(-b[1], -xdd_d - K[0] * X[1] - K[1] * (X[0] - xlow))
    # Mass-damper (r = 1): h1 = vbar - v, F_b = [vd_dot], G_b = [1]: v_opt <= k1 (vbar - v) - vd_dot.
    hd1, Lg1 = cert.ecbf_lie_derivatives(
        lambda X: 1.5 - X[0], lambda X: jnp.array([0.2]), lambda X: jnp.ones(1), jnp.array([1.0]), 1
    )
    A1, b1 = cert.exponential_cbf_row(hd1, Lg1, jnp.array([10.0]))
    np.testing.assert_allclose(A1, [[1.0]])
    np.testing.assert_allclose(b1, [10.0 * 0.5 - 0.2])
    A1z, b1z = cert.zcbf_row(hd1[0], hd1[1], Lg1, 10.0)
    np.testing.assert_allclose(A1, A1z)
    np.testing.assert_allclose(b1, b1z)


def test_ecbf_keeps_double_integrator_safe():
    """x'' = u, h = 1 - x (relative degree 2), poles 5, 5; the nominal input drives x to 3."""
    dt = 1e-3
    K = cert.ecbf_gains_from_poles(jnp.array([5.0, 5.0]))
    f_fn = lambda X: jnp.array([X[1], 0.0])
    g_fn = lambda X: jnp.array([[0.0], [1.0]])

    def step(X, _):
        hd, Lg = cert.ecbf_lie_derivatives(lambda X: 1.0 - X[0], f_fn, g_fn, X, 2)
        A, b = cert.exponential_cbf_row(hd, Lg, K)
        u = _safety_filter(A, b, jnp.array([20.0 * (3.0 - X[0]) - 5.0 * X[1]]))
        return X + dt * f_fn(X) + dt * g_fn(X) @ u, hd[0]

    _, hs = jax.lax.scan(step, jnp.array([0.0, 0.0]), None, length=3000)
    assert hs.min() >= -1e-3 and hs[-1] < 1e-2


def test_control_bound_rows_and_virtual_input_bounds():
    A, b = cert.control_bound_rows(jnp.array([1.0, 2.0]), jnp.array([-0.5, -3.0]))
    np.testing.assert_allclose(A, np.r_[np.eye(2), -np.eye(2)])
    np.testing.assert_allclose(b, [1.0, 2.0, 0.5, 3.0])
    u_s, u_max = 0.7, 2.0
    for b0 in (2.0, -0.5):
        lo, hi = cert.virtual_input_bounds(u_s, b0, u_max)
        u_star = lambda v, b0=b0: (u_s - v) / b0  # (2.6)
        np.testing.assert_allclose(sorted([u_star(lo), u_star(hi)]), [-u_max, u_max])
        # the same bounds through the affine rows: u* = u_s/b0 + (-1/b0) v
        A, b = cert.control_bound_rows(u_max, input_map=jnp.array([[-1.0 / b0]]), input_offset=u_s / b0)
        for v, inside in ((lo + 1e-9, True), (hi - 1e-9, True), (lo - 1e-3, False), (hi + 1e-3, False)):
            assert bool(jnp.all(A @ jnp.array([v]) <= b)) == inside
    # pad_columns embeds rows into [v, rho]
    np.testing.assert_allclose(cert.pad_columns(jnp.ones((2, 1)), after=1), [[1.0, 0.0], [1.0, 0.0]])


# ---------------------------------------------------------------- validation and API


def test_validation_errors():
    with pytest.raises(ValueError, match="Q.*symmetric"):
        cert.rapid_exponential_clf(jnp.array([[1.0, 0.5], [0.0, 1.0]]), 1.0)
    with pytest.raises(ValueError, match="Q.*positive definite"):
        cert.rapid_exponential_clf(jnp.diag(jnp.array([1.0, -1.0])), 1.0)
    with pytest.raises(ValueError, match="gamma.*> 0"):
        cert.rapid_exponential_clf(jnp.eye(2), 0.0)
    with pytest.raises(ValueError, match="Q.*square"):
        cert.rapid_exponential_clf(jnp.ones((2, 3)), 1.0)
    with pytest.raises(ValueError, match="integrator chain"):
        cert.rapid_exponential_clf(jnp.eye(2), 1.0, F=jnp.eye(2))
    with pytest.raises(ValueError, match="B.*shape"):
        cert.solve_care(jnp.eye(3), jnp.ones((2, 1)), jnp.eye(3), jnp.eye(1))
    with pytest.raises(ValueError, match="R.*positive definite"):
        cert.solve_care(jnp.eye(2), jnp.ones((2, 1)), jnp.eye(2), -jnp.eye(1))
    with pytest.raises(ValueError, match="Lgh"):
        cert.zcbf_row(jnp.ones(2), jnp.ones(2), jnp.ones(3), 1.0)
    with pytest.raises(ValueError, match="gains"):
        cert.exponential_cbf_row(jnp.ones(3), jnp.ones(1), jnp.ones(3))
    with pytest.raises(ValueError, match="b0"):
        cert.virtual_input_bounds(0.0, 0.0, 1.0)
    with pytest.raises(ValueError, match="u_min"):
        cert.control_bound_rows(1.0, 2.0)
    # value checks are skipped on tracers, so builders stay jittable
    jax.jit(lambda g: cert.rapid_exponential_clf(jnp.eye(2), g).value(jnp.ones(2)))(1.0)


def test_every_export_has_a_docstring():
    for name in cert.__all__:
        obj = getattr(cert, name)
        assert obj.__doc__ and obj.__doc__.strip(), name
