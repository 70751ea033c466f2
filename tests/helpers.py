import jax.numpy as jnp

from qpclbf_jax.certificates import rapid_exponential_clf
from qpclbf_jax.controllers import QPCLBF, QPCLF
from qpclbf_jax.plants import InvertedPendulum
from qpclbf_jax.sim import SinusoidReference


def make_qp_clf(gamma=2.0, robust_gain=1.2, slack_weight=100.0, u_max=3.0, amplitude=0.5):
    return QPCLF(
        reference=SinusoidReference(amplitude, 1.0),
        model=InvertedPendulum(),
        clf=rapid_exponential_clf(jnp.eye(2), gamma),
        robust_gain=robust_gain,
        slack_weight=slack_weight,
        u_max=u_max,
    )


def make_qp_clbf(gamma=1.0, robust_gain=1.2, slack_weight=20.0, u_max=2.0, barrier_gain=100.0, amplitude=0.5):
    return QPCLBF(
        reference=SinusoidReference(amplitude, 1.0),
        model=InvertedPendulum(),
        clf=rapid_exponential_clf(jnp.eye(2), gamma),
        robust_gain=robust_gain,
        slack_weight=slack_weight,
        u_max=u_max,
        barrier_gain=barrier_gain,
    )
