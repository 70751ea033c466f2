"""The outer layer shared by every Chapter 2 controller: RES-RCLF row, ZCBF rows, QP (2.40)/(2.63)."""

import jax.numpy as jnp

from ..certificates import virtual_input_bounds
from ..qp import solve_scalar_slack_qp
from ._base import Diagnostics


def tracking_error_state(reference, t, x):
    r"""$\xi = [y_d - x_1,\ \dot y_d - x_2]$ (2.9) and $\ddot y_d$."""
    y_d, y_d_dot, y_d_ddot = reference.derivatives(t)
    xi = jnp.stack([y_d[0] - x[0], y_d_dot[0] - x[1]])
    return xi, y_d_ddot[0]


def velocity_zcbf_interval(x, y_d_ddot, eps_hat, v_min, v_max, alpha_lower, alpha_upper):
    r"""The ZCBF rows (2.59) on $v_{opt}$ for $v_{min} \le x_2 \le v_{max}$ (spec §5.2).

    With $h_1 = x_2 - v_{min}$ and $h_2 = v_{max} - x_2$ the rows read
    $\ddot y_d - \hat\varepsilon_e - \alpha_{42}h_2 \le v_{opt} \le \ddot y_d - \hat\varepsilon_e + \alpha_{41}h_1$.

    Returns:
        `(lower, upper, h)` with `h = [h1, h2]`.
    """
    h1 = x[1] - v_min
    h2 = v_max - x[1]
    centre = y_d_ddot - eps_hat
    return centre - alpha_upper * h2, centre + alpha_lower * h1, jnp.stack([h1, h2])


def outer_layer(clf, robust_gain, slack_weight, u_max, b0, xi, y_d_ddot, v_ad, zcbf_interval=None):
    r"""Solve the Chapter 2 QP for $v_{opt}$ and return $u^*$ (2.6) with its diagnostics.

    The QP is (2.40) (or (2.63) when `zcbf_interval` is given): minimise $v^2 + l\rho^2$ subject to
    the RES-RCLF row $\Psi_0 + \Psi_1 v \le \rho$ (2.36)–(2.38), the control-bound rows
    $u_s - |b_0|u_{max} \le v \le u_s + |b_0|u_{max}$ with $u_s = \ddot y_d - v_{ad}$ (spec §4.1),
    and the ZCBF rows. Every hard row bounds the scalar $v$, so the exact closed form of the QP core
    applies. When the ZCBF and control-bound intervals do not intersect (Remark 10), the control
    bounds win (spec §8 #11): the end of the control-bound interval nearest the ZCBF interval is
    used and the status is `relaxed`.

    Returns:
        `(u_star, v_opt, rho, status, V)`.
    """
    V = clf.value(xi)
    psi0, psi1 = clf.rclf_row(xi, robust_gain)
    u_s = y_d_ddot - v_ad
    cb_lower, cb_upper = virtual_input_bounds(u_s, b0, u_max)
    if zcbf_interval is None:
        solution = solve_scalar_slack_qp(psi0, psi1, slack_weight, cb_lower, cb_upper)
    else:
        # Control bounds are the hard interval, the ZCBF rows the soft one (spec §8 #11).
        solution = solve_scalar_slack_qp(psi0, psi1, slack_weight, zcbf_interval[0], zcbf_interval[1],
                                         hard_lower=cb_lower, hard_upper=cb_upper)
    v_opt, rho = solution.z[0], solution.z[1]
    status = solution.status
    u_star = (u_s - v_opt) / b0
    return u_star, v_opt, rho, status, V


def make_diagnostics(xi, V, v_opt, rho, status, barrier, u_max):
    """Pack the per-sample diagnostics."""
    return Diagnostics(
        tracking_error=xi[:1],
        tracking_error_rate=xi[1:],
        lyapunov=V,
        v_opt=jnp.reshape(v_opt, (1,)),
        slack=rho,
        qp_status=jnp.asarray(_status_int(status), dtype=jnp.int32),
        barrier=barrier,
        input_limit=jnp.reshape(u_max, (1,)) + jnp.zeros((1,), dtype=xi.dtype),
    )


def _status_int(status):
    # eqx.Enumeration items carry their integer in `_value`; plain ints pass through.
    return getattr(status, "_value", status)


