"""A normal (non-editable) install works: the wheel builds, ships every scenario once, and runs from outside the clone."""

import collections
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_wheel_builds_ships_the_scenarios_once_and_runs_outside_the_clone(tmp_path):
    dist = tmp_path / "dist"
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", str(ROOT), "--no-deps", "--quiet", "-w", str(dist)],
                           capture_output=True, text=True, timeout=600)
    assert built.returncode == 0, built.stderr[-3000:]
    (wheel,) = dist.glob("qpclbf_jax-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    duplicates = [n for n, count in collections.Counter(names).items() if count > 1]
    assert not duplicates, duplicates
    shipped = sorted(p.name for p in (ROOT / "qpclbf_jax" / "experiments" / "scenarios").glob("*.toml"))
    assert sorted(Path(n).name for n in names if n.startswith("qpclbf_jax/experiments/scenarios/")) == shipped
    assert not [n for n in names if n.startswith(("tests/", "benchmarks/", "notebooks/"))]

    # Installed into its own folder, run from a folder outside the clone, with nothing of the clone on the path.
    site = tmp_path / "site"
    install = [sys.executable, "-m", "pip", "install", "--no-deps", "--quiet", "--target", str(site), str(wheel)]
    installed = subprocess.run(install, capture_output=True, text=True, timeout=600)
    assert installed.returncode == 0, installed.stderr[-3000:]
    env = {**os.environ, "PYTHONPATH": str(site)}
    where = subprocess.run([sys.executable, "-c", "import qpclbf_jax; print(qpclbf_jax.__file__)"], cwd=tmp_path, env=env,
                           capture_output=True, text=True, timeout=120)
    assert where.returncode == 0 and where.stdout.strip().startswith(str(site)), where.stdout + where.stderr
    listed = subprocess.run([sys.executable, "-m", "qpclbf_jax.cli", "list"], cwd=tmp_path, env=env, capture_output=True,
                            text=True, timeout=120)
    assert listed.returncode == 0, listed.stderr
    assert sorted(line.split()[0] for line in listed.stdout.splitlines()) == sorted(Path(n).stem for n in shipped)
    checked = subprocess.run([sys.executable, "-m", "qpclbf_jax.cli", "check", "e2.2-baseline-surface"], cwd=tmp_path,
                             env=env, capture_output=True, text=True, timeout=120)
    assert checked.returncode == 0 and "OK" in checked.stdout, checked.stderr
