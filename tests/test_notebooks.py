"""Every notebook runs headless at reduced size (QPCLBF_QUICK=1), importing only the public API.

The code cells are executed in a fresh interpreter, in order, without a Jupyter kernel (no
extra dependencies); a notebook that cannot run this way fails here.
"""

import json
import os
import pathlib
import re
import subprocess
import sys

import pytest

NOTEBOOKS = sorted((pathlib.Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))


def _code(nb_path):
    nb = json.loads(nb_path.read_text())
    cells = ["".join(c["source"]) for c in nb["cells"] if c["cell_type"] == "code"]
    return "\n\n".join(cells), nb


@pytest.mark.parametrize("nb_path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_has_no_outputs_and_uses_public_api(nb_path):
    code, nb = _code(nb_path)
    assert all(not c.get("outputs") for c in nb["cells"] if c["cell_type"] == "code")
    private = re.findall(r"from qpclbf_jax[.\w]*\._\w+|qpclbf_jax\.\w*\._", code)
    assert not private, private


@pytest.mark.slow
@pytest.mark.parametrize("nb_path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_runs_quick(nb_path, tmp_path):
    code, _ = _code(nb_path)
    env = {**os.environ, "QPCLBF_QUICK": "1", "QPCLBF_OUT": str(tmp_path), "MPLBACKEND": "Agg"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=1200)
    assert out.returncode == 0, out.stderr[-3000:]
