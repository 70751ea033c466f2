"""`qpclbf reproduce`: registry of experiments, the report and its failure reporting."""

import json

import pytest

from qpclbf_jax.experiments import _reproduce, available_scenarios, registered_experiments, reproduce, scenario_chapter


def test_every_shipped_scenario_belongs_to_a_chapter():
    chapters = {scenario_chapter(n) for n in available_scenarios()}
    assert {2, 3, 5} <= chapters
    assert sorted(registered_experiments()) == sorted(available_scenarios())
    assert all(scenario_chapter(n) == 5 for n in registered_experiments(5))
    assert scenario_chapter("e2.4-dbeta-grid") == 2 and scenario_chapter("ch3-c1-foot-leg") == 3
    with pytest.raises(ValueError, match="names no chapter"):
        scenario_chapter("my-scenario")
    with pytest.raises(ValueError, match="chapter must be one of"):
        registered_experiments(9)


def test_quick_report_has_figure_table_claims_and_proposals(tmp_path, monkeypatch):
    # One real experiment end to end, plus one that fails: the failure is reported, not skipped.
    # The cheapest experiment with figures and claims (6 s quick; e2.1 took 24 s).
    monkeypatch.setattr(_reproduce, "available_scenarios", lambda: ["e2.2-baseline-surface", "e2.3-arclbf-push"])
    real_run = _reproduce.run_scenario

    def run(scenario, folder, **kwargs):
        if scenario.name == "e2.3-arclbf-push":
            raise RuntimeError("injected failure")
        return real_run(scenario, folder, **kwargs)

    monkeypatch.setattr(_reproduce, "run_scenario", run)
    report = reproduce(tmp_path, quick=True)
    text = (tmp_path / "report.md").read_text()
    rows = {e["name"]: e for e in report["experiments"]}
    assert rows["e2.2-baseline-surface"]["status"] == "ok" and rows["e2.3-arclbf-push"]["status"] == "failed"
    assert "injected failure" in text and "**FAILED**" in text
    assert rows["e2.2-baseline-surface"]["figures"]
    for figure in rows["e2.2-baseline-surface"]["figures"]:
        assert (tmp_path / figure).exists()
        if figure.endswith(".png"):
            assert f"]({figure})" in text
    assert "| claim | kind | verdict | detail |" in text
    assert rows["e2.2-baseline-surface"]["claims_held"] + rows["e2.2-baseline-surface"]["claims_not_held"] > 0
    assert "Values the thesis leaves unstated" in text
    assert "Quick run" in text
    assert json.loads((tmp_path / "report.json").read_text())["quick"] is True


@pytest.mark.slow  # 40 s; `.ci/run`'s quick reproduce runs two jobs end to end
def test_parallel_jobs_write_the_same_report_rows(tmp_path, monkeypatch):
    monkeypatch.setattr(_reproduce, "available_scenarios", lambda: ["e2.2-baseline-surface", "e2.1-arclf-nominal"])
    report = reproduce(tmp_path, quick=True, jobs=2)
    # Report order (by chapter, then name), not the order in which the workers finished.
    assert [e["name"] for e in report["experiments"]] == ["e2.1-arclf-nominal", "e2.2-baseline-surface"]
    assert all(e["status"] == "ok" for e in report["experiments"]), (tmp_path / "report.md").read_text()
    assert (tmp_path / "e2.2-baseline-surface" / "e2.2-baseline-surface.json").exists()
    with pytest.raises(ValueError, match="jobs"):
        reproduce(tmp_path, quick=True, jobs=0)
