r"""An acceleration ORACLE: the true plant's $\ddot q$ at the sample. Not an estimator, not for deployment.

Theorem 4 (Ch.3, the asymptotic case of Theorem 3) assumes *exact* accelerations, $\varepsilon_\Psi = 0$: with
$\hat{\ddot q} = \ddot q$ in $\hat\Psi$ and in the recorded points, $\mathcal C = 0$ in (3.52) and $(\zeta, \tilde\Upsilon) \to 0$.
No sensor gives $\ddot q$, so no deployable controller meets that hypothesis; this module exists only so that a run
can meet it and the theorem can be checked numerically (the `exact_acceleration_check` of the Ch.3 table runner).
It reads the TRUE plant's equations of motion, which a controller never has.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._misc import as_float


class ExactAccelerations(eqx.Module):
    r"""ORACLE (not for deployment): $\ddot q = M^{-1}(Su + d - C\dot q - \Phi)$ of the true plant at the sample.

    The acceleration at $t_k$ is the left limit, with the input $u_{k-1}$ held over the interval that ends at $t_k$
    (the input the QP-IRCLF already pairs with $\hat{\ddot q}$ in $\hat\Psi$, spec §9 #20), so a point
    $(\Psi(q_k, \dot q_k, \ddot q_k, u_{k-1}),\ \ddot q_{a,k} - B_0u_{k-1})$ is consistent with the true $\Upsilon$ to
    round-off. The disturbance $d$ is taken as 0 (the oracle does not know a push), so it is exact only in a run
    without disturbances, and only with noise-free measurements (it evaluates the plant at the measured state).

    `enabled` is a traced switch (1: the controller uses the oracle; 0: its Kalman filter, bit for bit), so that
    the exact-acceleration rerun reuses the compiled simulation of the run with the filter (one run, no compile).

    Attributes:
        plant: The TRUE plant (an `AbstractUnderactuatedPlant`), the simulated one.
        enabled: 1.0 (use the oracle) or 0.0 (use the controller's estimator).
    """

    plant: eqx.Module
    enabled: Float[Array, ""] = eqx.field(converter=as_float, default=1.0)

    def __check_init__(self):
        from ..plants._underactuated import AbstractUnderactuatedPlant

        if not isinstance(self.plant, AbstractUnderactuatedPlant):
            raise ValueError(f"ExactAccelerations.plant must be an AbstractUnderactuatedPlant, got {type(self.plant).__name__}.")
        try:
            if float(self.enabled) not in (0.0, 1.0):
                raise ValueError(f"ExactAccelerations.enabled must be 0 or 1, got {float(self.enabled)}.")
        except TypeError:  # traced
            pass

    def accelerations(self, q: Float[Array, " n"], qdot: Float[Array, " n"], u: Float[Array, " na"]) -> Float[Array, " n"]:
        r"""The true $\ddot q$ at $(q, \dot q)$ under the input $u$ (no disturbance)."""
        return self.plant.accelerations(q, qdot, u, jnp.zeros_like(q)).astype(q.dtype)

    def choose(self, q, qdot, u_prev, kalman_acceleration, kalman_point, kalman_point_u):
        r"""`(acceleration, point, point_u)`: the filter's where `enabled` is 0, else the oracle's at this sample.

        `kalman_point` is the smoothed fixed point `(n, 3)` $[q, \dot q, \ddot q]$ and `kalman_point_u` its input; the
        oracle's point is this sample's exact $[q_k, \dot q_k, \ddot q_k]$ with $u_{k-1}$ (recorded when the filter's
        point would be, `lag` samples after its fixed point). `lax.cond`: outside `vmap` only one branch runs.
        """

        def exact(_):
            qdd = self.accelerations(q, qdot, u_prev)
            return qdd, jnp.stack([q, qdot, qdd], axis=-1).astype(kalman_point.dtype), u_prev

        def kalman(_):
            return kalman_acceleration, kalman_point, kalman_point_u

        return jax.lax.cond(self.enabled > 0, exact, kalman, None)
