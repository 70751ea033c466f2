"""qpclbf_jax: differentiable, vmapped QP-based CLF/CBF adaptive control in JAX.

Importing the package changes no global JAX setting; enable float64 yourself with
`jax.config.update("jax_enable_x64", True)` (the experiments, benchmarks and notebooks do).
"""

import importlib.metadata

from . import certificates as certificates, controllers as controllers, plants as plants, qp as qp, sim as sim, sweep as sweep
from ._compile import compiler_options as compiler_options, filter_jit as filter_jit, jit as jit
from .qp import QPSolution as QPSolution, QPStatus as QPStatus
from .sim import Trajectory as Trajectory, simulate as simulate

try:
    __version__ = importlib.metadata.version("qpclbf_jax")
except importlib.metadata.PackageNotFoundError:  # running from a source tree
    __version__ = "0.0.0+local"
