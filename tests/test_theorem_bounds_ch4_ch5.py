"""Theorem 6 (Ch.4 cascade: kappa_i, E_i, B_i, the envelope (4.81)) and Theorem 7 (Ch.5 beta of (5.48)) as claims.

Each formula against a hand-computed value; the claims going NOT held on a trajectory outside its bound; beta from a
Gram computed independently (analytic filter outputs) on a known case.
"""

import jax.numpy as jnp
import numpy as np
import pytest

from qpclbf_jax.certificates._convergence_bounds import (
    TANH_GAP,
    backstepping_cascade,
    comparison_envelope,
    envelope_settling_time,
    fcl_rate,
    filtered_regressor_gram,
    lyapunov_weights,
    step_drive,
    step_rate,
    step_ultimate_bound,
)
from qpclbf_jax.experiments._ch4 import _lemma2_claim, _remark25_claim, _theorem6_claims, theorem6_verdicts
from qpclbf_jax.experiments._ch5 import _beta_claim


# --------------------------------------------------------------------------------------------- Theorem 6 formulas
def test_tanh_gap_is_the_bound_of_abs_minus_x_tanh():
    x = np.linspace(0.0, 10.0, 200001)
    assert np.max(x - x * np.tanh(x)) == pytest.approx(TANH_GAP, abs=1e-4)
    assert np.max(x - x * np.tanh(x)) <= TANH_GAP + 1e-5  # a bound: never exceeded (to its printed digits)


def test_step_rate_hand_values():
    # (4.79): min(lambda = 40, 2*0.3 + 2e-3, 2*0.01) / max(1, 0.1, 1/5) = 0.02.
    assert float(step_rate(40.0, 0.01, 5.0, 0.3, 1e-3, 0.1)) == pytest.approx(0.02)
    # the network entry binds: min(40, 2e-3 + 2e-3, 0.02) = 4e-3; 1/l = 2 sets the denominator: 2e-3.
    assert float(step_rate(40.0, 0.01, 0.5, 1e-3, 1e-3, 0.1)) == pytest.approx(2e-3)
    # step 1 (no network): min(2 k_1 = 40, 2 sigma_1 = 0.02) / max(1, 1/l) = 0.02, whatever lambda_min(H) is.
    assert float(step_rate(40.0, 0.01, 5.0, 0.0, 1e-3, has_network=False)) == pytest.approx(0.02)
    # the error rate binds: min(2 k = 0.01, ...) with sigma_i = 1.
    assert float(step_rate(0.01, 1.0, 5.0, 1.0, 1.0, 0.1)) == pytest.approx(0.01)


def test_lyapunov_weights_hand_values():
    assert [float(v) for v in lyapunov_weights(5.0, 0.1, 0.1)] == pytest.approx([0.1, 1.0])
    assert [float(v) for v in lyapunov_weights(0.25, 3.0, 3.0)] == pytest.approx([1.0, 4.0])
    assert [float(v) for v in lyapunov_weights(0.25, has_network=False)] == pytest.approx([1.0, 4.0])


def test_step_drive_and_bound_hand_values():
    # (4.77): E = k* (c a + sigma |k~|) + sigma_f ||P~|| ||P|| = 10 (0.2785 + 0.01 * 10) + 1e-3 * 2 * 3 = 3.791.
    E = float(step_drive(10.0, 1.0, 0.01, -10.0, 1e-3, 2.0, 3.0))
    assert E == pytest.approx(3.791)
    # (4.84): sqrt(2 E / kappa2 - gamma_min ||P~||^2 - k~^2 / l) = sqrt(758.2 - 0.4 - 20).
    assert float(step_ultimate_bound(E, 0.01, -10.0, 5.0, 0.1, 2.0)) == pytest.approx(np.sqrt(737.8))
    # an empty set where (4.83) fails gives 0, not NaN
    assert float(step_ultimate_bound(1e-3, 1.0, -10.0, 5.0)) == 0.0


def test_comparison_envelope_hand_values():
    # sqrt(c_max/c_min) xi0 e^{-kappa t/2} + sqrt(2 E/(kappa c_min)) with c_min = 0.1, c_max = 1, xi0 = 2, kappa = 0.5, E = 0.1
    t = jnp.asarray([0.0, 4.0])
    env = np.asarray(comparison_envelope(t, 2.0, 0.5, 0.1, 0.1, 1.0))
    ultimate = np.sqrt(2 * 0.1 / (0.5 * 0.1))
    assert env == pytest.approx([np.sqrt(10) * 2 + ultimate, np.sqrt(10) * 2 * np.exp(-1.0) + ultimate])
    # t* where the transient equals the ultimate part: (2/kappa) ln(sqrt(10) * 2 / 2) = 4 ln sqrt(10)
    assert float(envelope_settling_time(2.0, 0.5, 0.1, 0.1, 1.0)) == pytest.approx(4 * np.log(np.sqrt(10)))
    assert float(envelope_settling_time(1e-3, 0.5, 0.1, 0.1, 1.0)) == 0.0


def test_cascade_two_steps_without_networks_by_hand():
    # n = 1 (steps 1, 2), constant errors and gains: every quantity by hand.
    t = np.linspace(0.0, 1.0, 11)
    errors = np.tile([0.3, -0.2], (11, 1))
    gains = np.tile([1.0, 2.0], (11, 1))
    lam, k1, a, l, sig, lumped, split = 4.0, 3.0, np.array([0.5, 1.0]), np.array([5.0, 0.5]), np.array([0.1, 0.2]), 7.0, 0.5
    out = {k: np.asarray(v) for k, v in backstepping_cascade(
        t, errors, gains, error_gains=[k1], clf_rate=lam, widths=a, gain_rates=l, gain_leakage=sig,
        lumped_bounds=[lumped], kappa_split=split).items()}
    # step 2: k* = 7, kappa = min(4, 0.4)/max(1, 2) = 0.2, E = 7 (0.2785 + 0.2 * 5) = 8.9495,
    # B = sqrt(2 E/0.1 - 25/0.5) = sqrt(128.99)
    k2, E2 = 7.0, 7.0 * (TANH_GAP * 1.0 + 0.2 * 5.0)
    B2 = np.sqrt(2 * E2 / (split * 0.2) - 25.0 / 0.5)
    assert out["ideal_gain"][1] == pytest.approx(k2)
    assert out["kappa"][1] == pytest.approx(0.2)
    assert out["drive"][1] == pytest.approx(np.full(11, E2))
    assert out["bound"][1] == pytest.approx(np.full(11, B2))
    # step 1: k* = B_2, kappa = min(6, 0.2)/max(1, 0.2) = 0.2, E = B2 (0.2785 * 0.5 + 0.1 |1 - B2|)
    E1 = B2 * (TANH_GAP * 0.5 + 0.1 * abs(1.0 - B2))
    assert out["ideal_gain"][0] == pytest.approx(B2)
    assert out["kappa"][0] == pytest.approx(0.2)
    assert out["drive"][0] == pytest.approx(np.full(11, E1))
    assert out["bound"][0] == pytest.approx(np.full(11, np.sqrt(max(2 * E1 / 0.1 - (1 - B2) ** 2 / 5.0, 0.0))))
    # xi_1(0) = sqrt(e_1(0)^2 + k~_1(0)^2), c_min = min(1, 1/5), c_max = 1
    xi0 = np.sqrt(0.09 + (1 - B2) ** 2)
    assert out["xi0"][0] == pytest.approx(xi0)
    assert out["envelope"][0] == pytest.approx(np.asarray(comparison_envelope(t, xi0, 0.2, E1, 0.2, 1.0)))


def test_cascade_with_networks_uses_the_weight_terms():
    t = np.linspace(0.0, 1.0, 5)
    errors, gains = np.tile([0.1, 0.1], (5, 1)), np.zeros((5, 2))
    common = dict(error_gains=[3.0], clf_rate=4.0, widths=[1.0, 1.0], gain_rates=[5.0, 5.0], gain_leakage=[0.1, 0.1],
                  lumped_bounds=[2.0])
    out = backstepping_cascade(t, errors, gains, gamma=0.1, weight_leakage=0.01, information_min=[0.05],
                               weight_errors=np.full((5, 1), 3.0), ideal_weight_norms=[4.0], **common)
    # step 2: kappa = min(4, 0.1 + 0.02, 0.2) / max(1, 0.1, 0.2) = 0.12; E = 2 (0.2785 + 0.1 * 2) + 0.01 * 3 * 4
    assert float(out["kappa"][1]) == pytest.approx(0.12)
    assert np.asarray(out["drive"][1]) == pytest.approx(np.full(5, 2 * (TANH_GAP + 0.2) + 0.12))
    with pytest.raises(ValueError, match="lumped_bounds"):
        backstepping_cascade(t, errors, gains, **{**common, "lumped_bounds": [1.0, 2.0]})
    with pytest.raises(ValueError, match="weight_errors"):
        backstepping_cascade(t, errors, gains, information_min=[0.05], **common)


# --------------------------------------------------------------------------------------------- Theorem 6 claims
def _synthetic(abs_e_scale):
    t = np.linspace(0.0, 10.0, 101)
    errors = np.tile([0.05, 0.05], (101, 1)) * abs_e_scale(t)[:, None]
    gains = np.zeros((101, 2))
    cascade = {k: np.asarray(v) for k, v in backstepping_cascade(
        t, errors, gains, error_gains=[3.0], clf_rate=4.0, widths=[1.0, 1.0], gain_rates=[5.0, 5.0],
        gain_leakage=[0.1, 0.1], lumped_bounds=[0.5]).items()}
    return t, np.abs(errors).T, cascade


def _t6(verdicts, cascade):
    return {"steps": [1, 2], "networks": False, "kappa": cascade["kappa"].tolist(), "drive_max": [1.0, 1.0],
            "max_abs_error": [0.1, 0.1], "lumped_bound": [0.5], "finite_samples": 101, "samples": 101,
            "settling_time": cascade["settling_time"].tolist(), "bound_sup": cascade["bound_sup"].tolist(),
            "horizon": 10.0, "kappa_split": 0.5, "gain_bound": 50.0, "ideal_gain": cascade["ideal_gain"].tolist(),
            **verdicts}


def test_theorem6_claims_hold_inside_and_fail_outside_the_envelope():
    t, abs_e, cascade = _synthetic(lambda t: np.ones_like(t))
    inside = theorem6_verdicts(t, abs_e, cascade)
    assert inside["envelope_held"] == [True, True] and inside["bound_held"] == [True, True]
    claims = _theorem6_claims("'x'", _t6(inside, cascade))
    assert claims[0]["held"] is True and claims[1]["held"] is True
    # a diverging error (x e^{t}) leaves every envelope: NOT held
    t, abs_e, cascade = _synthetic(lambda t: np.exp(t))
    outside = theorem6_verdicts(t, abs_e, cascade)
    assert outside["envelope_held"] == [False, False]
    claims = _theorem6_claims("'x'", _t6(outside, cascade))
    assert claims[0]["held"] is False and claims[1]["held"] is False
    # the envelope bounds every sample from t = 0: a first sample outside it is NOT held even if the error then enters
    t, abs_e, cascade = _synthetic(lambda t: np.ones_like(t))
    abs_e[:, 0] = 2.0 * np.asarray(cascade["envelope"])[:, 0]
    late_entry = theorem6_verdicts(t, abs_e, cascade)
    assert late_entry["envelope_held"] == [False, False]
    # a non-finite trajectory is outside every bound
    abs_e[1, -1] = np.nan
    assert theorem6_verdicts(t, abs_e, cascade)["envelope_held"][1] is False


def test_ideal_gain_hypothesis_claim():
    t, abs_e, cascade = _synthetic(lambda t: np.ones_like(t))
    t6 = _t6(theorem6_verdicts(t, abs_e, cascade), cascade)
    ideal = t6["ideal_gain"]  # k*_2 = 0.5, k*_1 = B_2 (a few units here)
    assert _theorem6_claims("'x'", {**t6, "gain_bound": 1e6})[2]["held"] is True
    assert _theorem6_claims("'x'", {**t6, "gain_bound": 0.5 * max(ideal)})[2]["held"] is False


def test_remark25_and_lemma2_claims():
    p = {"min_h": 0.01, "remark25": {"max_abs_D_error": 30.0, "max_abs_D": 40.0, "Kb0": 2.0, "alpha_h": 100.0}}
    assert _remark25_claim("'x'", p)["held"] is True
    assert _remark25_claim("'x'", {**p, "min_h": -0.01})["held"] is False
    # K_b0 above the estimation error: Theorem 5 covers the run, Remark 25's regime not tested
    assert _remark25_claim("'x'", {**p, "remark25": {**p["remark25"], "max_abs_D_error": 1.0}})["held"] is None
    b = {"min_h": -0.5, "lemma2": {"max_abs_D": 100.0, "alpha_h": 100.0, "alpha_hdot": 20.0, "constant_gain": 0.0}}
    assert _lemma2_claim("base", b)["held"] is True  # violation 0.5 <= 100/100
    assert _lemma2_claim("base", {**b, "min_h": -1.5})["held"] is False


# --------------------------------------------------------------------------------------------- Theorem 7
def test_fcl_rate_hand_value():
    # n = 1, P = 1, eta = 1, |b| = 1/7, Gamma = I: beta = min(1, 2/7 * 0.2) / max(1, 1/7)
    gram = np.diag([0.2, 1.0, 2.0, 3.0])
    assert float(fcl_rate(1.0, jnp.eye(1), 1 / 7, jnp.eye(4), gram)) == pytest.approx(0.4 / 7)
    # |b| Gamma^-1 sets the denominator when Gamma is small: max(1, 2 / 0.1 = 20); eta lambda_min(P) = 0.5 binds
    # (lambda_min(H) = 2 * 2 * 10 = 40)
    assert float(fcl_rate(0.5, jnp.eye(1), 2.0, 0.1 * jnp.eye(2), 10 * jnp.eye(2))) == pytest.approx(0.5 / 20)


def test_filtered_regressor_matches_the_analytic_filters_on_a_ramp():
    # X = v = 1 + t (n = 1), basis phi(X) = [X], psi(0) = X(0) = 1: c(v - psi) = 1 - e^{-ct} and
    # phi_f = (1 - e^{-ct}) + t - (1 - e^{-ct})/c (spec §5.1).
    c, dt = 2.0, 1e-4
    ts = np.arange(0.0, 3.0 + dt / 2, dt)
    gram, Y_f = filtered_regressor_gram(ts, 1.0 + ts[:, None], lambda X: X, c)
    first = 1.0 - np.exp(-c * ts)
    second = -((1.0 - np.exp(-c * ts)) + ts - (1.0 - np.exp(-c * ts)) / c)
    assert np.asarray(Y_f)[:, 0] == pytest.approx(first, abs=5 * c * dt)
    assert np.asarray(Y_f)[:, 1] == pytest.approx(second, abs=5 * c * dt)
    # beta from this Gram equals beta from the analytic Gram (a known case, computed without the filter code)
    Y = np.stack([first, second], axis=1)
    exact = Y.T @ Y / ts.size
    assert np.asarray(gram) == pytest.approx(exact, rel=1e-3)
    b_known = float(fcl_rate(1.0, jnp.eye(1), 0.5, jnp.eye(2), 10 * exact))
    assert float(fcl_rate(1.0, jnp.eye(1), 0.5, jnp.eye(2), 10 * gram)) == pytest.approx(b_known, rel=1e-3)


def test_beta_claim_verdicts():
    r = {"log_W_rate": 0.5, "time_full_rank": 1.0, "beta_theorem7_final_stack": 1e-7, "beta_theorem7_reference": 0.14,
         "beta_theorem7_reference_terms": {"eta_lambda_min_P": 1.0, "lambda_min_H": 0.14}}
    assert _beta_claim("x", r)["held"] is True
    assert _beta_claim("x", {**r, "log_W_rate": 0.1})["held"] is False  # slower than Theorem 7's beta
    assert _beta_claim("x", {**r, "log_W_rate": float("nan")})["held"] is None
    assert _beta_claim("x", {k: v for k, v in r.items() if k != "beta_theorem7_reference"})["held"] is None
