"""`qpclbf` user errors: each is one line on stderr naming the flag or field and what it accepts, exit status 2, no traceback.

Every case here is refused before any simulation is compiled (they run in well under a second each).
Scenario-file schema cases are in test_scenarios.py; these are the command line's own.
"""

import json
import os

import pytest

from qpclbf_jax.cli import main
from qpclbf_jax.experiments._schema import SCENARIO_DIR

BASELINE = (SCENARIO_DIR / "e2.2-baseline-surface.toml").read_text()


def _file(name, text="x"):
    def make(tmp):
        (tmp / name).write_text(text)
    return make


def _bytes(name, data):
    def make(tmp):
        (tmp / name).write_bytes(data)
    return make


def _manifest_entry(folder, name):
    def make(tmp):
        (tmp / folder).mkdir(parents=True, exist_ok=True)
        entry = {"status": "interrupted", "started": "2026-01-01T00:00:00+00:00"}
        (tmp / folder / "manifest.json").write_text(json.dumps({"format": 1, "results": {name: entry}}))
    return make


def _legacy_result(folder, name):
    def make(tmp):
        (tmp / folder).mkdir(parents=True, exist_ok=True)
        (tmp / folder / f"{name}.json").write_text("{}")
    return make


# (id, argv, setup, substrings the one line must contain)
CASES = [
    ("run-out-is-file", ["run", "e2.2-baseline-surface", "--out", "afile"], _file("afile"), ["--out", "is a file", "folder"]),
    ("run-out-not-creatable", ["run", "e2.2-baseline-surface", "--out", "/proc/qpclbf-no/such"], None,
     ["--out", "cannot create"]),
    ("run-out-not-writable", ["run", "e2.2-baseline-surface", "--out", "/proc"], None, ["--out", "not writable"]),
    ("run-out-under-a-file", ["run", "e2.2-baseline-surface", "--out", "afile/sub"], _file("afile"), ["--out", "cannot create"]),
    ("run-unknown-scenario", ["run", "no-such-scenario"], None, ["unknown scenario", "e2.2-baseline-surface"]),
    ("run-missing-file", ["run", "missing.toml"], None, ["missing.toml", "does not exist"]),
    ("run-scenario-is-folder", ["run", "."], None, ["Is a directory"]),
    ("check-bad-toml", ["check", "bad.toml"], _file("bad.toml", "[scenario\nname = 1"), ["bad.toml", "TOML"]),
    ("check-binary-file", ["check", "bin.toml"], _bytes("bin.toml", b"\xff\xfe\x00\x81"), ["utf-8"]),
    ("run-batch-zero", ["run", "e2.2-baseline-surface", "--batch", "0"], None, ["--batch", "int >= 1", "'0'"]),
    ("run-batch-negative", ["run", "e2.2-baseline-surface", "--batch", "-3"], None, ["--batch", "int >= 1"]),
    ("run-batch-not-int", ["run", "e2.2-baseline-surface", "--batch", "abc"], None, ["--batch", "int >= 1", "'abc'"]),
    ("run-batch-fraction", ["run", "e2.2-baseline-surface", "--batch", "2.5"], None, ["--batch", "int >= 1"]),
    ("run-batch-wrong-runner", ["run", "e2.1-arclf-nominal", "--batch", "4", "--out", "o"], None,
     ["--batch", "['surface']", "'single'"]),
    ("run-unknown-flag", ["run", "e2.2-baseline-surface", "--frobnicate"], None, ["unrecognized arguments", "--frobnicate"]),
    ("run-no-scenario", ["run"], None, ["required", "scenario"]),
    ("unknown-command", ["frobnicate"], None, ["invalid choice", "run", "reproduce"]),
    ("run-existing-result", ["run", "e2.2-baseline-surface", "--out", "res"],
     _manifest_entry("res", "e2.2-baseline-surface"), ["already holds", "e2.2-baseline-surface", "interrupted", "--force"]),
    ("run-existing-legacy-json", ["run", "e2.2-baseline-surface", "--out", "res"],
     _legacy_result("res", "e2.2-baseline-surface"), ["already holds", "e2.2-baseline-surface.json", "--force"]),
    ("tune-lr-zero", ["tune", "e2.2-baseline-surface", "--lr", "0"], None, ["--lr", "finite number > 0", "'0'"]),
    ("tune-lr-negative", ["tune", "e2.2-baseline-surface", "--lr", "-0.1"], None, ["--lr", "finite number > 0"]),
    ("tune-lr-nan", ["tune", "e2.2-baseline-surface", "--lr", "nan"], None, ["--lr", "finite number > 0", "'nan'"]),
    ("tune-lr-inf", ["tune", "e2.2-baseline-surface", "--lr", "inf"], None, ["--lr", "finite number > 0"]),
    ("tune-lr-text", ["tune", "e2.2-baseline-surface", "--lr", "fast"], None, ["--lr", "finite number > 0", "'fast'"]),
    ("tune-steps-zero", ["tune", "e2.2-baseline-surface", "--steps", "0"], None, ["--steps", "int >= 1"]),
    ("tune-steps-text", ["tune", "e2.2-baseline-surface", "--steps", "many"], None, ["--steps", "int >= 1"]),
    ("tune-no-preset", ["tune", "e2.1-arclf-nominal"], None, ["no tuning preset", "e2.2-baseline-surface"]),
    ("tune-no-scenario", ["tune"], None, ["give a scenario", "--list"]),
    ("tune-out-is-file", ["tune", "e2.2-baseline-surface", "--out", "afile"], _file("afile"), ["--out", "is a file"]),
    ("tune-existing-result", ["tune", "e2.2-baseline-surface", "--out", "res"],
     _manifest_entry("res", "e2.2-baseline-surface_tuning"), ["already holds", "--force"]),
    ("reproduce-unknown-chapter", ["reproduce", "--chapter", "9", "--out", "rep"], None,
     ["chapter must be one of", "[2, 3, 4, 5]", "9"]),
    ("reproduce-chapter-text", ["reproduce", "--chapter", "two"], None, ["--chapter", "invalid int", "'two'"]),
    ("reproduce-jobs-zero", ["reproduce", "--jobs", "0"], None, ["--jobs", "int >= 1"]),
    ("reproduce-out-is-file", ["reproduce", "--out", "afile"], _file("afile"), ["--out", "is a file"]),
    ("reproduce-existing-report", ["reproduce", "--chapter", "4", "--out", "rep"], _manifest_entry("rep", "report"),
     ["already holds", "'report'", "--force"]),
    ("reproduce-existing-experiment", ["reproduce", "--chapter", "4", "--out", "rep"],
     _legacy_result("rep/ch4-flexible-joint", "ch4-flexible-joint"), ["already holds", "ch4-flexible-joint", "--force"]),
    ("check-unknown-flag", ["check", "x.toml", "--fast"], None, ["unrecognized arguments", "--fast"]),
]


@pytest.mark.parametrize(("argv", "setup", "expected"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_user_error_is_one_line_exit_2(argv, setup, expected, tmp_path, monkeypatch, capsys):
    if "--out" in argv and argv[argv.index("--out") + 1] == "/proc" and os.path.isdir("/proc") is False:
        pytest.skip("no /proc")
    monkeypatch.chdir(tmp_path)
    if setup is not None:
        setup(tmp_path)
    before = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*") if p.is_file()}
    assert main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert "Traceback" not in captured.err
    for text in expected:
        assert text.lower() in lines[0].lower(), (text, lines[0])
    # Refused before anything was written: the files that were there are untouched, nothing new appeared.
    after = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*") if p.is_file()}
    assert after == before


def test_there_are_at_least_25_cases():
    assert len(CASES) >= 25 and len({c[0] for c in CASES}) == len(CASES)


def test_debug_shows_the_traceback(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "afile").write_text("x")
    assert main(["run", "e2.2-baseline-surface", "--out", "afile", "--debug"]) == 2
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err and err.strip().splitlines()[-1].startswith("qpclbf: --out")
    assert main(["--debug", "run", "no-such-scenario"]) == 2
    assert "Traceback" in capsys.readouterr().err


def test_help_names_force_and_exits_0(capsys):
    for command in ("run", "tune", "reproduce"):
        assert main([command, "--help"]) == 0
        text = " ".join(capsys.readouterr().out.split())
        assert "--force" in text and "overwrite" in text


@pytest.mark.slow
def test_a_grid_that_does_not_fit_is_refused_before_allocating(tmp_path, monkeypatch, capsys):
    # 10^5 x 10^5 cells (the 80 GB grid of issue 18; it used to fail inside meshgrid) and 4 * 10^4 squared:
    # refused with one line before anything is allocated (10^10 would even abort XLA's compiler).
    monkeypatch.chdir(tmp_path)
    for num, expected in ((100000, "2^31 - 1"), (40000, "GiB")):
        text = BASELINE.replace("t_final = 50.0", "t_final = 0.2").replace("num = 11", f"num = {num}")
        assert text.count(f"num = {num}") == 2
        (tmp_path / "huge.toml").write_text(text)
        assert main(["run", "huge.toml", "--quiet", "--out", f"res{num}"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"{num}x{num} = {num * num} points" in err[0] and expected in err[0], err
        assert json.loads((tmp_path / f"res{num}" / "manifest.json").read_text())["results"]["e2.2-baseline-surface"][
            "status"] == "failed"
