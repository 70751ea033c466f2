r"""The E2.2 baseline QP-CLF surface (W1) written out by hand as straight-line JAX (no library code).

The minimal closed loop a user could write instead of calling the library: the pendulum (2.86), the
RES-CLF (2.27)–(2.33) with $P_\gamma = D P D$ expanded into scalars, the closed-form QP (2.40) clipped
to the control-bound interval, and one RK4 step per control period with the control held, inside one
`lax.scan` over time whose carry is one `(cells,)` array per state component. It is the same
algorithm as `numpy_baseline_loop` (without a barrier or a push).

Uses: a reference for the library's surface (tests), and the hand-written anchor of the W1 benchmark
(`benchmarks/bench_anchors.py`): how far the library's generic loop is from the leanest JAX.
"""

import jax
import jax.numpy as jnp
import numpy as np

from ._numpy_ch2 import care_double_integrator


def straight_line_clf_surface(
    theta_factor, b_factor, *, t_final, dt=1e-3, gamma=2.0, robust_gain=1.2, q=(1.0, 1.0), slack_weight=100.0,
    u_max=3.0, b0=1.0, theta_nom=(1.0, -1.0), amplitude=0.5, omega=1.0,
):
    r"""RMSEx and RMSu per cell of the baseline QP-CLF on perturbed pendulums, from $x = 0$.

    Args:
        theta_factor: $1 + \Delta\theta$ per cell, shape (cells,): the plant's $\theta = $ factor $\cdot\,\theta_{nom}$.
        b_factor: $1 + \Delta b$ per cell (the plant's $b = b_0\cdot$ factor), shape (cells,).
        t_final: Horizon.
        dt: Control period (one RK4 step per period).
        gamma: $\gamma$ of the RES-CLF.
        robust_gain: $K_r$ of the robust term.
        q: Diagonal of $Q$ of the CARE behind the RES-CLF.
        slack_weight: $l$ of (2.40).
        u_max: Torque bound.
        b0: Nominal control coefficient.
        theta_nom: Nominal $\theta$ (the controller's model).
        amplitude: Reference amplitude ($y_d = a \sin\omega t$).
        omega: Reference frequency.

    Returns:
        `(rmse, rms_u)`, each of shape (cells,).
    """
    care = care_double_integrator(*q)
    alpha3 = min(q) / float(np.linalg.eigvalsh(care).max())
    p00, p01, p11 = care[0, 0] / gamma**2, care[0, 1] / gamma, care[1, 1]  # P_γ = D P D, D = diag(1/γ, 1)
    th0, th1 = theta_factor * theta_nom[0], theta_factor * theta_nom[1]
    b = b_factor * b0
    steps = int(round(t_final / dt))
    zero = jnp.zeros_like(theta_factor)

    def step(carry, k):
        x0, x1, sum_e2, sum_u2 = carry
        t = k * dt
        s, c = jnp.sin(omega * t), jnp.cos(omega * t)
        yd, yd1, yd2 = amplitude * s, amplitude * omega * c, -amplitude * omega**2 * s
        e0, e1 = yd - x0, yd1 - x1
        V = p00 * e0 * e0 + 2.0 * p01 * e0 * e1 + p11 * e1 * e1
        LFV = 2.0 * (p00 * e0 + p01 * e1) * e1
        LGV = 2.0 * (p01 * e0 + p11 * e1)
        psi0 = LFV + alpha3 / gamma * V + robust_gain * jnp.abs(LGV)
        v_free = jnp.where((psi0 > 0) & (jnp.abs(LGV) >= 1e-12), -slack_weight * LGV * psi0 / (1.0 + slack_weight * LGV**2), 0.0)
        u_s = yd2 - (theta_nom[0] * jnp.sin(x0) + theta_nom[1] * x1 * jnp.abs(x1))
        v = jnp.minimum(jnp.maximum(v_free, u_s - abs(b0) * u_max), u_s + abs(b0) * u_max)
        u = (u_s - v) / b0

        def rhs(a0, a1):
            return a1, th0 * jnp.sin(a0) + th1 * a1 * jnp.abs(a1) + b * u

        k1 = rhs(x0, x1)
        k2 = rhs(x0 + dt / 2 * k1[0], x1 + dt / 2 * k1[1])
        k3 = rhs(x0 + dt / 2 * k2[0], x1 + dt / 2 * k2[1])
        k4 = rhs(x0 + dt * k3[0], x1 + dt * k3[1])
        x0 = x0 + dt / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        x1 = x1 + dt / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        return (x0, x1, sum_e2 + e0 * e0, sum_u2 + u * u), None

    (_, _, sum_e2, sum_u2), _ = jax.lax.scan(step, (zero, zero, zero, zero), jnp.arange(steps))
    return jnp.sqrt(sum_e2 / steps), jnp.sqrt(sum_u2 / steps)
