"""Controllers: each one pure, with gains as traced leaves (vmappable, differentiable)."""

from ._base import AbstractController as AbstractController, Diagnostics as Diagnostics
from ._baselines_ch2 import QPCLBF as QPCLBF, QPCLF as QPCLF
from ._qp_arclf import QPARCLF as QPARCLF, cl_lyapunov as cl_lyapunov
from ._qp_arclbf import QPARCLBF as QPARCLBF
