r"""The ultimate bounds of Theorems 1–3 (`certificates/_ultimate_bounds.py`) against hand-computed values, and the
claims built on them going NOT held when a trajectory leaves the bound.

Hand values (γ = 2, Q = I, spec Ch.2 §3): $P_\gamma = [[\sqrt3/4, 1/2], [1/2, \sqrt3]]$, trace $5\sqrt3/4$, det $1/2$, so
$\lambda_{\min,\max} = (5\sqrt3/4 \mp \sqrt{75/16 - 2})/2 = 0.262852, 1.902211$; $\alpha_3 = 1/(1+\sqrt3) = 0.366025$, hence
$(\alpha_3/\gamma)\lambda_{\min}/\lambda_{\max} = 0.0252890$.
"""

import numpy as np
import pytest

from qpclbf_jax.certificates._ultimate_bounds import (
    arclbf_c1,
    arclbf_c2,
    arclbf_xi_radius,
    arclf_decay_rate,
    arclf_ultimate_radii,
    irclf_constant,
    irclf_ultimate_radii,
)
from qpclbf_jax.experiments._ch3 import irclf_theorem3_claims
from qpclbf_jax.experiments._claims import arclf_theorem_claim

SQ3 = np.sqrt(3.0)
P_GAMMA = np.array([[SQ3 / 4, 0.5], [0.5, SQ3]])
LAM_MIN, LAM_MAX = 0.2628520, 1.9022115
ALPHA3 = 1.0 / (1.0 + SQ3)


def test_p_gamma_eigenvalues_hand_values():
    np.testing.assert_allclose(np.linalg.eigvalsh(P_GAMMA), [LAM_MIN, LAM_MAX], rtol=1e-6)


def test_arclf_decay_rate_both_branches():
    # 2 η λmin(H) = 0.02 < 0.025289: the stack limits the rate.
    assert float(arclf_decay_rate(0.01, 1.0, ALPHA3, 2.0, LAM_MIN, LAM_MAX)) == pytest.approx(0.02, rel=1e-12)
    # 2 η λmin(H) = 0.2: the RES-CLF part limits it, (α3/γ) λmin/λmax.
    assert float(arclf_decay_rate(0.1, 1.0, ALPHA3, 2.0, LAM_MIN, LAM_MAX)) == pytest.approx(0.0252890, rel=1e-5)


def test_arclf_ultimate_radii_hand_values():
    # a = α3/(2γ) λmin(P_γ) = 1/(2·0.5)·2 = 2, k = ‖P_γG‖·excess = 3: B_ξ = k/a = 1.5, B_θ̃ = k/(2 sqrt(a λmin(H))) = 3/(2 sqrt 8).
    b_xi, b_theta = arclf_ultimate_radii(4.0, 1.0, 0.5, 2.0, 1.0, 3.0)
    assert float(b_xi) == pytest.approx(1.5, rel=1e-12)
    assert float(b_theta) == pytest.approx(3.0 / (2.0 * np.sqrt(8.0)), rel=1e-12)
    # K_r above the disturbance bounds: the exponential case, no ball.
    assert [float(r) for r in arclf_ultimate_radii(4.0, 1.0, 0.5, 2.0, 1.0, -0.2)] == [0.0, 0.0]


def test_arclbf_xi_radius_hand_values():
    # C1 = ηe W̄*‖W̃‖ − ηe‖W̃‖² − α5‖P_γB‖ = 3 − 1 − 0.5·2 = 1.
    c1 = float(arclbf_c1(1.0, 3.0, 1.0, 0.5, 2.0))
    assert c1 == pytest.approx(1.0, rel=1e-12)
    # C2 = Σ ε̄_e (Q2 + ε̄_s) − Σ ε̄_e² = 2·(1·3) − 2 = 4 over two stored points.
    c2 = float(arclbf_c2([1.0, 1.0], 2.0, [1.0, 1.0]))
    assert c2 == pytest.approx(4.0, rel=1e-12)
    # (α3/γ) λmin(P_γ) = 1: B_ξ = C1 + sqrt(C1² + 2·C2) = 1 + 3 = 4.
    assert float(arclbf_xi_radius(1.0, 1.0, 1.0, c1, c2)) == pytest.approx(4.0, rel=1e-12)
    # No positive root (C1 < 0, C1² + 2 C2 < 0): V̇ < 0 for every ξ ≠ 0, radius 0.
    assert float(arclbf_xi_radius(1.0, 1.0, 1.0, -1.0, -1.0)) == 0.0


def test_irclf_radii_hand_values_and_the_maxima_of_3_54():
    c = float(irclf_constant(1.0, 0.0, 7.0))  # dΥ/dt = 0: C = 2 ε_b
    assert c == pytest.approx(2.0, rel=1e-12)
    assert float(irclf_constant(1.0, 0.5, 4.0)) == pytest.approx(2.0 * (1.0 + 2.0), rel=1e-12)
    b_zeta, b_ups = (float(r) for r in irclf_ultimate_radii(c, 1.0, 1.0, 4.0))
    assert b_zeta == pytest.approx(0.5, rel=1e-12)  # 2 / (2 sqrt(1·1·4))
    assert b_ups == pytest.approx(0.5, rel=1e-12)  # 2 / 4
    # The extents are the maxima of the thesis's coupled expressions (3.54).
    y = np.linspace(0.0, c / 4.0, 100001)
    literal_b_zeta = np.sqrt(np.maximum(c * y - 4.0 * y**2, 0.0) / (1.0 * 1.0))
    assert literal_b_zeta.max() == pytest.approx(b_zeta, rel=1e-8)
    literal_b_ups = (c + np.sqrt(c**2 - 4.0 * 1.0 * 1.0 * 4.0 * 0.0**2)) / (2.0 * 4.0)
    assert literal_b_ups == pytest.approx(b_ups, rel=1e-12)


def _arclf_case(kick=0.0):
    """A run whose V decays at 0.1/s, faster than the theorem's rate 0.02/s, with an optional late kick in ξ."""
    ts = np.linspace(0.0, 10.0, 1001)
    theta_tilde = np.stack([0.5 * np.exp(-0.05 * ts), 0.2 * np.exp(-0.05 * ts)], axis=1)
    xi = np.stack([0.1 * np.exp(-0.05 * ts), np.zeros_like(ts)], axis=1)
    xi[-50:, 0] += kick
    full_rank = ts >= 1.0
    return arclf_theorem_claim("test", ts, xi, theta_tilde, np.full(ts.shape, 0.01), full_rank, eta_a=1.0, eta_b=1.0,
                               P_gamma=P_GAMMA, alpha3=ALPHA3, gamma=2.0, robust_gain=1.2, eps_b=0.0, eps_u=0.0,
                               exact_targets=True)


def test_theorem1_claim_goes_not_held_outside_the_envelope():
    inside = _arclf_case()
    assert inside["held"] is True and inside["kind"] == "finding"
    outside = _arclf_case(kick=2.0)  # ξ pushed far out for the last 0.5 s: V above V(t_r) e^(−∫c)
    assert outside["held"] is False


def test_theorem1_claim_untested_without_full_rank():
    ts = np.linspace(0.0, 1.0, 11)
    claim = arclf_theorem_claim("test", ts, np.zeros((11, 2)), np.zeros((11, 2)), np.zeros(11), np.zeros(11, bool),
                                eta_a=1.0, eta_b=1.0, P_gamma=P_GAMMA, alpha3=ALPHA3, gamma=2.0, robust_gain=1.2,
                                eps_b=0.0, eps_u=0.0, exact_targets=True)
    assert claim["held"] is None


def _irclf_inputs(zeta_late=0.1):
    ts = np.linspace(0.0, 10.0, 101)
    zeta = np.where(ts < 2.0, 3.0, 0.1)
    zeta[-5:] = zeta_late
    return {"ts": ts, "zeta_norm": zeta, "upsilon_error": np.where(ts < 2.0, 1.0, 0.2), "eps_b": np.full(ts.shape, 1.0),
            "lam_H1": np.full(ts.shape, 4.0), "full": ts >= 1.0, "full_rank": ts >= 0.5, "slack_active": np.zeros(ts.shape, bool)}


def test_theorem3_claims_held_inside_and_not_held_when_pushed_out():
    kwargs = dict(alpha_q=1.0, lam_min_P=1.0, eta1=[0.1, 0.1], eta2=[0.1, 0.1], tag="test")
    claims, radii = irclf_theorem3_claims("p", _irclf_inputs(), **kwargs)
    assert radii["B_zeta"] == pytest.approx(0.5) and radii["B_upsilon"] == pytest.approx(0.5)
    assert [c["held"] for c in claims] == [True, True]
    claims, _ = irclf_theorem3_claims("p", _irclf_inputs(zeta_late=0.8), **kwargs)  # ‖ζ‖ leaves B_ζ = 0.5 at the end
    assert [c["held"] for c in claims] == [False, True]


def test_theorem3_claims_untested_without_rank():
    inputs = _irclf_inputs()
    inputs["full"] = inputs["full_rank"] = np.zeros(inputs["ts"].shape, bool)
    claims, radii = irclf_theorem3_claims("p", inputs, alpha_q=1.0, lam_min_P=1.0, eta1=[1.0], eta2=[1.0], tag="t")
    assert radii is None and [c["held"] for c in claims] == [None, None]


# --------------------------------------------------------------------------------------------- Theorem 4, Remark 18
@pytest.mark.slow  # ~25 s on 2 cores (one closed-loop compile); the Theorem 4 and Remark 18 claim tests below stay fast
def test_acceleration_oracle_gives_the_plants_qddot_consistent_with_the_true_upsilon():
    """The oracle's q̈ (left limit, input u_{k-1}) makes a recorded point exact: Ψ(q, q̇, q̈, u) Υ = q̈_a − B0 u to round-off,
    with Υ = [ϑ_true; B_true − B0] of a model 40 % off (the regressor is built apart from the equations of motion)."""
    import jax
    import jax.numpy as jnp

    from qpclbf_jax.estimators import ExactAccelerations
    from qpclbf_jax.plants import FootLeg

    plant = FootLeg()
    model = plant.scaled(1 / 1.4)
    oracle = ExactAccelerations(plant)
    b0 = model.control_map(jnp.zeros((3,)))
    upsilon = plant.augmented_parameters(b0)
    keys = jax.random.split(jax.random.PRNGKey(3), 3)

    @jax.jit
    @jax.vmap
    def one(q, qd, u):
        qdd = oracle.accelerations(q, qd, u)
        # Independent of the oracle: the plant's own vector field at (q, q̇) under u.
        vf = plant.vector_field(0.0, jnp.concatenate([q, qd]), u, jnp.zeros(3))[3:]
        return qdd, vf, model.augmented_regressor(q, qd, qdd, u) @ upsilon, qdd[2:] - b0 * u

    qdd, vf, predicted, target = one(0.1 * jax.random.normal(keys[0], (5, 3)), jax.random.normal(keys[1], (5, 3)),
                                     50.0 * jax.random.normal(keys[2], (5, 1)))
    np.testing.assert_allclose(np.asarray(qdd), np.asarray(vf), rtol=1e-14, atol=1e-12)
    np.testing.assert_allclose(np.asarray(predicted), np.asarray(target), rtol=0, atol=1e-10)
    assert float(np.max(np.abs(np.asarray(target)))) > 1.0  # a real test: the targets are not all zero
    # The switch: off, the filter's values pass through bit for bit; on, the oracle's point at this sample with u_{k-1}.
    q, qd, u_prev = jnp.array([0.01, 0.02, 0.03]), jnp.array([0.1, -0.2, 0.3]), jnp.array([7.0])
    kalman = (jnp.full((3,), 0.123), jnp.full((3, 3), 0.456), jnp.array([-1.0]))
    off = ExactAccelerations(plant, 0.0).choose(q, qd, u_prev, *kalman)
    for got, want in zip(off, kalman, strict=True):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    qdd, point, point_u = oracle.choose(q, qd, u_prev, *kalman)
    # lax.cond compiles its branch: equal to the eager evaluation to round-off (1 ulp seen), not bit for bit.
    np.testing.assert_allclose(np.asarray(qdd), np.asarray(plant.accelerations(q, qd, u_prev, jnp.zeros(3))), rtol=1e-14, atol=1e-14)
    np.testing.assert_array_equal(np.asarray(point), np.asarray(jnp.stack([q, qd, qdd], axis=-1)))
    np.testing.assert_array_equal(np.asarray(point_u), np.asarray(u_prev))
    with pytest.raises(ValueError, match="enabled"):
        ExactAccelerations(plant, 0.5)


def _theorem4_inputs(kind):
    ts = np.linspace(0.0, 20.0, 2001)
    decay = np.exp(-0.5 * ts)
    zeta = 2.0 * decay
    ups = 1.0 * decay
    if kind == "plateau":  # ultimately bounded: it decays, then sits at a constant size (Theorem 3 with C > 0)
        zeta, ups = np.maximum(zeta, 0.05), np.maximum(ups, 0.02)
    elif kind == "late_rise":
        zeta = zeta + np.where(ts > 18.0, 0.5, 0.0)
    elif kind == "diverged":
        zeta = zeta.copy()
        zeta[-3:] = np.nan
    return {"ts": ts, "zeta_norm": zeta, "upsilon_error": ups, "eps_b": np.full(ts.shape, 1e-12), "lam_H1": np.full(ts.shape, 4.0),
            "full": ts >= 2.0, "full_rank": ts >= 1.0, "slack_active": np.zeros(ts.shape, bool)}


def test_theorem4_claim_held_for_convergence_and_not_held_otherwise():
    from qpclbf_jax.experiments._ch3 import irclf_theorem4_claim

    assert irclf_theorem4_claim("p", _theorem4_inputs("converging"), "t")["held"] is True
    for kind in ("plateau", "late_rise", "diverged"):
        claim = irclf_theorem4_claim("p", _theorem4_inputs(kind), "t")
        assert claim["held"] is False and claim["kind"] == "finding", (kind, claim["detail"])
    inputs = _theorem4_inputs("converging")
    inputs["full"] = inputs["full_rank"] = np.zeros(inputs["ts"].shape, bool)
    assert irclf_theorem4_claim("p", inputs, "t")["held"] is None


def test_remark18_claims_direction():
    from qpclbf_jax.experiments._ch3 import remark18_claims

    kalman = {"B_zeta": 0.3, "C": 2.0, "lam_H1": 1.0, "late_max": 0.05}
    exact = {"B_zeta": 1e-6, "C": 1e-5, "lam_H1": 1.2, "late_max": 1e-4}
    assert [c["held"] for c in remark18_claims("t", "kf", "exact", kalman, exact)] == [True, True]
    assert [c["held"] for c in remark18_claims("t", "kf", "exact", exact, kalman)] == [False, False]
    mixed = {**exact, "late_max": 0.06}  # a smaller bound but a larger late error
    assert [c["held"] for c in remark18_claims("t", "kf", "exact", kalman, mixed)] == [True, False]


def _shipped(name):
    import tomllib
    from pathlib import Path

    import qpclbf_jax.experiments as experiments

    return tomllib.loads((Path(experiments.__file__).parent / "scenarios" / f"{name}.toml").read_text())


def test_the_check_fields_are_validated():
    """`exact_acceleration_check` needs a run without disturbances; `trajectory_cell` a grid value of every axis."""
    from qpclbf_jax.experiments import parse_scenario

    assert parse_scenario(_shipped("ch3-c1-foot-leg")).experiment["exact_acceleration_check"] is True
    data = _shipped("ch3-c1-foot-leg")
    data["disturbance"] = [{"type": "push", "magnitude": [0.0, 0.0, 10.0], "start": 1.0}]
    with pytest.raises(ValueError, match="experiment.exact_acceleration_check"):
        parse_scenario(data)
    assert parse_scenario(_shipped("e2.2-arclf-surface")).experiment["trajectory_cell"] == {"delta_theta": 0.5, "delta_b": -0.5}
    for cell, field in (({"delta_theta": 0.55, "delta_b": -0.5}, "trajectory_cell.delta_theta"),
                        ({"delta_theta": 0.5}, "trajectory_cell.delta_b"), ({"delta_theta": 0.5, "delta_b": -0.5, "mass": 1.0}, "trajectory_cell.mass")):
        data = _shipped("e2.2-arclf-surface")
        data["experiment"] = {"trajectory_cell": cell}
        with pytest.raises(ValueError, match=field):
            parse_scenario(data)
