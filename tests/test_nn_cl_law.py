r"""The NN-CL law (2.60)–(2.62) of `QPARCLBF` against the Lyapunov derivative of Theorem 2's proof, (2.64)–(2.69).

Composite Lyapunov function (2.64), for any fixed ideal weights $W^*$ (the identity below is calculus, so any $W^*$ works):

$$V = \tfrac12\mathrm{tr}(\tilde W_1^T\eta_1^{-1}\tilde W_1) + \tfrac12\tilde W_2^T\eta_2^{-1}\tilde W_2
 + \tfrac12\xi^TP_\gamma\xi,\qquad
\tilde W_i = \hat W_i - W_i^*,\ \eta_1 = \eta_{a1} = \eta_{b1},\ \eta_2 = \eta_{a2} = \eta_{b2}.$$

Along the library's closed loop (true plant with $\theta \ne \theta^*$, $b \ne b_0$ and a disturbance), the change of $V$
over every
control interval is compared with the integral of the thesis's (2.65)–(2.66),
$\dot V = \mathrm{tr}(\tilde W_1^T\eta_1^{-1}\dot{\hat W}_1) + \tilde W_2^T\eta_2^{-1}\dot{\hat W}_2 + \xi^TP_\gamma\dot\xi$,
where $\dot{\hat W}_{1,2}$ are the laws (2.61)–(2.62) written here in NumPy from the spec (Ch.2 §5.3–5.4), and $\dot\xi$ is
the true error dynamics (2.12): $\dot\xi = F\xi + B(v_{opt} + v_{ad} - G + D)$ with $G = f(x) + (b - b_0)u$, $D = -d$.
At each sample ($t_k^+$) the thesis's bound (2.69), relaxed by the QP's slack $\rho$ (the QP (2.63) is soft),
$$\dot V \le -\tfrac{\alpha_3}{2\gamma}\xi^TP_\gamma\xi - K_r\lvert\xi^TP_\gamma B\rvert + \tfrac12\rho
 + \xi^TP_\gamma B(v_{ad} - G + D) + \mathrm{tr}(\tilde W_1^T\eta_1^{-1}\dot{\hat W}_1) + \tilde W_2^T\eta_2^{-1}\dot{\hat W}_2,$$
must hold (equality when the RCLF row is active).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qpclbf_jax.certificates import rapid_exponential_clf
from qpclbf_jax.controllers import QPARCLBF
from qpclbf_jax.plants import InvertedPendulum
from qpclbf_jax.sim import SinusoidDisturbance, SinusoidReference, simulate

DT, T_FINAL = 1e-3, 0.6
GAMMA, KR, L, UMAX, BETA = 1.0, 0.4, 20.0, 3.0, 100.0
ETA1, ETA2, ETA_E = 0.8, 2.0, 0.5
B0, B_IN, B_SIGMA = 1.0, 1.0, 1.0
REF = (0.5, 1.0)
PLANT = InvertedPendulum().perturbed(0.3, -0.2)  # θ = 1.3 θ*, b = 0.8
DIST = (0.3, 2.0)  # d(t) = 0.3 sin 2t


def _sigmoid(Z):
    return 1.0 / (1.0 + np.exp(-Z))


def _hidden(W1, z):
    Z = W1.T @ z
    s = _sigmoid(Z)
    sigma = np.concatenate([[B_SIGMA], s])
    dsigma = np.vstack([np.zeros((1, Z.size)), np.diag(s * (1 - s))])
    return Z, sigma, dsigma


def _law(W1, W2, xi, s, z, zs, Ms, mask):
    """(2.61)–(2.62) from the spec, with the stored points evaluated with the current weights."""
    _, sigma, dsigma = _hidden(W1, z)
    dW1 = -ETA1 * s * np.outer(z, W2 @ dsigma) - ETA1 * ETA_E * np.linalg.norm(xi) * W1
    dW2 = -ETA2 * s * (sigma - dsigma @ (W1.T @ z)) - ETA2 * ETA_E * np.linalg.norm(xi) * W2
    for zi, Mi, valid in zip(zs, Ms, mask, strict=True):
        if not valid:
            continue
        _, sigma_i, dsigma_i = _hidden(W1, zi)
        eps_i = W2 @ sigma_i - Mi
        dW1 -= ETA1 * eps_i * np.outer(zi, W2 @ dsigma_i)
        dW2 -= ETA2 * eps_i * (sigma_i - dsigma_i @ (W1.T @ zi))
    return dW1, dW2


def _reference(t):
    a, w = REF
    return np.array([a * np.sin(w * t), a * w * np.cos(w * t)]), -a * w**2 * np.sin(w * t)


def _true_x2_dot(x, u, t):
    theta, b = np.asarray(PLANT.theta), float(PLANT.b)
    return theta[0] * np.sin(x[0]) + theta[1] * x[1] * abs(x[1]) + b * u + DIST[0] * np.sin(DIST[1] * t)


@pytest.fixture(scope="module")
def run():
    W1_0, _ = QPARCLBF.initial_weights(jax.random.PRNGKey(3), hidden=6, scale=3.0)
    W2_0 = 0.3 * jax.random.normal(jax.random.PRNGKey(4), (7,))
    ctrl = QPARCLBF(reference=SinusoidReference(*REF), clf=rapid_exponential_clf(jnp.eye(2), GAMMA), robust_gain=KR,
                    slack_weight=L, u_max=UMAX, barrier_gain=BETA, W1_0=W1_0, W2_0=W2_0, eta_a1=ETA1, eta_b1=ETA1,
                    eta_a2=ETA2, eta_b2=ETA2, eta_e=ETA_E, b0=B0, bias_input=B_IN, bias_hidden=B_SIGMA, v_min=-3.0, v_max=3.0)
    traj = simulate(PLANT, ctrl, jnp.array([0.2, -0.3]), t_final=T_FINAL, dt=DT, substeps=2,
                    disturbance=SinusoidDisturbance(*DIST))
    assert not bool(traj.diverged)
    P_gamma = np.asarray(ctrl.clf.P_gamma)
    rng = np.random.default_rng(0)
    W1_star = np.asarray(W1_0) + rng.normal(size=W1_0.shape)
    W2_star = rng.normal(size=W2_0.shape)
    return traj, P_gamma, W1_star, W2_star


def _terms(traj, P_gamma, W1_star, W2_star, k, at_end):
    """V and the thesis's V̇ on interval k, at t_k^+ (at_end False) or at t_{k+1}^- (True)."""
    i = k + 1 if at_end else k
    t = float(traj.ts[k]) + (DT if at_end else 0.0)
    x = np.asarray(traj.xs[i]) if i < traj.xs.shape[0] else np.asarray(traj.final_x)
    W1, W2 = (np.asarray(w[i]) for w in traj.controller_states) if i < traj.xs.shape[0] else \
        (np.asarray(w) for w in traj.final_controller_state[0])
    u = float(traj.us[k, 0])  # held on [t_k, t_{k+1})
    d = traj.discrete_states  # after sample k: the stack used on interval k
    zs, Ms, mask = np.asarray(d.stack.regressors[k, :, 0, :]), np.asarray(d.stack.targets[k, :, 0]), np.asarray(d.stack.mask[k])
    (yd, yd_dot), yd_ddot = _reference(t)
    xi = np.array([yd - x[0], yd_dot - x[1]])
    s = (P_gamma @ xi)[1]  # ξᵀP_γB
    z = np.array([B_IN, x[0], x[1], u])  # inside the interval the law sees the applied u (module docstring)
    dW1, dW2 = _law(W1, W2, xi, s, z, zs, Ms, mask)
    xi_dot = np.array([xi[1], yd_ddot - _true_x2_dot(x, u, t)])
    W1t, W2t = W1 - W1_star, W2 - W2_star
    V = 0.5 * np.sum(W1t * W1t) / ETA1 + 0.5 * W2t @ W2t / ETA2 + 0.5 * xi @ P_gamma @ xi
    weights_part = np.sum(W1t * dW1) / ETA1 + W2t @ dW2 / ETA2
    return dict(V=V, Vdot=weights_part + xi @ P_gamma @ xi_dot, weights_part=weights_part, xi=xi, s=s, x=x, u=u, t=t,
                yd_ddot=yd_ddot, W1=W1, W2=W2)


def test_lyapunov_derivative_matches_finite_differences(run):
    """ΔV over each interval equals the trapezoidal integral of the thesis's V̇ to O(Δt³) (2.3e-6 of max|ΔV| here)."""
    traj, P_gamma, W1s, W2s = run
    n = traj.xs.shape[0]
    dV, integral, weights = [], [], []
    for k in range(n - 1):
        a = _terms(traj, P_gamma, W1s, W2s, k, False)
        b = _terms(traj, P_gamma, W1s, W2s, k, True)
        dV.append(b["V"] - a["V"])
        integral.append(0.5 * DT * (a["Vdot"] + b["Vdot"]))
        weights.append(0.5 * DT * (a["weights_part"] + b["weights_part"]))
    dV, integral, weights = map(np.array, (dV, integral, weights))
    scale = np.abs(dV).max()
    err = np.abs(dV - integral)
    assert err.max() < 2e-5 * scale, (err.max(), scale)  # measured 2.3e-6 relative (trapezoid, Δt = 1 ms)
    # Not vacuous: the weights' part is a large share of V̇ and the stack fills during the run.
    assert np.abs(weights).max() > 0.1 * scale
    assert int(np.asarray(traj.discrete_states.stack.mask[-1]).sum()) >= 3


def test_lyapunov_derivative_respects_the_thesis_bound_at_the_samples(run):
    """(2.67)–(2.69) at t_k^+: V̇ ≤ −α₃/(2γ) ξᵀP_γξ − K_r|ξᵀP_γB| + ρ/2 + ξᵀP_γB(v_ad − G + D) + weights' part."""
    traj, P_gamma, W1s, W2s = run
    alpha3 = 1.0 / (1.0 + np.sqrt(3.0))  # λmin(Q)/λmax(P), Q = I (spec Ch.2 §3)
    rho = np.asarray(traj.diagnostics.slack)
    v_opt = np.asarray(traj.diagnostics.v_opt[:, 0])
    gaps, active = [], []
    u_prev = 0.0
    for k in range(traj.xs.shape[0]):
        a = _terms(traj, P_gamma, W1s, W2s, k, False)
        x, xi, u, t = a["x"], a["xi"], a["u"], a["t"]
        # v_ad = Ŵ2ᵀσ(Ŵ1ᵀz_k), z_k with u*_{k-1} (spec §5.3), and the control law u* = (ÿ_d − v_opt − v_ad)/b0.
        v_ad = a["W2"] @ _hidden(a["W1"], np.array([B_IN, x[0], x[1], u_prev]))[1]
        np.testing.assert_allclose(u, (a["yd_ddot"] - v_opt[k] - v_ad) / B0, rtol=1e-10, atol=1e-12)
        G = _true_x2_dot(x, u, t) - DIST[0] * np.sin(DIST[1] * t) - B0 * u  # f(x) + (b − b0)u
        D = -DIST[0] * np.sin(DIST[1] * t)
        # (2.66) with (2.12) at t_k^+ is the same number as the true ξᵀP_γξ̇:
        np.testing.assert_allclose(xi @ P_gamma @ np.array([[0, 1], [0, 0]]) @ xi + a["s"] * (v_opt[k] + v_ad - G + D),
                                   a["Vdot"] - a["weights_part"], rtol=1e-9, atol=1e-12)
        bound = (-alpha3 / (2 * GAMMA) * xi @ P_gamma @ xi - KR * abs(a["s"]) + 0.5 * rho[k]
                 + a["s"] * (v_ad - G + D) + a["weights_part"])
        gaps.append(bound - a["Vdot"])
        active.append(rho[k] > 0)
        u_prev = u
    gaps = np.array(gaps)
    assert gaps.min() >= -1e-10, gaps.min()
    active = np.array(active)
    assert active.mean() > 0.3  # the RCLF row is active at many samples, where (2.69) is an equality:
    np.testing.assert_allclose(gaps[active], 0.0, atol=1e-10)
