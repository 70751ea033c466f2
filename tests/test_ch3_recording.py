"""Chapter 3 options of issue #17: the prediction-error recording rule, the exact U loop, the no-drift and push claims."""

import dataclasses
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qpclbf_jax.controllers import QPIRCLF, error_state_clf
from qpclbf_jax.controllers._qp_irclf import offer_point
from qpclbf_jax.estimators import KinematicKalmanFilter
from qpclbf_jax.experiments import load_scenario
from qpclbf_jax.experiments._ch3 import DRIFT_TOLERANCE, _c2, drift_claim, format_ch3_table, gain_at, pushes_in_window
from qpclbf_jax.experiments._run import quick_version
from qpclbf_jax.laws import AdaptiveRobustGain, ConcurrentLearning, HistoryStack, PredictionErrorGate
from qpclbf_jax.plants import FootLeg
from qpclbf_jax.sim import SinusoidReference

PLANT = FootLeg()
MODEL = FootLeg().scaled(1 / 1.4)


def make_proposed(**options):
    eta = jnp.array([1.0, 1.0, 0.01])
    return QPIRCLF(reference=SinusoidReference(0.175, 0.5), model=MODEL, clf=error_state_clf(jnp.eye(2), 1.0, 1),
                   robust_gain=AdaptiveRobustGain(1.0, 1.0, 3.0, 0.1), learning=ConcurrentLearning(eta, eta),
                   estimator=KinematicKalmanFilter(1e-3, 100.0, 1e-4, 1e-3, lag=50), u_min=-150.0, u_max=150.0, **options)


def _point(q, qd, u, d_ankle):
    """(Ψ, T) of (3.40) at one state with the true accelerations under an ankle disturbance d (a push when d != 0)."""
    n = PLANT.num_dof
    b0 = MODEL.control_map(jnp.zeros((n,)))
    u = jnp.atleast_1d(u)
    qdd = PLANT.accelerations(q, qd, u, jnp.zeros((n,)).at[2].set(d_ankle))
    return MODEL.augmented_regressor(q, qd, qdd, u), qdd[2:] - b0 * u


@eqx.filter_jit
def _offer_sequence(ctrl, points, estimate):
    def body(carry, item):
        stack, gate = carry
        psi, target = item
        stack, gate, stored = offer_point(ctrl, stack, gate, psi, target, estimate, True)
        return (stack, gate), stored

    init = (HistoryStack.empty(31, (1, 3)), PredictionErrorGate.empty())
    return jax.lax.scan(body, init, points)


def _points(key, num, push_at):
    """`num` clean points at random states (target noise 0.05, the size of the KF's smoothed-acceleration error), and a
    30 N·m push at index `push_at`."""
    k1, k2, k3, k4 = jax.random.split(key, 4)
    q = jnp.array([[-0.03, 0.0, 0.0]]) + jax.random.uniform(k1, (num, 3), minval=-1, maxval=1) * jnp.array([[0.005, 0.05, 0.17]])
    qd = jax.random.uniform(k2, (num, 3), minval=-1, maxval=1) * jnp.array([[0.05, 0.2, 0.1]])
    u = jax.random.uniform(k3, (num,), minval=-60, maxval=60)
    d = jnp.zeros((num,)).at[push_at].set(30.0)
    psi, target = jax.vmap(_point)(q, qd, u, d)
    return psi, target + 0.05 * jax.random.normal(k4, target.shape)


def test_prediction_error_rule_rejects_a_pushed_point_and_admits_clean_ones():
    """With the estimate at the true Υ, the push's B·d_a is the pushed point's prediction error: the new rule keeps it out
    and still admits the clean points around it; the literal novelty rule stores it (the Ch.3 Condition 2 failure)."""
    upsilon = PLANT.augmented_parameters(MODEL.control_map(jnp.zeros((3,))))
    psi, target = _points(jax.random.PRNGKey(0), 20, push_at=12)
    (stack, gate), stored = _offer_sequence(make_proposed(recording="prediction_error"), (psi, target), upsilon)
    stored = np.asarray(stored)
    assert not stored[12]
    assert stored[13]  # the clean point right after the push is admitted
    assert stored.sum() >= 15  # the clean points still fill the stack (novelty rejects a few)
    errors = np.abs(np.asarray(jnp.einsum("mqr,r->mq", stack.regressors, upsilon) - stack.targets))[np.asarray(stack.mask)]
    assert errors.max() < 0.3  # no disturbed point inside
    (_, _), stored_literal = _offer_sequence(make_proposed(recording="novelty"), (psi, target), upsilon)
    assert bool(stored_literal[12])  # the literal rule admits it: the point is novel


def test_gate_scale_is_robust_and_cannot_lock_out():
    gate = PredictionErrorGate.empty()
    gate, ok = gate.test(jnp.array([1.0]), 4.0, 0.05)
    assert bool(ok) and float(gate.scale_sq) == 1.0  # the first candidate sets the scale
    g2, ok = gate.test(jnp.array([100.0]), 4.0, 0.05)
    assert not bool(ok)
    np.testing.assert_allclose(float(g2.scale_sq), 1.05)  # an outlier only inflates s² by 1 + λ
    g2b, ok = gate.test(jnp.array([2.0]), 4.0, 0.05)
    assert bool(ok)
    np.testing.assert_allclose(float(g2b.scale_sq), 0.95 + 0.05 * 4.0)  # an admitted one enters the mean square
    g3, ok = gate.test(jnp.array([3.9]), 4.0, 0.05)
    assert bool(ok)
    same, ok = gate.test(jnp.array([100.0]), 4.0, 0.05, enabled=False)
    assert not bool(ok) and float(same.scale_sq) == float(gate.scale_sq)
    # A lasting 100x rise of the error level is admitted again after a bounded number of candidates.
    results = []
    for _ in range(250):  # (100/4)² / 1.05^n <= 1 at n = 133
        gate, ok = gate.test(jnp.array([100.0]), 4.0, 0.05)
        results.append(bool(ok))
    assert any(results)


def test_exact_u_loop_satisfies_its_algebraic_equation():
    r"""u_loop='exact': B_0 u + Ψ̂(u)Υ̂ + v_opt = q̈_a^d with U = diag(u) of this very sample (spec §4.1), unsaturated."""
    x = jnp.array([-0.03, 0.01, 0.05, 0.0, 0.1, 0.2])
    for loop, expect_exact in (("exact", True), ("previous", False)):
        ctrl = make_proposed(u_loop=loop)
        _, state = ctrl.init(0.0, x)
        estimate = state.estimate.at[-1].set(-0.4 * float(MODEL.control_map(jnp.zeros((3,)))[0]))  # ΔB̂ = −0.4 b0
        state = eqx.tree_at(lambda s: (s.estimate, s.u_prev), state, (estimate, jnp.array([20.0])))
        u, new, diag = ctrl.sample(0.3, x, (), state)
        assert abs(float(u[0])) < 150.0
        b0 = ctrl.model.control_map(jnp.zeros((3,)))
        _, _, ref_ddot = ctrl.reference.derivatives(0.3, 2)
        psi_u = ctrl.model.augmented_regressor(x[:3], x[3:], new.acceleration, u)
        residual = float((b0 * u + psi_u @ estimate + diag.v_opt - ref_ddot)[0])
        if expect_exact:
            assert abs(residual) < 1e-9
            np.testing.assert_allclose(np.asarray(new.v_ad), np.asarray(psi_u @ estimate), rtol=1e-12)
        else:  # the default uses u_{k-1} = 20 in Û, so the equation with this sample's u is off by ΔB̂(u - 20)
            assert abs(residual) > 1e-3


def test_drift_claim_computes_what_it_says():
    bound = 3.0 * np.sqrt(1.1)
    tol = DRIFT_TOLERANCE * bound
    assert drift_claim("p", 1.5, 1.5 + 0.9 * tol, bound, 50, 100, "C")["held"] is True
    assert drift_claim("p", 1.5, 1.5 + 1.1 * tol, bound, 50, 100, "C")["held"] is False
    ts = np.linspace(0, 100, 10001)
    kr = 1.0 + 0.01 * ts
    np.testing.assert_allclose(gain_at(ts, kr, 50.0), 1.5)


def _fake_results(scenario, fmin):
    res = {}
    for v in scenario.variants:
        res[v["label"]] = {k: 1.0 for k in ("RMSEt", "umax", "RMSu", "RMSExi", "RMSExi_known", "Fsr_max", "Fsl_max", "Fsr_min",
                                            "Fsl_min", "Kr_max_reached", "Kr_mid", "Kr_final")}
        res[v["label"]].update(Fsr_min_late=fmin, Fsl_min_late=fmin)
    return {"results": res}


def test_push_claims_are_not_tested_without_a_push_in_the_horizon():
    full = load_scenario("ch3-c2-foot-leg-push")
    assert pushes_in_window(full) == 2
    short = dataclasses.replace(full, simulation={**full.simulation, "t_final": 5.0})
    if pushes_in_window(quick_version(full)) == 0:  # quick mode without event scaling: every push claim is not tested
        assert pushes_in_window(short) == 0
    for scenario, tested in ((short, False), (full, True)):
        claims = _c2(scenario, _fake_results(scenario, -5.0))
        push_claims = [c for c in claims if "K_r" not in c["claim"]]
        assert push_claims and all((c["held"] is not None) == tested for c in push_claims)


def test_table_sets_each_variant_beside_its_types_thesis_column():
    scenario = load_scenario("ch3-c2-foot-leg-push")
    out = _fake_results(scenario, 1.0)
    table = format_ch3_table(scenario, out["results"])
    row = next(line for line in table.splitlines() if line.startswith("| RMSEt |"))
    thesis = [cell.split("/")[1].strip() for cell in row.strip("|").split("|")[1:]]
    expected = {"qp_irclf": "0.04", "adaptive_qp_rclf": "0.09", "qp_rclf": "0.12"}
    assert thesis == [expected[v["type"]] for v in scenario.variants]


@pytest.mark.parametrize("field, value", [("recording", "reject"), ("u_loop", "solve"), ("record_scale_rate", 2.0)])
def test_options_are_validated_at_the_boundary(field, value):
    with pytest.raises(ValueError, match=field):
        make_proposed(**{field: value})


def test_scenario_notes_are_validated_and_rendered(tmp_path):
    """The generic `[notes]` table: strings only, rendered after the claims (where the Ch.3 mechanisms are written)."""
    import tomllib

    from qpclbf_jax.experiments._reproduce import _experiment_section
    from qpclbf_jax.experiments._schema import parse_scenario

    scenario = load_scenario("ch3-c2-foot-leg-push")
    data = tomllib.loads(Path(scenario.source).read_text())
    parsed = parse_scenario({**data, "notes": {"why": "because | of this"}})
    assert parsed.notes == {"why": "because | of this"}
    with pytest.raises(ValueError, match="notes.why"):
        parse_scenario({**data, "notes": {"why": 3}})
    output = {"figures": [], "table": "", "claims": [{"claim": "c", "held": False, "detail": "d", "kind": "finding"}]}
    text = "\n".join(_experiment_section(parsed.name, parsed, output, None, 1.0, tmp_path))
    assert "- **why**: because \\| of this" in text and text.index("**why**") > text.index("| c |")
