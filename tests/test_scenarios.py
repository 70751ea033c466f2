"""Scenario files: validation at the boundary, the CLI, and the shipped files."""

import json
import subprocess
import sys

import pytest
import tomllib

from qpclbf_jax.experiments import available_scenarios, load_scenario, parse_scenario
from qpclbf_jax.experiments._schema import SCENARIO_DIR


def _base():
    return tomllib.loads((SCENARIO_DIR / "e2.2-baseline-surface.toml").read_text())


def test_shipped_scenarios_validate():
    names = available_scenarios()
    assert "e2.2-baseline-surface" in names
    for name in names:
        scenario = load_scenario(name)
        assert scenario.proposals, f"{name} must list the values the thesis leaves unstated"


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda d: d["controller"].update(gamma=-1.0), r"controller.gamma.*> 0"),
        (lambda d: d["controller"].update(u_max=0.0), r"u_max.*> 0"),
        (lambda d: d["controller"].update(robust_gain=-0.1), r"robust_gain.*>= 0"),
        (lambda d: d["controller"].update(slack_weight="big"), r"slack_weight.*number"),
        (lambda d: d["controller"].update(gain_typo=1.0), r"gain_typo.*unknown field"),
        (lambda d: d.update(extra_table={}), r"extra_table.*unknown field"),
        (lambda d: d["controller"].update(Q=[[1.0, 2.0], [2.0, 1.0]]), r"Q.*positive definite"),
        (lambda d: d["controller"].update(Q=[[1.0, 0.0]]), r"Q.*2x2"),
        (lambda d: d["simulation"].update(x0=[0.0, 0.0, 1.0]), r"x0.*2 numbers"),
        (lambda d: d["simulation"].update(dt=-0.001), r"dt.*> 0"),
        (lambda d: d["simulation"].update(save_every=7), r"save_every.*divisor"),
        (lambda d: d["simulation"].update(checkpoint="always"), r"checkpoint.*one of"),
        (lambda d: d["sweep"]["axes"].update(delta_b={"start": -1.5, "stop": 0.5, "num": 3}), r"delta_b.*\(-1, inf\)"),
        (lambda d: d["sweep"]["axes"].update(delta_theta=[-1.0, 0.0]), r"delta_theta.*\(-1, inf\)"),
        (lambda d: d["sweep"].update(metrics=["rmsee"]), r"metrics\[0\].*one of"),
        (lambda d: d["variants"][1].update(label="QP-CLF (Kr=0)"), r"label.*duplicate"),
        (lambda d: d["controller"].update(type="qp_magic"), r"type.*one of"),
        (lambda d: d["controller"].update(v_max=2.0), r"controller.v_max.*unknown field"),
        (lambda d: d["variants"][0].update(type="qp_clbf", v_min=1.0, v_max=0.5), r"variants\[0\].v_max.*v_max > v_min"),
    ],
)
def test_bad_scenarios_name_the_field(mutate, match):
    data = _base()
    mutate(data)
    with pytest.raises(ValueError, match=match):
        parse_scenario(data)


def test_unknown_scenario_name():
    with pytest.raises(ValueError, match="unknown scenario"):
        load_scenario("no-such-scenario")


def test_cli_check_rejects_bad_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text((SCENARIO_DIR / "e2.2-baseline-surface.toml").read_text().replace("u_max = 3.0", "u_max = -3.0"))
    out = subprocess.run([sys.executable, "-m", "qpclbf_jax.cli", "check", str(bad)], capture_output=True, text=True)
    assert out.returncode == 2
    assert "controller.u_max" in out.stderr or "u_max" in out.stderr


def test_cli_quick_run_writes_json_and_png(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "qpclbf_jax.cli", "run", "e2.2-baseline-surface", "--quick", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=600,
    )
    assert out.returncode == 0, out.stderr
    assert "RMSEx" in out.stdout and "claims" in out.stdout
    doc = json.loads((tmp_path / "e2.2-baseline-surface.json").read_text())
    assert doc["scenario"]["quick"] is True
    assert set(doc["results"]) == {"QP-CLF (Kr=0)", "QP-CLF robust (Kr=1.2)"}
    assert len(doc["results"]["QP-CLF (Kr=0)"]["rmse"]) == 3
    assert (tmp_path / "e2.2-baseline-surface_rmse.png").stat().st_size > 10_000
    assert all("held" in c for c in doc["claims"])


# ---------------------------------------------------------------- quick mode tests what full mode tests
def test_quick_event_times_fall_inside_the_horizon_for_every_shipped_scenario():
    from qpclbf_jax.experiments import quick_version
    from qpclbf_jax.experiments._run import event_windows

    checked = 0
    for name in available_scenarios():
        full = load_scenario(name)
        quick = quick_version(full)
        horizon = quick.simulation["t_final"]
        full_windows, quick_windows = event_windows(full), event_windows(quick)
        assert len(full_windows) == len(quick_windows), name
        for (s_full, _), (start, end) in zip(full_windows, quick_windows, strict=True):
            if s_full < full.simulation["t_final"]:  # an event of the full run is an event of the quick run
                assert 0.0 <= start < end <= horizon or start == end < horizon, (name, start, end, horizon)
                checked += 1
        # The order of the events is kept (the second push still follows the first).
        order = sorted(range(len(full_windows)), key=lambda i: full_windows[i][0])
        assert order == sorted(range(len(quick_windows)), key=lambda i: quick_windows[i][0]), name
    assert checked >= 6  # E2.3, E2.4 (one push each), Ch.3 Conditions 2 and 4 (two each)


def test_quick_push_keeps_its_impulse_and_order():
    from qpclbf_jax.experiments import quick_version

    quick = quick_version(load_scenario("ch3-c4-crane-push"))  # pushes at 30 s and 60 s, 1 s each, over 100 s
    pushes = [d for d in quick.disturbances if d["type"] == "push"]
    assert [(p["start"], p["duration"]) for p in pushes] == [(1.5, 1.0), (3.0, 1.0)]


def test_a_quick_claim_with_no_event_is_not_tested():
    """A push claim on a run that has no push inside its horizon is held=None ('not tested'), never 'held'."""
    import dataclasses

    import numpy as np

    from qpclbf_jax.experiments._claims import _REGISTRY, claim_verdict

    scenario = load_scenario("e2.3-arclbf-push")
    no_push = dataclasses.replace(scenario, disturbances=[{**d, "start": 100.0} for d in scenario.disturbances])

    class _Traj:  # just what the E2.3 claims read
        ts = np.linspace(0.0, 5.0, 51)
        diagnostics = type("D", (), {"tracking_error": np.zeros((51, 1)), "v_opt": np.zeros((51, 1))})()
        controller_states = (np.zeros((51, 4, 8)), np.ones((51, 9)))
        discrete_states = None

    import jax

    from qpclbf_jax.laws import HistoryStack

    _Traj.discrete_states = type("S", (), {"stack": jax.vmap(lambda _: HistoryStack.empty(5, (1, 4)))(np.arange(51))})()
    output = {"trajectories": {"QP-ARCLBF": _Traj()}, "results": {"QP-ARCLBF": {"barrier_violation": 0.0, "rmse": 0.01}}}
    claims = _REGISTRY["e2.3-arclbf-push"](no_push, output)
    push_claims = [c for c in claims if "push" in c["claim"]]
    assert push_claims and all(claim_verdict(c) == "not tested" for c in push_claims)
    claims = _REGISTRY["e2.3-arclbf-push"](scenario, output)  # with the push inside the horizon it is evaluated
    assert all(c["held"] is True for c in claims if "push" in c["claim"])
    e24 = load_scenario("e2.4-dbeta-grid")
    e24_no_push = dataclasses.replace(e24, disturbances=[{**d, "start": 100.0} for d in e24.disturbances])
    claims = _REGISTRY["e2.4-dbeta-grid"](e24_no_push, {"axes": {"disturbance.0.magnitude": [3.0]}, "results": {}})
    assert claims and all(claim_verdict(c) == "not tested" for c in claims)


def test_notes_table_is_validated_and_reaches_the_report(tmp_path):
    from qpclbf_jax.experiments._reproduce import _experiment_section

    data = _base()
    data["notes"] = {"claim_x": 3}
    with pytest.raises(ValueError, match="notes"):
        parse_scenario(data)
    data["notes"] = {"claim_x": "NOT held because of the mechanism, ablation 1.0 vs 2.0"}
    scenario = parse_scenario(data)
    lines = _experiment_section(scenario.name, scenario, {"table": "t", "figures": []}, None, 1.0, tmp_path)
    assert any("claim_x" in line and "ablation 1.0 vs 2.0" in line for line in lines)
