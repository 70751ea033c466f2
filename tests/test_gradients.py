"""Gradients of closed-loop costs through `simulate` and the QP, against central finite differences."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from qpclbf_jax.plants import InvertedPendulum
from qpclbf_jax.sim import simulate

from .helpers import make_qp_clbf

PLANT = InvertedPendulum().perturbed(0.3, -0.2)


def _with_gains(controller, gains):
    gamma, robust_gain, barrier_gain = gains
    controller = eqx.tree_at(lambda c: c.clf.gamma, controller, gamma)
    controller = eqx.tree_at(lambda c: c.robust_gain, controller, robust_gain)
    return eqx.tree_at(lambda c: c.barrier_gain, controller, barrier_gain)


@jax.jit
def cost(gains):
    # |ẏ_d| reaches 1.2 > v_max = 1, so the ZCBF rows bind and β matters; a moderate robust term.
    controller = _with_gains(make_qp_clbf(amplitude=1.2, u_max=4.0), gains)
    m = simulate(PLANT, controller, jnp.array([0.0, 0.9]), t_final=3.0, dt=1e-3).metrics
    return m.rmse[0] + 0.1 * m.rms_u[0] + m.barrier_violation_integral


def test_cost_gradient_matches_central_differences():
    gains = jnp.array([0.3, 0.3, 5.0])
    grad = np.asarray(jax.grad(cost)(gains))
    fd = []
    for i in range(3):
        eps = 1e-6 * max(1.0, float(gains[i]))
        e = jnp.zeros(3).at[i].set(eps)
        fd.append((float(cost(gains + e)) - float(cost(gains - e))) / (2 * eps))
    fd = np.asarray(fd)
    assert np.all(np.abs(grad) > 1e-6), grad  # every gain influences the cost
    np.testing.assert_allclose(grad, fd, rtol=1e-4)
