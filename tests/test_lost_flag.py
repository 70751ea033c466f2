"""`diverged` and `lost` are different flags: a diverged run's metrics are NaN, a lost run tracked badly; both are counted."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qpclbf_jax import simulate
from qpclbf_jax.experiments import evaluate_claims, load_scenario
from qpclbf_jax.experiments._build import build_controller, build_plant, build_reference, simulate_kwargs
from qpclbf_jax.plants import InvertedPendulum
from qpclbf_jax.sweep import monte_carlo, summarise

from .helpers import make_qp_clbf, make_qp_clf

FLOAT_METRICS = ("rmse", "rmse_rate", "rms_u", "peak_u", "barrier_violation", "barrier_violation_integral",
                 "saturation_fraction", "relaxed_fraction", "peak_tracking_error")


@pytest.mark.parametrize("case", ["nan_x0", "inf_x0", "nan_parameter"])
def test_a_diverged_run_reports_nan_metrics_not_zero(case):
    plant, x0 = InvertedPendulum(), jnp.zeros(2)
    if case == "nan_x0":
        x0 = jnp.array([jnp.nan, 0.0])
    elif case == "inf_x0":
        x0 = jnp.array([0.0, jnp.inf])
    else:
        plant = InvertedPendulum(theta=jnp.array([jnp.nan, -1.0]))
    m = simulate(plant, make_qp_clf(), x0, t_final=0.1, dt=1e-3).metrics
    assert bool(m.diverged) and bool(m.lost)
    for name in FLOAT_METRICS:
        assert np.all(np.isnan(np.asarray(getattr(m, name)))), name


def test_a_healthy_run_is_neither_diverged_nor_lost():
    m = simulate(InvertedPendulum(), make_qp_clf(), jnp.zeros(2), t_final=0.5, dt=1e-3).metrics
    assert not bool(m.diverged) and not bool(m.lost)
    assert 0 < float(m.peak_tracking_error) < math.pi / 2


def _three_members():
    """Member 0 tracks, member 1 starts at NaN (diverges), member 2 starts at 1.2 rad and falls (lost, finite)."""
    controller = make_qp_clf(amplitude=0.1, u_max=0.5)  # sin(1.2) = 0.93 > u_max: nothing can hold it up there
    root = jax.random.PRNGKey(0)
    keys = jax.random.split(root, 3)
    starts = jnp.array([[0.0, 0.0], [jnp.nan, 0.0], [1.2, 0.0]])

    def member(key):
        index = jnp.argmax(jnp.all(keys == key[None], axis=-1))  # which member this key is (monte_carlo splits the same way)
        m = simulate(InvertedPendulum(), controller, starts[index], t_final=3.0, dt=1e-3, save_every=100).metrics
        return {"rmse": m.rmse[0], "peak_tracking_error": m.peak_tracking_error, "diverged": m.diverged, "lost": m.lost}

    return monte_carlo(member, root, 3, chunk_size=2)


def test_monte_carlo_with_one_nan_member_and_one_lost_member():
    out = jax.tree_util.tree_map(np.asarray, _three_members().outputs)
    np.testing.assert_array_equal(out["diverged"], [False, True, False])
    np.testing.assert_array_equal(out["lost"], [False, True, True])
    assert np.isfinite(out["rmse"][0]) and np.isnan(out["rmse"][1]) and np.isfinite(out["rmse"][2])
    assert out["peak_tracking_error"][2] > math.pi / 2  # it fell: finite, but far off the reference
    summary = summarise(out)
    assert summary["diverged"]["count"] == 1
    assert summary["lost"]["count"] == 2  # the diverged member is lost too
    assert summary["rmse"]["non_finite"] == 1  # the NaN member is counted ...
    np.testing.assert_allclose(summary["rmse"]["mean"], np.mean(out["rmse"][[0, 2]]))  # ... and left out
    assert summary["rmse"]["min"] == pytest.approx(out["rmse"][0])  # sorting never ranks the NaN member best


def test_lost_bound_and_barrier_tolerance_are_the_scenarios_choice():
    # Starting at 2 rad/s, outside the |v| <= 1 rad/s velocity barrier: breached by 1 rad/s > 0.1 (the default).
    controller, x0 = make_qp_clbf(), jnp.array([0.0, 2.0])
    run = lambda **kw: simulate(InvertedPendulum(), controller, x0, t_final=0.2, dt=1e-3, **kw).metrics
    default = run()
    assert float(default.barrier_violation) > 0.1 and bool(default.lost) and not bool(default.diverged)
    assert not bool(run(lost_barrier_tolerance=math.inf).lost)
    # A tracking bound below the run's peak error makes it lost; the plant's default does not.
    peak = float(default.peak_tracking_error)
    assert bool(run(lost_barrier_tolerance=math.inf, lost_bound=0.5 * peak).lost)


def _generic_scenario():
    # Renamed: only the generic claims are evaluated (the registered E2.2 ones need a whole grid).
    return dataclasses.replace(load_scenario("e2.2-baseline-surface"), name="generic-claims-only")


def test_claims_count_diverged_and_lost_apart():
    scenario = _generic_scenario()
    grid = lambda values: np.asarray(values).reshape(1, 3)
    results = {}
    for variant in scenario.variants:
        results[variant["label"]] = {"peak_u": grid([1.0, 1.0, np.nan]), "diverged": grid([False, False, True]),
                                     "lost": grid([False, True, True])}
    claims = evaluate_claims(scenario, {"results": results, "axes": {}})
    generic = [c for c in claims if "no run" in c["claim"]]
    diverged = [c for c in generic if "diverged" in c["claim"] and "lost" not in c["claim"]]
    lost = [c for c in generic if "no run lost" in c["claim"]]
    assert len(diverged) == len(lost) == len(scenario.variants)
    assert all(c["held"] is False and c["detail"] == "1 of 3 run(s) diverged" for c in diverged)
    assert all(c["held"] is False and c["detail"] == "2 of 3 run(s) lost" for c in lost)
    assert all("peak |e| > 1.571" in c["claim"] for c in lost)  # the pendulum's default bound, pi/2


def test_claims_without_a_lost_flag_read_not_tested():
    scenario = _generic_scenario()
    results = {v["label"]: {"peak_u": np.ones(2), "diverged": np.zeros(2, bool)} for v in scenario.variants}
    lost = [c for c in evaluate_claims(scenario, {"results": results, "axes": {}}) if "no run lost" in c["claim"]]
    assert lost and all(c["held"] is None for c in lost)


def _baseline_corner(t_final):
    scenario = load_scenario("e2.2-baseline-surface")
    variant = next(v for v in scenario.variants if v["robust_gain"] == 0.0)
    model, reference = build_plant(scenario.model), build_reference(scenario.reference)
    controller = build_controller(variant, model, reference, scenario.simulation["dt"])
    plant = build_plant(scenario.plant).perturbed(-0.5, 0.5)
    kwargs = {**simulate_kwargs({**scenario.simulation, "t_final": t_final}), "save_every": 100}
    return simulate(plant, controller, jnp.asarray(scenario.simulation["x0"]), **kwargs).metrics


@pytest.mark.slow
def test_e2_2_baseline_corner_is_lost_at_full_horizon():
    # Δθ = -0.5, Δb = +0.5, K_r = 0: the issue measured the pendulum spinning to 45 rad over 50 s, unflagged.
    m = _baseline_corner(50.0)
    assert not bool(m.diverged)
    assert bool(m.lost)
    assert float(m.peak_tracking_error) > math.pi / 2
