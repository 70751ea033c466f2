"""Result folders (atomic writes, manifest, --force, SIGINT) and progress reporting (terminal bar, lines, quiet)."""

import io
import json
import os
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qpclbf_jax._progress import Progress
from qpclbf_jax.cli import main
from qpclbf_jax.experiments import _results
from qpclbf_jax.experiments._results import ResultExistsError, atomic_write_text, read_manifest, result_run
from qpclbf_jax.sweep import _chunks, grid_sweep, monte_carlo

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# --- atomic writes and the manifest ---------------------------------------------------------------

def test_atomic_write_keeps_the_old_file_when_the_rename_fails(tmp_path, monkeypatch):
    path = atomic_write_text(tmp_path / "a.json", "old")
    assert path.read_text() == "old" and oct(path.stat().st_mode & 0o777) != oct(0o600)

    def broken(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(_results.os, "replace", broken)
    with pytest.raises(OSError, match="disk full"):
        atomic_write_text(tmp_path / "a.json", "new")
    assert (tmp_path / "a.json").read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["a.json"]  # no temporary left behind


def test_complete_run_moves_files_and_records_the_manifest(tmp_path):
    info = {"kind": "run", **_results.scenario_hashes({"name": "demo", "dt": 1e-3})}
    with result_run(tmp_path, "demo", files=["demo.json"], command="qpclbf run demo", info=info) as staging:
        (staging / "demo.json").write_text("{}")
        (staging / "demo.png").write_bytes(b"png")
        assert not (tmp_path / "demo.json").exists()  # nothing in place until the run has finished
        assert read_manifest(tmp_path)["results"]["demo"]["status"] == "running"
    entry = read_manifest(tmp_path)["results"]["demo"]
    assert entry["status"] == "complete" and entry["files"] == ["demo.json", "demo.png"]
    assert entry["command"] == "qpclbf run demo" and entry["package_version"] and len(entry["scenario_sha256"]) == 64
    assert entry["started"] <= entry["finished"]
    assert sorted(p.name for p in tmp_path.iterdir()) == [".manifest.lock", "demo.json", "demo.png", "manifest.json"]


def test_existing_result_is_refused_without_force_and_kept_by_a_failed_or_interrupted_rerun(tmp_path):
    with result_run(tmp_path, "demo") as staging:
        (staging / "demo.json").write_text("first")
    with pytest.raises(ResultExistsError, match="already holds.*--force"), result_run(tmp_path, "demo"):
        pass
    for error, status in ((RuntimeError("boom"), "failed"), (KeyboardInterrupt(), "interrupted")):
        with pytest.raises(type(error)), result_run(tmp_path, "demo", force=True) as staging:
            (staging / "demo.json").write_text("half")
            raise error
        entry = read_manifest(tmp_path)["results"]["demo"]
        assert entry["status"] == status and entry["previous"]["status"] == "complete"
        assert (tmp_path / "demo.json").read_text() == "first"  # the earlier complete result is untouched
        assert not list(tmp_path.glob(".demo.partial-*"))
    assert "boom" not in read_manifest(tmp_path)["results"]["demo"].get("error", "")  # the latest attempt's record
    with result_run(tmp_path, "demo", force=True) as staging:
        (staging / "demo.json").write_text("second")
    assert (tmp_path / "demo.json").read_text() == "second"
    assert read_manifest(tmp_path)["results"]["demo"]["status"] == "complete"


def test_a_result_file_without_manifest_also_counts(tmp_path):
    (tmp_path / "demo.json").write_text("{}")
    with pytest.raises(ResultExistsError, match="demo.json"), result_run(tmp_path, "demo", files=["demo.json"]):
        pass


def test_sigint_during_a_run_marks_it_interrupted_exits_130_and_a_rerun_refuses(tmp_path, capsys):
    env = {**os.environ, "PYTHONPATH": ROOT + os.pathsep + os.environ.get("PYTHONPATH", "")}
    out = tmp_path / "res"
    cmd = [sys.executable, "-m", "qpclbf_jax.cli", "run", "e2.2-baseline-surface", "--quick", "--out", str(out)]
    proc = subprocess.Popen(cmd, env=env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stderr.readline()  # the first progress line: imports are done and the run has started
        assert "variant 1/2" in line, line + proc.stderr.read()
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err
    assert "interrupted" in err.strip().splitlines()[-1] and "Traceback" not in err
    entry = json.loads((out / "manifest.json").read_text())["results"]["e2.2-baseline-surface"]
    assert entry["status"] == "interrupted" and entry["finished"] is not None
    assert entry["command"].startswith("qpclbf run e2.2-baseline-surface")
    assert not (out / "e2.2-baseline-surface.json").exists() and not list(out.glob(".*.partial-*"))
    assert main(cmd[3:]) == 2  # the same command again, in this process (no second start-up)
    again = capsys.readouterr().err
    assert "already holds" in again and "interrupted" in again and "--force" in again


# --- progress ---------------------------------------------------------------------------------------

def test_progress_modes():
    lines = io.StringIO()
    update = Progress(stream=lines, tty=False).chunks("sweep")
    for done in range(4):
        update(done, 3)
    text = lines.getvalue().splitlines()
    assert len(text) == 4 and "0/3 chunks" in text[0] and "3/3 chunks" in text[-1] and "ETA" in text[1]
    assert "\r" not in lines.getvalue()

    bar = io.StringIO()
    tty = Progress(stream=bar, tty=True)
    update = tty.chunks("sweep")
    update(0, 2)
    update(1, 2)
    tty("a message in between")
    update(2, 2)
    drawn = bar.getvalue()
    assert drawn.count("\r") >= 3 and drawn.endswith("\n") and drawn.count("\n") == 2  # the message, the finished bar
    assert "2/2 chunks" in drawn

    quiet = io.StringIO()
    update = Progress(enabled=False, stream=quiet).chunks("sweep")
    update(0, 2)
    update(2, 2)
    Progress(enabled=False, stream=quiet)("nothing")
    assert quiet.getvalue() == ""


def test_grid_sweep_batches_report_progress_and_agree_with_one_call():
    calls = []
    fn = lambda a, b: {"s": jnp.sin(a) * b, "v": jnp.stack([a, b])}
    axes = {"a": jnp.linspace(0.0, 1.0, 7), "b": jnp.linspace(-1.0, 1.0, 5)}
    whole = grid_sweep(fn, axes)
    batched = grid_sweep(fn, axes, batch_size=8, progress=lambda done, total: calls.append((done, total)))
    assert calls == [(0, 5), (1, 5), (2, 5), (3, 5), (4, 5), (5, 5)]  # 35 points: 5 batches, the last one padded
    for name in whole.outputs:
        np.testing.assert_array_equal(batched.outputs[name], whole.outputs[name])
    assert batched.outputs["v"].shape == (7, 5, 2)
    with pytest.raises(ValueError, match="batch_size"):
        grid_sweep(fn, axes, batch_size=0)


def test_monte_carlo_chunks_report_progress():
    calls = []
    member = lambda key: {"x": jax.random.normal(key, ())}
    whole = monte_carlo(member, jax.random.PRNGKey(0), 10)
    chunked = monte_carlo(member, jax.random.PRNGKey(0), 10, chunk_size=4, progress=lambda d, t: calls.append((d, t)))
    assert calls == [(0, 3), (1, 3), (2, 3), (3, 3)]
    np.testing.assert_array_equal(chunked.outputs["x"], whole.outputs["x"])


# --- memory check -----------------------------------------------------------------------------------

def test_a_sweep_that_does_not_fit_names_the_batch_size(monkeypatch):
    # Each point holds two 20,000-element temporaries: 10^4 points in one call need ~1.5 GB; allow 64 MB.
    from qpclbf_jax.sweep import _grid

    monkeypatch.setattr(_chunks, "available_memory_bytes", lambda device=None: 64 * 2**20)

    def fn(a, b):
        x = a * jnp.arange(20000.0)
        return jnp.dot(jnp.sin(x), jnp.cos(x)) * b

    axes = {"a": jnp.linspace(0.0, 1.0, 100), "b": jnp.linspace(0.0, 1.0, 100)}
    with pytest.raises(_chunks.InsufficientMemoryError, match=r"set `batch_size` \(`qpclbf run --batch`\) to \d+") as info:
        grid_sweep(fn, axes)
    suggested = int(str(info.value).split(" to ")[-1].split()[0])

    class Passed(Exception):
        pass

    def stop(*args, **kwargs):
        raise Passed

    monkeypatch.setattr(_grid, "run_in_chunks", stop)
    with pytest.raises(Passed):  # the suggestion passes the check (the run itself is not needed here)
        grid_sweep(fn, axes, batch_size=suggested)
    with pytest.raises(_chunks.InsufficientMemoryError):
        grid_sweep(fn, axes, batch_size=4 * suggested)
    monkeypatch.setattr(_chunks, "available_memory_bytes", lambda device=None: 2**10)
    with pytest.raises(ValueError, match="outputs alone"):
        grid_sweep(fn, axes, batch_size=8)
    monkeypatch.setattr(_chunks, "available_memory_bytes", lambda device=None: 64 * 2**20)
    with pytest.raises(ValueError, match="monte_carlo: 10000 members.*`chunk_size`"):
        monte_carlo(lambda key: jnp.dot(jax.random.normal(key, (20000,)), jnp.arange(20000.0)), jax.random.PRNGKey(0), 10**4)


@pytest.mark.slow
def test_quiet_prints_nothing_and_progress_prints_a_line_per_batch(tmp_path):
    env = {**os.environ, "PYTHONPATH": ROOT + os.pathsep + os.environ.get("PYTHONPATH", "")}
    base = [sys.executable, "-m", "qpclbf_jax.cli", "run", "e2.2-baseline-surface", "--quick", "--batch", "4"]
    quiet = subprocess.run(base + ["--quiet", "--out", str(tmp_path / "q")], env=env, capture_output=True, text=True, timeout=600)
    assert quiet.returncode == 0 and quiet.stderr == "", quiet.stderr
    loud = subprocess.run(base + ["--out", str(tmp_path / "l")], env=env, capture_output=True, text=True, timeout=600)
    assert loud.returncode == 0, loud.stderr
    bars = [line for line in loud.stderr.splitlines() if "chunks" in line]
    # 9 cells in batches of 4: 3 batches, plus the 0/3 line once compiled, per variant.
    assert len(bars) == 2 * 4 and all("\r" not in line for line in bars)
    assert "RuntimeWarning" not in loud.stderr
    q = json.loads((tmp_path / "q" / "e2.2-baseline-surface.json").read_text())["results"]
    loud_json = json.loads((tmp_path / "l" / "e2.2-baseline-surface.json").read_text())["results"]
    assert q == loud_json


def test_correlation_claim_is_not_tested_where_undefined_without_warnings():
    # The E2.2 claim (v) used np.corrcoef, which warns (and gives NaN) on a constant |Δθ|+|Δb|; pytest turns warnings into errors.
    from qpclbf_jax.experiments._claims import _correlation

    assert _correlation(np.ones(9), np.arange(9.0)) is None
    assert _correlation(np.arange(9.0), np.full(9, 2.0)) is None
    assert _correlation([1.0, 2.0], [2.0, 1.0]) is None
    expected = np.corrcoef([1, 2, 3], [2, 4, 7])[0, 1]
    np.testing.assert_allclose(_correlation([1.0, 2.0, 3.0, np.nan], [2.0, 4.0, 7.0, 1.0]), expected)


def test_sweeps_under_an_outer_transformation_stay_in_graph():
    # Under jit/grad there is no host loop (and no AOT compile of a closure over tracers): one in-graph map.
    fn = lambda s: grid_sweep(lambda a, b: a * b * s, {"a": jnp.arange(3.0), "b": jnp.arange(2.0)}, batch_size=2).outputs
    np.testing.assert_array_equal(jax.jit(fn)(2.0), 2.0 * np.outer(np.arange(3.0), np.arange(2.0)))
    assert float(jax.grad(lambda s: fn(s).sum())(1.0)) == 3.0
    mc = lambda s: monte_carlo(lambda k: s * jax.random.normal(k), jax.random.PRNGKey(0), 5, chunk_size=2).outputs.sum()
    np.testing.assert_allclose(jax.grad(mc)(1.0), mc(1.0), rtol=1e-12)


def test_a_ctrl_c_inside_a_gc_callback_prints_no_traceback_and_is_latched(monkeypatch):
    # CI: SIGINT landed in JAX's gc callback; the raised KeyboardInterrupt was printed ("Exception ignored in ...",
    # a traceback) and dropped. There the handler must only latch; the next checkpoint raises.
    import gc

    from qpclbf_jax._interrupt import raise_if_interrupted, sigint_latched

    unraisable = []
    monkeypatch.setattr(sys, "unraisablehook", unraisable.append)
    sent = []

    def callback(phase, info):  # a signal sent here is handled before the callback returns
        if not sent:
            sent.append(True)
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(1000):  # bytecode: the eval loop runs the pending handler here
                pass

    with sigint_latched():
        gc.callbacks.append(callback)
        try:
            gc.collect()
        finally:
            gc.callbacks.remove(callback)
        assert sent and not unraisable, [u.exc_value for u in unraisable]
        with pytest.raises(KeyboardInterrupt):
            raise_if_interrupted()


def test_a_swallowed_ctrl_c_still_stops_the_run_at_the_next_checkpoint(tmp_path):
    # XLA compiling a large program can receive the KeyboardInterrupt of a SIGINT and clear it; the run then went on
    # and was committed as complete. The latch re-raises at the next progress message and before the commit.
    from qpclbf_jax._interrupt import sigint_latched
    from qpclbf_jax._progress import Progress

    progress = Progress(enabled=False)
    with sigint_latched():
        with pytest.raises(KeyboardInterrupt), result_run(tmp_path, "demo", files=["demo.json"]) as staging:
            try:  # what a C extension that swallows the interrupt does
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.1)
            except KeyboardInterrupt:
                pass
            (staging / "demo.json").write_text("{}")  # the run goes on ...
            progress("next variant")  # ... to its next checkpoint
    assert read_manifest(tmp_path)["results"]["demo"]["status"] == "interrupted"
    assert not (tmp_path / "demo.json").exists()
    with sigint_latched():  # the latch starts clear: an earlier interrupt does not stop the next run
        progress("a new run")
