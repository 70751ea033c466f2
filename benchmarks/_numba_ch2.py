"""Numba anchors for the Chapter 2 surfaces: what a user could compile instead of using the library.

`@njit` per-member loops of the same algorithms as `qpclbf_jax.testing.numpy_baseline_loop` (W1, the baseline
QP-CLF) and `numpy_arclf_loop` (W2, QP-ARCLF with one-sample-difference targets and the history stack), written as
scalar code the way a Numba user would, plus `prange` drivers over the cells. Benchmark-only (numba is in the
`benchmarks` extra); `benchmarks/bench_anchors.py` times them beside the library in one pinned process and checks
that they agree with it.
"""

import math

import numpy as np
from numba import njit, prange


@njit(cache=False, fastmath=False)
def baseline_cell(theta0, theta1, b, t_final, dt, gamma, robust_gain, p00, p01, p11, alpha3, slack_weight, u_max, b0,
                  nom0, nom1, amplitude, omega):
    """One W1 cell: RMSEx and RMSu of the baseline QP-CLF (closed-form QP, RK4, zero-order hold), from x = 0."""
    n = int(round(t_final / dt))
    x0 = 0.0
    x1 = 0.0
    sum_e2 = 0.0
    sum_u2 = 0.0
    for k in range(n):
        t = k * dt
        s = math.sin(omega * t)
        c = math.cos(omega * t)
        yd, yd1, yd2 = amplitude * s, amplitude * omega * c, -amplitude * omega * omega * s
        e0, e1 = yd - x0, yd1 - x1
        V = p00 * e0 * e0 + 2.0 * p01 * e0 * e1 + p11 * e1 * e1
        LFV = 2.0 * (p00 * e0 + p01 * e1) * e1
        LGV = 2.0 * (p01 * e0 + p11 * e1)
        psi0 = LFV + alpha3 / gamma * V + robust_gain * abs(LGV)
        v = 0.0
        if psi0 > 0.0 and abs(LGV) >= 1e-12:
            v = -slack_weight * LGV * psi0 / (1.0 + slack_weight * LGV * LGV)
        u_s = yd2 - (nom0 * math.sin(x0) + nom1 * x1 * abs(x1))
        v = min(max(v, u_s - abs(b0) * u_max), u_s + abs(b0) * u_max)
        u = (u_s - v) / b0
        sum_e2 += e0 * e0
        sum_u2 += u * u
        a0, a1 = x0, x1
        k10, k11 = a1, theta0 * math.sin(a0) + theta1 * a1 * abs(a1) + b * u
        a0, a1 = x0 + 0.5 * dt * k10, x1 + 0.5 * dt * k11
        k20, k21 = a1, theta0 * math.sin(a0) + theta1 * a1 * abs(a1) + b * u
        a0, a1 = x0 + 0.5 * dt * k20, x1 + 0.5 * dt * k21
        k30, k31 = a1, theta0 * math.sin(a0) + theta1 * a1 * abs(a1) + b * u
        a0, a1 = x0 + dt * k30, x1 + dt * k31
        k40, k41 = a1, theta0 * math.sin(a0) + theta1 * a1 * abs(a1) + b * u
        x0 += dt / 6.0 * (k10 + 2.0 * k20 + 2.0 * k30 + k40)
        x1 += dt / 6.0 * (k11 + 2.0 * k21 + 2.0 * k31 + k41)
    return math.sqrt(sum_e2 / n), math.sqrt(sum_u2 / n)


def _baseline_driver(parallel):
    loop = prange if parallel else range

    @njit(parallel=parallel)
    def surface(theta_factor, b_factor, t_final, dt, gamma, robust_gain, p00, p01, p11, alpha3, slack_weight, u_max, b0,
                nom0, nom1, amplitude, omega):
        cells = theta_factor.shape[0]
        out = np.empty((2, cells))
        for i in loop(cells):
            r, ru = baseline_cell(theta_factor[i] * nom0, theta_factor[i] * nom1, b_factor[i] * b0, t_final, dt, gamma,
                                  robust_gain, p00, p01, p11, alpha3, slack_weight, u_max, b0, nom0, nom1, amplitude, omega)
            out[0, i] = r
            out[1, i] = ru
        return out

    return surface


baseline_surface_serial = _baseline_driver(False)
baseline_surface_parallel = _baseline_driver(True)


@njit
def _lambda_min(a, b, c):
    return 0.5 * (a + c) - math.sqrt(0.25 * (a - c) * (a - c) + b * b)


@njit
def _sigma_min(z0, z1, mask, capacity):
    h00 = h01 = h11 = 0.0
    for j in range(capacity):
        if mask[j]:
            h00 += z0[j] * z0[j]
            h01 += z0[j] * z1[j]
            h11 += z1[j] * z1[j]
    return math.sqrt(max(_lambda_min(h00, h01, h11), 0.0))


@njit
def arclf_cell(theta0, theta1, b, t_final, dt, gamma, robust_gain, p00, p01, p11, alpha3, slack_weight, u_max, b0,
               eta_a, eta_b, th_init0, th_init1, capacity, threshold, amplitude, omega, pairing):
    """One W2 cell: QP-ARCLF (spec §4.5) with the history stack, as `numpy_arclf_loop`, in scalar code.

    `pairing` (as `QPARCLF.pairing`): the regressor stored with a one-sample-difference target is
    0 `"backward"` Φ(x_{k-1}), 1 `"midpoint"` Φ((x_{k-1} + x_k)/2), 2 `"interval"` (Φ(x_{k-1}) + Φ(x_k))/2.
    """
    n = int(round(t_final / dt))
    z0 = np.zeros(capacity)
    z1 = np.zeros(capacity)
    fh = np.zeros(capacity)
    mask = np.zeros(capacity, np.bool_)
    last0 = last1 = 0.0
    has_last = False
    pending = False
    pphi0 = pphi1 = px0 = px1 = pu = 0.0
    x0 = x1 = 0.0
    th0, th1 = th_init0, th_init1
    sum_e2 = sum_u2 = 0.0
    for k in range(n):
        t = k * dt
        if pending:
            target = (x1 - px1) / dt - b0 * pu
            if pairing == 1:
                m0, m1 = 0.5 * (px0 + x0), 0.5 * (px1 + x1)
                c0, c1 = math.sin(m0), m1 * abs(m1)
            elif pairing == 2:
                c0, c1 = 0.5 * (pphi0 + math.sin(x0)), 0.5 * (pphi1 + x1 * abs(x1))
            else:
                c0, c1 = pphi0, pphi1
            norm = math.sqrt(c0 * c0 + c1 * c1)
            novel = norm > 1e-9 and ((not has_last) or ((c0 - last0) ** 2 + (c1 - last1) ** 2) / norm >= threshold)
            if novel:
                full = True
                free = -1
                for j in range(capacity):
                    if not mask[j]:
                        full = False
                        if free < 0:
                            free = j
                if not full:
                    z0[free], z1[free], fh[free], mask[free] = c0, c1, target, True
                    last0, last1, has_last = c0, c1, True
                else:
                    old = _sigma_min(z0, z1, mask, capacity)
                    best, best_j = -1.0, 0
                    for j in range(capacity):
                        s0, s1 = z0[j], z1[j]
                        z0[j], z1[j] = c0, c1
                        trial = _sigma_min(z0, z1, mask, capacity)
                        z0[j], z1[j] = s0, s1
                        if trial > best:
                            best, best_j = trial, j
                    if best > old:
                        z0[best_j], z1[best_j], fh[best_j] = c0, c1, target
                        last0, last1 = c0, c1
        s = math.sin(omega * t)
        c = math.cos(omega * t)
        yd, yd1, yd2 = amplitude * s, amplitude * omega * c, -amplitude * omega * omega * s
        e0, e1 = yd - x0, yd1 - x1
        phi0, phi1 = math.sin(x0), x1 * abs(x1)
        V = p00 * e0 * e0 + 2.0 * p01 * e0 * e1 + p11 * e1 * e1
        LFV = 2.0 * (p00 * e0 + p01 * e1) * e1
        LGV = 2.0 * (p01 * e0 + p11 * e1)
        psi0 = LFV + alpha3 / gamma * V + robust_gain * abs(LGV)
        v = 0.0
        if psi0 > 0.0 and abs(LGV) >= 1e-12:
            v = -slack_weight * LGV * psi0 / (1.0 + slack_weight * LGV * LGV)
        u_s = yd2 - (th0 * phi0 + th1 * phi1)
        v = min(max(v, u_s - abs(b0) * u_max), u_s + abs(b0) * u_max)
        u = (u_s - v) / b0
        sum_e2 += e0 * e0
        sum_u2 += u * u
        pending, pphi0, pphi1, px0, px1, pu = True, phi0, phi1, x0, x1, u
        # Normal equations of the held stack.
        H00 = H01 = H11 = r0 = r1 = 0.0
        for j in range(capacity):
            if mask[j]:
                H00 += z0[j] * z0[j]
                H01 += z0[j] * z1[j]
                H11 += z1[j] * z1[j]
                r0 += z0[j] * fh[j]
                r1 += z1[j] * fh[j]
        # RK4 over (x, θ̂) with u and the stack held.
        ys = np.array([x0, x1, th0, th1])
        ks = np.empty((4, 4))
        for stage in range(4):
            if stage == 0:
                ts, a = t, ys
            elif stage < 3:
                ts, a = t + 0.5 * dt, ys + 0.5 * dt * ks[stage - 1]
            else:
                ts, a = t + dt, ys + dt * ks[2]
            sr, cr = math.sin(omega * ts), math.cos(omega * ts)
            g0, g1 = math.sin(a[0]), a[1] * abs(a[1])
            xi_pg = (amplitude * sr - a[0]) * p01 + (amplitude * omega * cr - a[1]) * p11
            ks[stage, 0] = a[1]
            ks[stage, 1] = theta0 * g0 + theta1 * g1 + b * u
            ks[stage, 2] = -eta_a * g0 * xi_pg - eta_b * (H00 * a[2] + H01 * a[3] - r0)
            ks[stage, 3] = -eta_a * g1 * xi_pg - eta_b * (H01 * a[2] + H11 * a[3] - r1)
        ys = ys + dt / 6.0 * (ks[0] + 2.0 * ks[1] + 2.0 * ks[2] + ks[3])
        x0, x1, th0, th1 = ys[0], ys[1], ys[2], ys[3]
    return math.sqrt(sum_e2 / n), math.sqrt(sum_u2 / n)


def _arclf_driver(parallel):
    loop = prange if parallel else range

    @njit(parallel=parallel)
    def surface(theta_factor, b_factor, t_final, dt, gamma, robust_gain, p00, p01, p11, alpha3, slack_weight, u_max, b0,
                eta_a, eta_b, th_init0, th_init1, capacity, threshold, amplitude, omega, pairing):
        cells = theta_factor.shape[0]
        out = np.empty((2, cells))
        for i in loop(cells):
            r, ru = arclf_cell(theta_factor[i], -theta_factor[i], b_factor[i], t_final, dt, gamma, robust_gain, p00, p01,
                               p11, alpha3, slack_weight, u_max, b0, eta_a, eta_b, th_init0, th_init1, capacity, threshold,
                               amplitude, omega, pairing)
            out[0, i] = r
            out[1, i] = ru
        return out

    return surface


arclf_surface_serial = _arclf_driver(False)
arclf_surface_parallel = _arclf_driver(True)


def clf_constants(gamma, q=(1.0, 1.0)):
    """(p00, p01, p11, α3) of the RES-CLF with P_γ = D P D (spec Ch.2 §3), as the hand loops use them."""
    from qpclbf_jax.testing import care_double_integrator

    care = care_double_integrator(*q)
    alpha3 = min(q) / float(np.linalg.eigvalsh(care).max())
    return care[0, 0] / gamma**2, care[0, 1] / gamma, care[1, 1], alpha3


PAIRING_CODES = {"backward": 0, "midpoint": 1, "interval": 2}
