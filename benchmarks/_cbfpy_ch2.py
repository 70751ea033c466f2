"""cbfpy anchor for the baseline QP-CLF surface with K_r = 0 (W1 without the robust term): the peer library's row.

The controller a cbfpy user writes for the E2.2 pendulum: a `CLFCBFConfig` whose CLF is the rapid-exponential
CLF (2.27)-(2.33) of the tracking error, solved by cbfpy's own `CLFCBF.controller` (qpax interior point, hard QP:
`relax_qp=False`), in the closed loop cbfpy users write (RK4 with the control held, `lax.scan`, `vmap` over cells).

How the library's QP (2.40), min v^2 + l delta^2 s.t. Psi0 + LgV v <= delta, |u| <= u_max, v = u_s - b0 u, is
written in cbfpy's terms (as cbfpy's adaptive-cruise-control CLF-CBF demo shapes its objective with `H` and `F`):

- state z = (theta, theta_dot, t): the reference is a function of time, and cbfpy takes L_f V by a JVP along f,
  so time is a state with t_dot = 1 and that JVP picks up dV/dt of the moving reference;
- objective 1/2 u^T H u + F^T u with H = b0^2, F = -b0 u_s: 1/2 (b0 u - u_s)^2 = 1/2 v^2 up to a constant;
- cbfpy's CLF slack penalty 1/2 p delta^2 with p = l, so the ratio of the two terms is the library's;
- gamma(V) = (c3 / gamma) V, the RES-CLF's decay rate; u_min, u_max = -/+ u_max, the library's torque bound.

cbfpy refuses a config without a barrier ("No barrier functions provided"), so it gets one that never binds on
this surface: a relative-degree-1 speed bound h = 10^4 - theta_dot^2 (|theta_dot| <= 100 rad/s, where the
surface's speeds stay below 3.2 over 30 s), with cbfpy's default alpha(h) = h. It adds one constraint row to cbfpy's QP
(4 rows, 2 variables) and nothing to the answer.
"""

import jax
import jax.numpy as jnp
from cbfpy import CLFCBF, CLFCBFConfig

from _numba_ch2 import clf_constants


class PendulumTrackingCLF(CLFCBFConfig):
    """The E2.2 tracking RES-CLF on the nominal pendulum, as a cbfpy CLF-CBF config (see the module docstring)."""

    def __init__(self, gamma, slack_weight, u_max, b0, theta_nom, amplitude, omega, solver_tol):
        # Set before super().__init__: cbfpy evaluates V_1, h_1, H, F there to check shapes.
        self.p00, self.p01, self.p11, alpha3 = clf_constants(gamma)
        self.decay = alpha3 / gamma
        self.b0, self.theta_nom, self.amplitude, self.omega = b0, theta_nom, amplitude, omega
        super().__init__(n=3, m=1, u_min=-u_max, u_max=u_max, relax_qp=False, clf_relaxation_penalty=slack_weight,
                         solver_tol=solver_tol)

    def drift(self, z):
        return self.theta_nom[0] * jnp.sin(z[0]) + self.theta_nom[1] * z[1] * jnp.abs(z[1])

    def f(self, z):
        return jnp.array([z[1], self.drift(z), 1.0])

    def g(self, z):
        return jnp.array([0.0, self.b0, 0.0]).reshape(-1, 1)

    def V_1(self, z, z_des):
        a, w, t = self.amplitude, self.omega, z[2]
        e0, e1 = a * jnp.sin(w * t) - z[0], a * w * jnp.cos(w * t) - z[1]
        return jnp.array([self.p00 * e0 * e0 + 2.0 * self.p01 * e0 * e1 + self.p11 * e1 * e1])

    def gamma(self, v):
        return self.decay * v

    def H(self, z):
        return jnp.eye(1) * self.b0**2

    def F(self, z):
        u_s = -self.amplitude * self.omega**2 * jnp.sin(self.omega * z[2]) - self.drift(z)
        return jnp.array([-self.b0 * u_s])

    def h_1(self, z):
        return jnp.array([1e4 - z[1] ** 2])


def cbfpy_clf_surface(t_final, dt, gamma, slack_weight, u_max, b0=1.0, theta_nom=(1.0, -1.0), amplitude=0.5, omega=1.0,
                      solver_tol=1e-8):
    """`(theta_factor, b_factor) -> (rmse, rms_u)` per cell, as `qpclbf_jax.testing.straight_line_clf_surface` with K_r = 0.

    The controller is cbfpy's; the plant (theta = factor * theta_nom, b = factor * b0), the RK4 step with the control
    held, and the metrics (RMS of the angle error and of u over the samples) are the hand loop's.
    """
    controller = CLFCBF.from_config(PendulumTrackingCLF(gamma, slack_weight, u_max, b0, theta_nom, amplitude, omega, solver_tol))
    steps = int(round(t_final / dt))

    def cell(theta_factor, b_factor):
        th0, th1, b = theta_factor * theta_nom[0], theta_factor * theta_nom[1], b_factor * b0

        def rhs(x, u):
            return jnp.array([x[1], th0 * jnp.sin(x[0]) + th1 * x[1] * jnp.abs(x[1]) + b * u])

        def step(carry, k):
            x, sum_e2, sum_u2 = carry
            t = k * dt
            z = jnp.array([x[0], x[1], t])
            u = controller.controller(z, z)[0]  # z_des is unused: the reference is inside V_1 (a function of t)
            e0 = amplitude * jnp.sin(omega * t) - x[0]
            k1 = rhs(x, u)
            k2 = rhs(x + dt / 2 * k1, u)
            k3 = rhs(x + dt / 2 * k2, u)
            k4 = rhs(x + dt * k3, u)
            return (x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4), sum_e2 + e0 * e0, sum_u2 + u * u), None

        zero = jnp.zeros((), jnp.result_type(float))
        (_, sum_e2, sum_u2), _ = jax.lax.scan(step, (jnp.zeros(2), zero, zero), jnp.arange(steps))
        return jnp.sqrt(sum_e2 / steps), jnp.sqrt(sum_u2 / steps)

    return jax.jit(jax.vmap(cell))
