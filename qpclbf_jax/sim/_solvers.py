"""The classical fourth-order Runge–Kutta method as a diffrax solver.

diffrax ships no classical RK4, and its explicit Runge–Kutta family runs the stages in an inner
(checkpointed) while loop, built for adaptive stepping of large states. The closed loop takes
one fixed step per control period (spec §8 #9) tens of thousands of times inside a `lax.scan`,
so the stages are written out here, straight-line, behind diffrax's public solver interface
(`init`/`step`/`func`): `RK4()` also works with `diffrax.diffeqsolve`, and any diffrax solver
works with `simulate`.
"""

from collections.abc import Callable
from typing import ClassVar

import diffrax
import jax


def _axpy(y, a, k):
    return jax.tree_util.tree_map(lambda yi, ki: yi + a * ki, y, k)


class RK4(diffrax.AbstractSolver):
    """Classical 4th-order Runge–Kutta (Kutta 1901): 4 stages, fixed step, no error estimate.

    Stages are evaluated in straight-line code (no inner loop), so a `lax.scan` over steps
    fuses well and reverse-mode differentiation needs no checkpointing inside a step.
    Dense output is linear between the step ends.
    """

    term_structure: ClassVar = diffrax.AbstractTerm
    interpolation_cls: ClassVar[Callable[..., diffrax.LocalLinearInterpolation]] = diffrax.LocalLinearInterpolation

    def order(self, terms):
        """Fourth order."""
        del terms
        return 4

    def init(self, terms, t0, t1, y0, args):
        """No solver state."""
        return None

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        """One RK4 step from `t0` to `t1`."""
        del solver_state, made_jump
        control = terms.contr(t0, t1)
        half = (t1 - t0) / 2
        tm = t0 + half
        k1 = terms.vf_prod(t0, y0, args, control)
        k2 = terms.vf_prod(tm, _axpy(y0, 0.5, k1), args, control)
        k3 = terms.vf_prod(tm, _axpy(y0, 0.5, k2), args, control)
        k4 = terms.vf_prod(t1, _axpy(y0, 1.0, k3), args, control)
        y1 = jax.tree_util.tree_map(lambda y, a, b, c, d: y + (a + 2 * b + 2 * c + d) / 6, y0, k1, k2, k3, k4)
        return y1, None, dict(y0=y0, y1=y1), None, diffrax.RESULTS.successful

    def func(self, terms, t0, y0, args):
        """The vector field."""
        return terms.vf(t0, y0, args)
