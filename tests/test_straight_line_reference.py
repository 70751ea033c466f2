"""The library's E2.2 surface cost and its reverse-mode gradient against a hand-written JAX formulation.

`qpclbf_jax.testing.straight_line_arclf_surface_cost` writes the same QP-ARCLF closed loop out as scalar
code per cell, sharing no code with `QPARCLF`, `simulate`, the QP core or `HistoryStack`. Agreement to
round-off in the cost *and* the gradient wrt (γ, K_r, η_a, η_b) checks the library's autodiff through all
of them exactly, beyond what finite differences resolve.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qpclbf_jax.certificates import rapid_exponential_clf
from qpclbf_jax.controllers import QPARCLF
from qpclbf_jax.plants import InvertedPendulum
from qpclbf_jax.sim import SinusoidReference, simulate
from qpclbf_jax.testing import numpy_arclf_loop, straight_line_arclf_surface_cost

T_FINAL = 3.0  # long enough for the 5-slot stack to fill (1.5-2.6 s) and replace points (from 2.4 s; checked below)
GRID = np.array([-0.5, 0.0, 0.5])
DTH, DB = (a.reshape(-1) for a in np.meshgrid(GRID, GRID, indexing="ij"))
GAINS = jnp.array([2.0, 1.2, 1.0, 1.0])
BASE = QPARCLF(reference=SinusoidReference(0.5, 1.0), model=InvertedPendulum(), clf=rapid_exponential_clf(jnp.eye(2), 2.0),
               robust_gain=1.2, slack_weight=100.0, u_max=3.0, eta_a=1.0, eta_b=1.0, theta0=jnp.array([1.0, -1.0]))


def _controller(gains):
    return eqx.tree_at(lambda c: (c.clf.gamma, c.robust_gain, c.eta_a, c.eta_b), BASE, tuple(gains))


def _run(gains, dth, db):
    return simulate(InvertedPendulum().perturbed(dth, db), _controller(gains), jnp.zeros(2), t_final=T_FINAL, dt=1e-3,
                    checkpoint="step")


@jax.jit
def library_cost(gains):
    def cell(dth, db):
        m = _run(gains, dth, db).metrics
        return m.rmse[0] + 0.1 * m.rms_u[0]

    return jnp.mean(jax.vmap(cell)(jnp.asarray(DTH), jnp.asarray(DB)))


@jax.jit
def reference_cost(gains):
    return straight_line_arclf_surface_cost(gains, jnp.asarray(1.0 + DTH), jnp.asarray(1.0 + DB), t_final=T_FINAL,
                                            checkpoint=True)


def test_stack_fills_and_replaces_within_the_horizon():
    traj = jax.jit(_run)(GAINS, 0.5, -0.5)
    assert bool(jnp.all(traj.discrete_states.stack.mask[-1]))
    # A replacement happened after the stack was full: some slot changed after all slots were first filled.
    regressors = np.asarray(traj.discrete_states.stack.regressors)
    full_from = int(np.argmax(np.all(np.asarray(traj.discrete_states.stack.mask), axis=1)))
    assert np.any(regressors[-1] != regressors[full_from])


def test_cost_matches_the_straight_line_reference():
    lib, ref = float(library_cost(GAINS)), float(reference_cost(GAINS))
    assert abs(lib - ref) <= 1e-12 * abs(ref), (lib, ref)
    # ...and the reference agrees with the NumPy per-step loop on one cell (it is the same algorithm).
    one = straight_line_arclf_surface_cost(GAINS, jnp.asarray([1.5]), jnp.asarray([0.5]), t_final=T_FINAL)
    loop = numpy_arclf_loop((1.5, -1.5), 0.5, theta0=(1.0, -1.0), t_final=T_FINAL)
    assert abs(float(one) - (loop["rmse"] + 0.1 * loop["rms_u"])) <= 1e-12


# 57 s (two reverse-mode compiles of 3 s checkpointed surfaces): slow. The fast suite keeps the cost's agreement with
# this reference (above) and the gradient of the same surface cost against central differences (test_ch2_adaptive).
@pytest.mark.slow
def test_reverse_mode_gradient_matches_the_straight_line_reference():
    lib = np.asarray(jax.jit(jax.grad(library_cost))(GAINS))
    ref = np.asarray(jax.jit(jax.grad(reference_cost))(GAINS))
    assert np.all(np.isfinite(lib)) and np.all(np.abs(ref) > 0)
    np.testing.assert_allclose(lib, ref, rtol=1e-9, atol=1e-14)
