"""Importing the library must not start JAX's backend.

An array built at import (a class-level default such as `solver = ActiveSetQP(...)`) starts the
backend then. After that, settings the user makes next are silently too late or rejected: the CPU
device count (`jax.config.update("jax_num_cpu_devices", n)`, `XLA_FLAGS`), which the sharded sweeps
need, and float64 (`jax_enable_x64`), under which such defaults would have been float32.
"""

import os
import subprocess
import sys

_SCRIPT = """
import jax
import qpclbf_jax, qpclbf_jax.cli, qpclbf_jax.experiments, qpclbf_jax.tuning, qpclbf_jax.testing
jax.config.update("jax_num_cpu_devices", 3)  # raises once the backend has started
jax.config.update("jax_enable_x64", True)
from qpclbf_jax.controllers import QPCLBFFL
print(len(jax.devices("cpu")), QPCLBFFL.__dataclass_fields__["solver"].default_factory().relax_weight.dtype)
"""


def test_import_leaves_backend_unstarted():
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    out = subprocess.run([sys.executable, "-c", _SCRIPT], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.split() == ["3", "float64"]
