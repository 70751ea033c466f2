"""`qpclbf tune`: presets listed, bad input rejected with exit status 2, a quick run writes JSON + PNG."""

import json

import pytest

from qpclbf_jax.cli import main
from qpclbf_jax.tuning import PRESETS, available_presets


def test_presets_name_shipped_scenarios_and_controller_fields():
    from qpclbf_jax.experiments import available_scenarios, load_scenario

    for name, preset in PRESETS.items():
        assert name in available_scenarios()
        scenario = load_scenario(preset.scenario)
        variant = next(v for v in scenario.variants if v["label"] == preset.variant)
        assert set(preset.initial) <= set(variant) and set(preset.grid) == set(preset.initial)


def test_list_and_errors(capsys):
    assert main(["tune", "--list"]) == 0
    assert capsys.readouterr().out.split() == available_presets()
    assert main(["tune", "e2.1-arclf-nominal"]) == 2
    assert "no tuning preset" in capsys.readouterr().err
    assert main(["tune", "e2.2-arclf-surface", "--steps", "0"]) == 2


@pytest.mark.slow
def test_quick_tune_writes_history_and_figures(tmp_path, capsys):
    assert main(["tune", "e2.2-baseline-surface", "--quick", "--quiet", "--lr", "0.05", "--out", str(tmp_path)]) == 0
    captured = capsys.readouterr()
    printed = captured.out
    assert captured.err == ""  # --quiet: no progress bar either
    assert "best of grid" in printed and "gradient-tuned" in printed
    data = json.loads((tmp_path / "e2.2-baseline-surface_tuning.json").read_text())
    assert data["learning_rate"] == data["preset"]["learning_rate"] == 0.05  # the value used, not the preset's 0.2
    manifest = json.loads((tmp_path / "manifest.json").read_text())["results"]["e2.2-baseline-surface_tuning"]
    assert manifest["status"] == "complete" and "--lr 0.05" in manifest["command"]
    runs = data["comparison"]["closed_loop_runs"]
    assert runs["grid"] == runs["tuning"] == 16
    assert len(data["history"]) == 4 and all(h["gains"]["gamma"] > 0 for h in data["history"])
    for name in data["figures"]:
        assert (tmp_path / name).stat().st_size > 1000
