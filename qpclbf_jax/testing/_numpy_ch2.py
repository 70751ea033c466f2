"""An independent NumPy implementation of the Chapter 2 baselines, one time step at a time.

It shares no code with the JAX library: it is the reference that tests compare `simulate`
against and the per-step loop that the sweep benchmark times. It follows spec Ch.2 §3, §4.1,
§5.6 and §6 literally, with Python control flow.
"""

import math

import numpy as np


def care_double_integrator(q1: float, q2: float) -> np.ndarray:
    """Closed-form CARE solution for F = [[0,1],[0,0]], G = [0,1]ᵀ, Q = diag(q1, q2) (spec §3)."""
    p12 = math.sqrt(q1)
    p22 = math.sqrt(q2 + 2.0 * p12)
    return np.array([[p12 * p22, p12], [p12, p22]])


def pendulum_rhs(x, u, d, theta, b):
    """(2.86)."""
    return np.array([x[1], theta[0] * math.sin(x[0]) + theta[1] * x[1] * abs(x[1]) + b * u + d])


def numpy_baseline_loop(
    theta_true, b_true, *, theta_nom=(1.0, -1.0), b0=1.0, gamma=2.0, q=(1.0, 1.0), robust_gain=0.0,
    slack_weight=100.0, u_max=3.0, amplitude=0.5, omega=1.0, x0=(0.0, 0.0), t_final=1.0, dt=1e-3,
    barrier_gain=None, v_min=-1.0, v_max=1.0, push=None,
):
    """Simulate QP-CLF (or QP-CLBF when `barrier_gain` is given) with RK4 and zero-order hold.

    Args:
        theta_true: The plant's θ (2,).
        b_true: The plant's control coefficient.
        theta_nom: The controller's nominal θ.
        b0: The controller's nominal control coefficient.
        gamma: γ of the RES-CLF.
        q: Diagonal of the CARE weight Q.
        robust_gain: K_r of the robust term (0: plain QP-CLF).
        slack_weight: l of the CLF slack.
        u_max: Torque bound.
        amplitude: Reference amplitude (y_d = a sin ωt).
        omega: Reference frequency ω.
        x0: Initial state.
        t_final: Horizon.
        dt: Control period (one RK4 step per period).
        barrier_gain: β of the velocity ZCBF rows (None: no barrier).
        v_min: Lower velocity bound of the barrier.
        v_max: Upper velocity bound of the barrier.
        push: Optional `(magnitude, start, duration)` rectangular disturbance.

    Returns:
        dict with `xs` (N+1, 2), `us` (N,), `v_opt` (N,), `rmse`, `rms_u`, `peak_u`, `barrier_violation`.
    """
    P = care_double_integrator(*q)
    D = np.diag([1.0 / gamma, 1.0])
    P_gamma = D @ P @ D
    alpha3 = min(q) / np.linalg.eigvalsh(P).max()
    F = np.array([[0.0, 1.0], [0.0, 0.0]])
    G = np.array([0.0, 1.0])
    theta_true, theta_nom = np.asarray(theta_true, float), np.asarray(theta_nom, float)
    n = int(round(t_final / dt))
    x = np.array(x0, float)
    xs, us, vs = [x.copy()], [], []
    sum_e2 = sum_u2 = peak = violation = 0.0

    def disturbance(t):
        if push is None:
            return 0.0
        magnitude, start, duration = push
        return magnitude if start <= t < start + duration else 0.0

    for k in range(n):
        t = k * dt
        yd, yd1 = amplitude * math.sin(omega * t), amplitude * omega * math.cos(omega * t)
        yd2 = -amplitude * omega**2 * math.sin(omega * t)
        xi = np.array([yd - x[0], yd1 - x[1]])
        V = xi @ P_gamma @ xi
        LFV = xi @ (P_gamma @ F + F.T @ P_gamma) @ xi
        LGV = 2.0 * xi @ P_gamma @ G
        psi0 = LFV + alpha3 / gamma * V + robust_gain * abs(LGV)
        psi1 = LGV
        v_ad = theta_nom[0] * math.sin(x[0]) + theta_nom[1] * x[1] * abs(x[1])
        u_s = yd2 - v_ad
        lo, hi = u_s - abs(b0) * u_max, u_s + abs(b0) * u_max
        if barrier_gain is not None:
            h1, h2 = x[1] - v_min, v_max - x[1]
            zlo, zhi = yd2 - barrier_gain * h2, yd2 + barrier_gain * h1
            ilo, ihi = max(lo, zlo), min(hi, zhi)
            if ilo <= ihi:
                lo, hi = ilo, ihi
            else:  # control bounds win: the CB end nearest the ZCBF interval (spec §5.6)
                lo = hi = hi if zlo > hi else lo
            violation = max(violation, -h1, -h2, 0.0)
        if psi0 > 0 and abs(psi1) >= 1e-12:
            v_unc = -slack_weight * psi1 * psi0 / (1.0 + slack_weight * psi1**2)
        else:
            v_unc = 0.0
        v = min(max(v_unc, lo), hi)
        u = (u_s - v) / b0
        sum_e2 += xi[0] ** 2
        sum_u2 += u**2
        peak = max(peak, abs(u))
        # RK4 with u held, d evaluated at the stage times.
        k1 = pendulum_rhs(x, u, disturbance(t), theta_true, b_true)
        k2 = pendulum_rhs(x + 0.5 * dt * k1, u, disturbance(t + 0.5 * dt), theta_true, b_true)
        k3 = pendulum_rhs(x + 0.5 * dt * k2, u, disturbance(t + 0.5 * dt), theta_true, b_true)
        k4 = pendulum_rhs(x + dt * k3, u, disturbance(t + dt), theta_true, b_true)
        x = x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        xs.append(x.copy())
        us.append(u)
        vs.append(v)
    return {"xs": np.asarray(xs), "us": np.asarray(us), "v_opt": np.asarray(vs), "rmse": math.sqrt(sum_e2 / n),
            "rms_u": math.sqrt(sum_u2 / n), "peak_u": peak, "barrier_violation": violation}


def _sigma_min(Z, mask):
    H = sum((np.outer(z, z) for z, m in zip(Z, mask, strict=True) if m), np.zeros((Z.shape[1], Z.shape[1])))
    return math.sqrt(max(np.linalg.eigvalsh(H)[0], 0.0))


def numpy_arclf_loop(
    theta_true, b_true, *, theta0=(0.0, 0.0), b0=1.0, gamma=2.0, q=(1.0, 1.0), robust_gain=1.2, slack_weight=100.0,
    u_max=3.0, eta_a=1.0, eta_b=1.0, capacity=5, threshold=0.1, amplitude=0.5, omega=1.0, x0=(0.0, 0.0),
    t_final=1.0, dt=1e-3, pairing="interval",
):
    """QP-ARCLF (spec §4.5) with one-sample-difference targets, one step at a time in NumPy.

    `pairing="interval"` stores each target (x2_k − x2_{k−1})/dt − b0 u_{k−1} with the mean
    (Φ(x_{k−1}) + Φ(x_k))/2 of the regressor over the interval the difference averages ẋ2 over;
    `"backward"` stores it with Φ(x_{k−1}).

    The plant and θ̂ are integrated jointly by RK4 with u and the stack frozen over the interval.

    Returns:
        dict with `xs`, `thetas` (N+1, 2), `us`, `rmse`, `rms_u`, `count`.
    """
    P = care_double_integrator(*q)
    D = np.diag([1.0 / gamma, 1.0])
    P_gamma = D @ P @ D
    alpha3 = min(q) / np.linalg.eigvalsh(P).max()
    if pairing not in ("interval", "backward"):
        raise ValueError(f"pairing must be 'interval' or 'backward', got {pairing!r}")
    theta_true = np.asarray(theta_true, float)
    Z = np.zeros((capacity, 2))
    f_hat = np.zeros(capacity)
    mask = np.zeros(capacity, bool)
    last, has_last = np.zeros(2), False
    pending = None
    x, theta = np.array(x0, float), np.array(theta0, float)
    n = int(round(t_final / dt))
    xs, thetas, us = [x.copy()], [theta.copy()], []
    sum_e2 = sum_u2 = 0.0

    def phi_of(x):
        return np.array([math.sin(x[0]), x[1] * abs(x[1])])

    def reference(t):
        s, c = math.sin(omega * t), math.cos(omega * t)
        return amplitude * s, amplitude * omega * c, -amplitude * omega**2 * s

    def joint_rhs(t, x, theta, u):
        yd, yd1, _ = reference(t)
        xi = np.array([yd - x[0], yd1 - x[1]])
        phi = phi_of(x)
        residuals = np.where(mask, Z @ theta - f_hat, 0.0)
        dtheta = -eta_a * phi * (xi @ P_gamma @ np.array([0.0, 1.0])) - eta_b * Z.T @ residuals
        dx = np.array([x[1], theta_true[0] * math.sin(x[0]) + theta_true[1] * x[1] * abs(x[1]) + b_true * u])
        return dx, dtheta

    for k in range(n):
        t = k * dt
        if pending is not None:  # commit the previous sample (spec §4.5 step 2)
            phi_c, x2_prev, u_prev = pending
            target = (x[1] - x2_prev) / dt - b0 * u_prev
            if pairing == "interval":
                phi_c = 0.5 * (phi_c + phi_of(x))
            norm = np.linalg.norm(phi_c)
            novel = norm > 1e-9 and (not has_last or np.sum((phi_c - last) ** 2) / norm >= threshold)
            if novel:
                if not mask.all():
                    j = int(np.argmin(mask))
                    Z[j], f_hat[j], mask[j] = phi_c, target, True
                    last, has_last = phi_c.copy(), True
                else:
                    old = _sigma_min(Z, mask)
                    trials = []
                    for j in range(capacity):
                        Zj = Z.copy()
                        Zj[j] = phi_c
                        trials.append(_sigma_min(Zj, mask))
                    j = int(np.argmax(trials))
                    if trials[j] > old:
                        Z[j], f_hat[j] = phi_c, target
                        last = phi_c.copy()
        yd, yd1, yd2 = reference(t)
        xi = np.array([yd - x[0], yd1 - x[1]])
        phi = phi_of(x)
        v_ad = theta @ phi
        V = xi @ P_gamma @ xi
        LFV = xi @ (P_gamma @ np.array([[0.0, 1.0], [0.0, 0.0]]) + np.array([[0.0, 0.0], [1.0, 0.0]]) @ P_gamma) @ xi
        LGV = 2.0 * xi @ P_gamma @ np.array([0.0, 1.0])
        psi0 = LFV + alpha3 / gamma * V + robust_gain * abs(LGV)
        v_unc = -slack_weight * LGV * psi0 / (1.0 + slack_weight * LGV**2) if psi0 > 0 and abs(LGV) >= 1e-12 else 0.0
        u_s = yd2 - v_ad
        v = min(max(v_unc, u_s - abs(b0) * u_max), u_s + abs(b0) * u_max)
        u = (u_s - v) / b0
        sum_e2 += xi[0] ** 2
        sum_u2 += u**2
        pending = (phi, x[1], u)
        k1 = joint_rhs(t, x, theta, u)
        k2 = joint_rhs(t + dt / 2, x + dt / 2 * k1[0], theta + dt / 2 * k1[1], u)
        k3 = joint_rhs(t + dt / 2, x + dt / 2 * k2[0], theta + dt / 2 * k2[1], u)
        k4 = joint_rhs(t + dt, x + dt * k3[0], theta + dt * k3[1], u)
        x = x + dt / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        theta = theta + dt / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        xs.append(x.copy())
        thetas.append(theta.copy())
        us.append(u)
    return {"xs": np.asarray(xs), "thetas": np.asarray(thetas), "us": np.asarray(us), "rmse": math.sqrt(sum_e2 / n),
            "rms_u": math.sqrt(sum_u2 / n), "count": int(mask.sum())}
