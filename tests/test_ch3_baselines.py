r"""Chapter 3 baselines (`QPRCLF`, `AdaptiveQPRCLF`, spec Ch.3 §5) against hand-computed QP solutions.

The reference below rebuilds, in NumPy and from the spec's equations only, what one sample of the baselines computes
on the overhead crane ($q = [\theta, x]$, $n_a = 1$):

- the CARE solution of (3.23) in closed form (spec Ch.2 §3: $p_{12} = \sqrt{q_1}$, $p_{22} = \sqrt{q_2 + 2\sqrt{q_1}}$,
  $p_{11} = p_{12}p_{22}$), $V$, $L_FV$, $\psi_1 = 2E^TP\zeta$,
  $\psi_{0r} = L_FV + \alpha_QV + K_r\lvert\zeta^TPE\rvert$ (3.25)–(3.31);
- the crane's regressor $Y = \dot\theta^2\sin\theta - \hat{\ddot\theta}\cos\theta$, $\vartheta = ml/(m+M)$,
  $b_0 = 1/(m+M)$ (3.70);
- the QP (3.41) for $n_a = 1$ by the exact piecewise-quadratic closed form of spec §4.6 (the minimiser of
  $J(v) = v^2 + l_{rclf}[\psi_{0r} + \psi_1v]_+^2 + l_{cont}([v - a]_+^2 + [b - v]_+^2)$ over the stationary points of its
  six activity patterns), then $u^* = (\ddot q_a^d - v_{opt} - v_{ad})/b_0$ and $u = \mathrm{clip}(u^*)$ (3.17), (3.3);
- for `AdaptiveQPRCLF`, the semi-implicit CL step (3.39) restricted to $\vartheta$ (spec §4.5, §5).

The measured states fed to the controllers are a prescribed motion (not a closed loop), so every sample can be checked;
the acceleration estimate $\hat{\ddot\theta}$ comes from the library's Kalman filter (checked against an independent
NumPy filter in `test_smoother_rts.py`).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qpclbf_jax.controllers import QPRCLF, AdaptiveQPRCLF, error_state_clf
from qpclbf_jax.estimators import KinematicKalmanFilter
from qpclbf_jax.laws import ConcurrentLearning, HistoryStack
from qpclbf_jax.plants import OverheadCrane
from qpclbf_jax.sim import SinusoidReference, simulate

DT = 1e-3
L_RCLF, L_CONT = 10.0, 1.0
MODEL = OverheadCrane().scaled(0.5)  # M = 5, m = 1, l = 0.5: the Condition 3 nominal model
M_CART, M_PAYLOAD, LENGTH = 5.0, 1.0, 0.5
THETA_NOM = M_PAYLOAD * LENGTH / (M_PAYLOAD + M_CART)
B0 = 1.0 / (M_PAYLOAD + M_CART)


def _estimator(lag=100):
    return KinematicKalmanFilter(DT, 100.0, 1e-4, 1e-3, lag=lag)


def _care_closed_form(q1, q2):
    p12 = np.sqrt(q1)
    p22 = np.sqrt(q2 + 2.0 * p12)
    return np.array([[p12 * p22, p12], [p12, p22]])


def _qp_341(psi0r, psi1, a, b):
    """Exact minimiser of J(v) (spec §4.6, n_a = 1); returns v and which rows are active."""
    def J(v):
        return v**2 + L_RCLF * max(psi0r + psi1 * v, 0.0) ** 2 + L_CONT * (max(v - a, 0.0) ** 2 + max(b - v, 0.0) ** 2)

    candidates = []
    for sr in (0, 1):
        for sh, sl in ((0, 0), (1, 0), (0, 1)):
            numerator = -sr * L_RCLF * psi0r * psi1 + sh * L_CONT * a + sl * L_CONT * b
            v = numerator / (1 + sr * L_RCLF * psi1**2 + (sh + sl) * L_CONT)
            candidates.append(v)
    candidates += [a, b] + ([-psi0r / psi1] if psi1 != 0 else [])
    v = min(candidates, key=J)
    return v, {"rclf": psi0r + psi1 * v > 0, "u_min": v > a, "u_max": v < b}


def _hand_sample(x, t, qddot_hat, estimate, ref, alpha, Kr, u_min, u_max, q_diag):
    """One sample of the baselines from the spec's equations (NumPy)."""
    P = _care_closed_form(*q_diag)
    F = np.array([[0.0, 1.0], [0.0, 0.0]])
    amp, w, off = ref
    qd, qd_dot, qd_ddot = off + amp * np.sin(w * t), amp * w * np.cos(w * t), -amp * w**2 * np.sin(w * t)
    theta, cart, theta_dot, cart_dot = x
    zeta = np.array([qd - cart, qd_dot - cart_dot])
    V = zeta @ P @ zeta
    LFV = zeta @ (P @ F + F.T @ P) @ zeta
    psi1 = 2.0 * (P @ zeta)[1]
    psi0r = LFV + alpha * V + Kr * abs((P @ zeta)[1])
    Y = theta_dot**2 * np.sin(theta) - qddot_hat * np.cos(theta)
    v_ad = Y * estimate
    a = qd_ddot - v_ad - B0 * u_min
    b = qd_ddot - v_ad - B0 * u_max
    v_opt, active = _qp_341(psi0r, psi1, a, b)
    u_star = (qd_ddot - v_opt - v_ad) / B0
    return dict(u=float(np.clip(u_star, u_min, u_max)), u_star=u_star, v_opt=v_opt, V=V, psi1=psi1, Y=Y,
                slack=max(psi0r + psi1 * v_opt, 0.0), active=active, zeta=zeta)


def _motion(num, kind):
    """Measured [theta, x, theta_dot, x_dot] at the samples: a swinging payload and a moving cart."""
    t = np.arange(num) * DT
    theta, theta_dot = 0.3 * np.sin(4 * t + 0.4), 1.2 * np.cos(4 * t + 0.4)
    if kind == "decelerating":  # e < 0, de/dt > 0 towards x_d = 0: psi_0r <= 0 with K_r = 0
        cart, cart_dot = 0.02 - 0.0173 * t, -0.0173 + 0 * t  # de/dt = 0.87|e|: L_FV/V near its minimum -1.15
    else:
        cart, cart_dot = 0.1 * np.sin(2 * t), 0.2 * np.cos(2 * t)
    return t, np.stack([theta, cart, theta_dot, cart_dot], axis=-1)


def _filtered_theta_acc(xs):
    kf = _estimator()
    state = kf.init(jnp.asarray(xs[0, :2]), jnp.asarray(xs[0, 2:]))
    out = []
    for x in xs:
        state = kf.update(state, jnp.asarray(x[:2]), jnp.asarray(x[2:]))
        out.append(float(state.mean[0, 2]))
    return np.array(out)


# (reference (amplitude, omega, offset), alpha_Q, K_r, u bound, Q diagonal, motion, the pattern expected at the last sample)
CASES = {
    "rclf-active": ((0.0, 1.0, 0.05), 5.0, 1.0, 40.0, (1.0, 1.0), "swing", dict(rclf=True, u_min=False, u_max=False)),
    "u_max-active": ((0.8, 1.0, 0.5), 20.0, 1.0, 0.5, (2.0, 0.5), "swing", dict(rclf=True, u_min=False, u_max=True)),
    "u_min-active": ((0.0, 1.0, -0.5), 20.0, 1.0, 0.5, (2.0, 0.5), "swing", dict(rclf=True, u_min=True, u_max=False)),
    "rclf-inactive": ((0.0, 1.0, 0.0), 0.2, 0.0, 40.0, (1.0, 1.0), "decelerating", dict(rclf=False, u_min=False, u_max=False)),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_qp_rclf_matches_hand_computed_qp(case):
    ref, alpha, Kr, bound, q_diag, motion, expected = CASES[case]
    ctrl = QPRCLF(reference=SinusoidReference(ref[0], ref[1], offset=ref[2]), model=MODEL,
                  clf=error_state_clf(jnp.diag(jnp.asarray(q_diag)), alpha, 1), estimator=_estimator(),
                  u_min=-bound, u_max=bound, robust_gain=Kr, slack_weight=L_RCLF, bound_slack_weight=L_CONT, dt=DT)
    ts, xs = _motion(25, motion)
    acc = _filtered_theta_acc(xs)
    sample = eqx.filter_jit(ctrl.sample)
    _, state = ctrl.init(jnp.asarray(0.0), jnp.asarray(xs[0]))
    for k, (t, x) in enumerate(zip(ts, xs, strict=True)):
        u, state, diag = sample(jnp.asarray(t), jnp.asarray(x), (), state)
        hand = _hand_sample(x, t, acc[k], THETA_NOM, ref, alpha, Kr, -bound, bound, q_diag)
        np.testing.assert_allclose(float(u[0]), hand["u"], rtol=1e-10, atol=1e-10 * bound)
        np.testing.assert_allclose(float(diag.v_opt[0]), hand["v_opt"], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(float(diag.slack), hand["slack"], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(float(diag.lyapunov), hand["V"], rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(float(state.v_ad[0]), hand["Y"] * THETA_NOM, rtol=1e-10, atol=1e-12)
        assert float(state.estimate[0]) == pytest.approx(THETA_NOM, rel=1e-15)  # no adaptation
    assert hand["active"] == expected, hand["active"]  # the case exercises the pattern it is named after
    if not expected["rclf"]:
        assert hand["v_opt"] == 0.0 and float(diag.v_opt[0]) == pytest.approx(0.0, abs=1e-14)


@pytest.mark.parametrize("case", ["rclf-active", "u_max-active"])
def test_adaptive_qp_rclf_matches_hand_computed_sample_and_cl_step(case):
    """u from v_ad = Y θ̂ with an arbitrary θ̂, and the CL step (3.39) on θ with a two-point stack, by hand."""
    ref, alpha, Kr, bound, q_diag, motion, _ = CASES[case]
    eta1, eta2 = 0.7, 3.0
    ctrl = AdaptiveQPRCLF(reference=SinusoidReference(ref[0], ref[1], offset=ref[2]), model=MODEL,
                          clf=error_state_clf(jnp.diag(jnp.asarray(q_diag)), alpha, 1),
                          learning=ConcurrentLearning(eta1, eta2), estimator=_estimator(lag=100),
                          u_min=-bound, u_max=bound, robust_gain=Kr, slack_weight=L_RCLF, bound_slack_weight=L_CONT, dt=DT)
    ts, xs = _motion(25, motion)
    acc = _filtered_theta_acc(xs)
    sample = eqx.filter_jit(ctrl.sample)
    _, state = ctrl.init(jnp.asarray(0.0), jnp.asarray(xs[0]))
    theta_hat = 0.31
    Ys, Ts = np.array([0.4, -1.3]), np.array([0.2, -0.5])
    stack = HistoryStack.empty(ctrl.capacity, (1, 1))
    for Yi, Ti in zip(Ys, Ts, strict=True):
        stack, ok = stack.record(jnp.array([[Yi]]), jnp.array([Ti]), 0.0)
        assert bool(ok)
    for k, (t, x) in enumerate(zip(ts, xs, strict=True)):
        if k == len(ts) - 1:
            state = eqx.tree_at(lambda s: (s.estimate, s.stack), state, (jnp.array([theta_hat]), stack))
        estimate = float(state.estimate[0])
        u, new_state, diag = sample(jnp.asarray(t), jnp.asarray(x), (), state)
        hand = _hand_sample(x, t, acc[k], estimate, ref, alpha, Kr, -bound, bound, q_diag)
        np.testing.assert_allclose(float(u[0]), hand["u"], rtol=1e-10, atol=1e-10 * bound)
        np.testing.assert_allclose(float(diag.v_opt[0]), hand["v_opt"], rtol=1e-10, atol=1e-12)
        # (3.39) restricted to θ, semi-implicit: θ⁺ = (1 + Δt η2 H)⁻¹(θ̂ + Δt(−η1 Y E^TPζ + η2 b)), E^TPζ = ψ1/2.
        H = float(np.sum(Ys**2)) if k == len(ts) - 1 else 0.0
        b = float(np.sum(Ys * Ts)) if k == len(ts) - 1 else 0.0
        expected = (estimate + DT * (-eta1 * hand["Y"] * hand["psi1"] / 2 + eta2 * b)) / (1 + DT * eta2 * H)
        np.testing.assert_allclose(float(new_state.estimate[0]), expected, rtol=1e-12, atol=1e-15)
        state = new_state
    assert abs(float(state.estimate[0]) - theta_hat) > 1e-4  # the step moved θ̂ (the check is not vacuous)


def _cart_accelerations(plant, xs, us):
    field = jax.vmap(lambda x, u: plant.vector_field(0.0, x, u, jnp.zeros(2)))
    return np.asarray(jax.jit(field)(jnp.asarray(xs), jnp.asarray(us)))[:, 3]


def test_qp_rclf_true_lyapunov_decrease_where_not_relaxed():
    r"""Nominal crane (model = plant), no disturbance, no noise, the thesis's baseline $\alpha_Q = 20$, $K_r = 1$.

    The soft QP (3.41) leaves the residual $h_{rclf} = [\psi_{0r} + \psi_1v_{opt}]_+$ in the RCLF row. At every sample
    after the filter's start-up where the control bounds are inactive, the true $\dot V(t_k^+) = 2\zeta^TP\dot\zeta$ (from
    the plant's own acceleration under the held $u_k$) satisfies $\dot V \le -\alpha_QV + h_{rclf}$: the robust term
    $K_r\lvert\zeta^TPE\rvert$ covers the residual $\vartheta\cos\theta(\ddot\theta - \hat{\ddot\theta})$ left by the acceleration
    estimate ((3.30)–(3.33) with $\lvert D\rvert \le K_r/2$).
    """
    plant = OverheadCrane()
    alpha, Kr = 20.0, 1.0
    ctrl = QPRCLF(reference=SinusoidReference(0.8, 1.0), model=plant, clf=error_state_clf(jnp.eye(2), alpha, 1),
                  estimator=_estimator(lag=50), u_min=-40.0, u_max=40.0, robust_gain=Kr, slack_weight=L_RCLF,
                  bound_slack_weight=L_CONT, dt=DT)
    traj = simulate(plant, ctrl, jnp.array([-np.pi / 10, 0.4, 0.0, 0.0]), t_final=1.0, dt=DT)
    assert not bool(traj.diverged)
    P = _care_closed_form(1.0, 1.0)
    ts, us = np.asarray(traj.ts), np.asarray(traj.us[:, 0])
    diag = traj.diagnostics
    zeta = np.stack([np.asarray(diag.tracking_error[:, 0]), np.asarray(diag.tracking_error_rate[:, 0])], -1)
    V = np.einsum("ki,ij,kj->k", zeta, P, zeta)
    zeta_dot = np.stack([zeta[:, 1], -0.8 * np.sin(ts) - _cart_accelerations(plant, traj.xs, traj.us)], -1)
    Vdot = 2 * np.einsum("ki,ij,kj->k", zeta, P, zeta_dot)
    slack = np.asarray(traj.diagnostics.slack)
    qualifying = (np.abs(us) < 40.0) & (ts > 0.05)
    assert qualifying.sum() > 800
    assert (slack[qualifying] > 0).mean() > 0.5  # the RCLF row is active most of the time: the check is not vacuous
    excess = (Vdot + alpha * V - slack)[qualifying]
    assert excess.max() <= 1e-9 * max(1.0, V.max()), (excess.max(), ts[qualifying][np.argmax(excess)])
    assert V[-1] < 0.2 * V[np.argmax(ts > 0.05)]  # and the tracking error decays (V: 0.46 at 0.05 s, 0.08 at 1 s)


def test_adaptive_qp_rclf_estimate_converges_when_b0_is_exact():
    r"""With $B_0 = B$ (same $m + M$, different $ml$) the targets $T_i = \tilde{\ddot x}_i - B_0u_i = Y_i\vartheta$ carry no
    $\Delta B\,u_i$ (spec §5), so $\hat\vartheta \to \vartheta^*$ once the stack has rank 1; with $\Delta B \ne 0$ it is
    biased."""
    plant = OverheadCrane()  # ϑ* = 2/12
    model = OverheadCrane(cart_mass=11.0, payload_mass=1.0, length=1.0)  # ϑ_nom = 1/12, same b0 = 1/12
    theta_star = float(plant.parameters()[0])

    def run(model):
        ctrl = AdaptiveQPRCLF(reference=SinusoidReference(0.8, 1.0), model=model, clf=error_state_clf(jnp.eye(2), 5.0, 1),
                              learning=ConcurrentLearning(0.1, 0.1), estimator=_estimator(lag=50), u_min=-40.0, u_max=40.0,
                              robust_gain=1.0, slack_weight=L_RCLF, bound_slack_weight=L_CONT, dt=DT, capacity=22)
        traj = simulate(plant, ctrl, jnp.array([-np.pi / 10, 0.4, 0.0, 0.0]), t_final=3.0, dt=DT, save_every=100)
        final = traj.final_controller_state[1]
        late = np.asarray(traj.discrete_states.estimate[:, 0])[np.asarray(traj.ts) >= 2.0]
        return float(final.estimate[0]), late, int(final.stack.count), bool(traj.diverged)

    estimate, late, count, diverged = run(model)
    assert not diverged and count >= 2
    # Measured: 0.16670 at 3 s (ϑ* = 0.16667), within 6 % over [2, 3] s (the smoothed targets' error), from ϑ_nom = 0.0833.
    assert abs(estimate - theta_star) < 0.03 * theta_star, (estimate, theta_star)
    assert np.abs(late - theta_star).max() < 0.1 * theta_star, late
    biased, _, _, _ = run(OverheadCrane().scaled(0.5))  # ΔB = b − b0 = −1/12: the estimate absorbs ΔB u (measured 0.449)
    assert abs(biased - theta_star) > theta_star, (biased, theta_star)
