"""The hand-written W1 loop (`testing.straight_line_clf_surface`) against the library's QP-CLF surface and NumPy."""

import jax
import jax.numpy as jnp
import numpy as np

from qpclbf_jax import simulate
from qpclbf_jax.certificates import rapid_exponential_clf
from qpclbf_jax.controllers import QPCLF
from qpclbf_jax.plants import InvertedPendulum
from qpclbf_jax.sim import SinusoidReference
from qpclbf_jax.testing import numpy_baseline_loop, straight_line_clf_surface

T_FINAL, DT = 2.0, 1e-3


def _library_surface(dth, db, robust_gain):
    ctrl = QPCLF(reference=SinusoidReference(0.5, 1.0), model=InvertedPendulum(), clf=rapid_exponential_clf(jnp.eye(2), 2.0),
                 robust_gain=robust_gain, slack_weight=100.0, u_max=3.0)
    steps = int(round(T_FINAL / DT))

    def cell(a, b):
        m = simulate(InvertedPendulum().perturbed(a, b), ctrl, jnp.zeros(2), t_final=T_FINAL, dt=DT, save_every=steps).metrics
        return m.rmse[0], m.rms_u[0]

    return jax.jit(jax.vmap(cell))(dth, db)


def test_straight_line_clf_equals_library_and_numpy():
    jax.config.update("jax_enable_x64", True)
    # Corners with saturation (Δθ = 0.5, Δb = -0.5) and the nominal cell.
    dth = jnp.array([-0.5, 0.0, 0.5, 0.5, -0.3])
    db = jnp.array([0.5, 0.0, -0.5, 0.5, -0.2])
    for kr in (0.0, 1.2):
        ours = straight_line_clf_surface(1.0 + dth, 1.0 + db, t_final=T_FINAL, dt=DT, robust_gain=kr)
        lib = _library_surface(dth, db, kr)
        np.testing.assert_allclose(ours[0], lib[0], rtol=1e-11, atol=1e-13)
        np.testing.assert_allclose(ours[1], lib[1], rtol=1e-11, atol=1e-13)
    ref = numpy_baseline_loop((1.5, -1.5), 0.5, robust_gain=1.2, t_final=T_FINAL, dt=DT)
    ours = straight_line_clf_surface(jnp.array([1.5]), jnp.array([0.5]), t_final=T_FINAL, dt=DT, robust_gain=1.2)
    np.testing.assert_allclose([float(ours[0][0]), float(ours[1][0])], [ref["rmse"], ref["rms_u"]], rtol=1e-11)
