r"""The E2.2 QP-ARCLF surface written out by hand as straight-line JAX (no library code).

Every per-cell quantity is a `(cells,)` array and everything per cell is scalar code: the
pendulum (2.86), the RES-CLF (2.27)–(2.33) with $P_\gamma = D P D$, the closed-form QP (2.40), the CL
law (2.41)–(2.42), RK4 over θ̂ and the plant with $u$ and the stack held, and the history stack
(Remark 5) with the novelty test and the σ_min-maximising replacement, each of its `capacity`
slots a separate array. That is the same algorithm as `numpy_arclf_loop` (one-sample-difference
targets stored with the interval-mean regressor $\tfrac12(\Phi(x_{k-1}) + \Phi(x_k))$, or with
$\Phi(x_{k-1})$ when `pairing="backward"`), so it agrees with the library's `QPARCLF` + `simulate` to round-off.

It has two uses:

- **a reference** for the library's surface cost *and its reverse-mode gradient*, through
  `simulate`, the QP core and the history stack, that shares no code with them (tests);
- **a speed probe**: the same algorithm in the form with the fewest kernels JAX offers, timed beside
  the library in the same process (`benchmarks/bench_arclf_surface.py`), which tells whether the
  library's generic structure (pytrees, `vmap`, the QP core, diffrax's solver interface) costs speed.
"""

import jax
import jax.numpy as jnp
import numpy as np

from ._numpy_ch2 import care_double_integrator


def _lambda_min_2x2(a, b, c):
    return 0.5 * (a + c) - jnp.sqrt(0.25 * (a - c) ** 2 + b * b)


def straight_line_arclf_surface_cost(
    gains, theta_factor, b_factor, *, t_final, dt=1e-3, checkpoint=False, q=(1.0, 1.0), slack_weight=100.0, u_max=3.0,
    b0=1.0, theta0=(1.0, -1.0), capacity=5, threshold=0.1, amplitude=0.5, omega=1.0, effort_weight=0.1,
    pairing="interval",
):
    r"""Mean over cells of RMSEx + `effort_weight`·RMSu of QP-ARCLF on perturbed pendulums.

    Args:
        gains: $(\gamma, K_r, \eta_a, \eta_b)$, shape (4,): differentiable.
        theta_factor: $1 + \Delta\theta$ per cell, shape (cells,): the plant's $\theta = $ factor $\cdot\,(1, -1)$.
        b_factor: $1 + \Delta b$ per cell (the plant's $b$), shape (cells,).
        t_final: Horizon (from $x = 0$).
        dt: Control period (one RK4 step per period).
        checkpoint: `jax.checkpoint` each step (reverse mode stores one carry per step).
        q: Diagonal of $Q$ of the CARE behind the RES-CLF.
        slack_weight: $l$ of (2.40).
        u_max: Torque bound.
        b0: Nominal control coefficient.
        theta0: $\hat\theta(0)$.
        capacity: History-stack slots.
        threshold: Novelty threshold of the stack.
        amplitude: Reference amplitude ($y_d = a \sin\omega t$).
        omega: Reference frequency.
        effort_weight: Weight of RMSu in the cost.
        pairing: `"interval"` (the trapezoid mean of Φ over the difference interval) or `"backward"` (Φ at its start).

    The defaults are the E2.2 settings of `benchmarks/bench_arclf_surface.py`.
    """
    gamma, robust_gain, eta_a, eta_b = gains[0], gains[1], gains[2], gains[3]
    care = care_double_integrator(*q)
    alpha3 = min(q) / float(np.linalg.eigvalsh(care).max())
    p00, p01, p11 = care[0, 0] / gamma**2, care[0, 1] / gamma, care[1, 1]  # P_γ = D P D, D = diag(1/γ, 1)
    theta_true0, theta_true1 = theta_factor * 1.0, theta_factor * -1.0
    if pairing not in ("interval", "backward"):
        raise ValueError(f"pairing must be 'interval' or 'backward', got {pairing!r}")
    steps = int(round(t_final / dt))
    zero = jnp.zeros_like(theta_factor)
    false = zero > 1.0
    stop = jax.lax.stop_gradient

    def reference(t):
        return amplitude * jnp.sin(omega * t), amplitude * omega * jnp.cos(omega * t), -amplitude * omega**2 * jnp.sin(omega * t)

    def step(s, k):
        t = k * dt
        x0, x1 = s["x"]
        phi0, phi1 = jnp.sin(x0), x1 * jnp.abs(x1)
        # Commit the previous sample (its acceleration is now known), as the library's difference mode.
        target = (x1 - s["pending_velocity"]) / dt - b0 * s["pending_u"]
        c0, c1 = s["pending_phi"]
        if pairing == "interval":  # the difference is the interval mean of ẋ2: pair it with the mean of Φ
            c0, c1 = 0.5 * (c0 + phi0), 0.5 * (c1 + phi1)
        d0, d1 = stop(c0), stop(c1)  # recording decisions carry no gradient; the stored values do
        norm = jnp.sqrt(d0 * d0 + d1 * d1)
        novelty = ((d0 - stop(s["last"][0])) ** 2 + (d1 - stop(s["last"][1])) ** 2) / jnp.maximum(norm, 1e-9)
        candidate_ok = s["pending_valid"] & (norm > 1e-9) & (~s["has_last"] | (novelty >= threshold))
        mask, z0, z1, f = s["mask"], s["z0"], s["z1"], s["f"]
        y0, y1 = [stop(a) for a in z0], [stop(a) for a in z1]
        full = mask[0]
        for j in range(1, capacity):
            full = full & mask[j]
        h00 = sum(jnp.where(mask[j], y0[j] * y0[j], 0.0) for j in range(capacity))
        h01 = sum(jnp.where(mask[j], y0[j] * y1[j], 0.0) for j in range(capacity))
        h11 = sum(jnp.where(mask[j], y1[j] * y1[j], 0.0) for j in range(capacity))
        current = jnp.sqrt(jnp.maximum(_lambda_min_2x2(h00, h01, h11), 0.0))
        best, best_slot = jnp.full_like(zero, -1.0), jnp.zeros(zero.shape, jnp.int32)
        for j in range(capacity):  # σ_min with the candidate in slot j (Chowdhary's rule)
            trial = jnp.sqrt(jnp.maximum(_lambda_min_2x2(h00 - y0[j] ** 2 + d0 * d0, h01 - y0[j] * y1[j] + d0 * d1,
                                                         h11 - y1[j] ** 2 + d1 * d1), 0.0))
            better = trial > best
            best, best_slot = jnp.where(better, trial, best), jnp.where(better, j, best_slot)
        first_free = jnp.full(zero.shape, capacity, jnp.int32)
        for j in reversed(range(capacity)):
            first_free = jnp.where(~mask[j], j, first_free)
        slot = jnp.where(full, best_slot, first_free)
        accepted = candidate_ok & (~full | (best > current))
        write = [accepted & (slot == j) for j in range(capacity)]
        z0 = [jnp.where(write[j], c0, z0[j]) for j in range(capacity)]
        z1 = [jnp.where(write[j], c1, z1[j]) for j in range(capacity)]
        f = [jnp.where(write[j], target, f[j]) for j in range(capacity)]
        mask = [mask[j] | write[j] for j in range(capacity)]
        last = (jnp.where(accepted, c0, s["last"][0]), jnp.where(accepted, c1, s["last"][1]))
        # Normal equations of the held stack: Σ Φ_iᵀΦ_i and Σ Φ_i f_i.
        H00 = sum(jnp.where(mask[j], z0[j] * z0[j], 0.0) for j in range(capacity))
        H01 = sum(jnp.where(mask[j], z0[j] * z1[j], 0.0) for j in range(capacity))
        H11 = sum(jnp.where(mask[j], z1[j] * z1[j], 0.0) for j in range(capacity))
        r0 = sum(jnp.where(mask[j], z0[j] * f[j], 0.0) for j in range(capacity))
        r1 = sum(jnp.where(mask[j], z1[j] * f[j], 0.0) for j in range(capacity))
        # Outer layer: RES-RCLF QP (2.40) in closed form, then (2.6).
        yd, yd1, yd2 = reference(t)
        e0, e1 = yd - x0, yd1 - x1
        th0, th1 = s["theta"]
        v_ad = th0 * phi0 + th1 * phi1
        V = p00 * e0 * e0 + 2.0 * p01 * e0 * e1 + p11 * e1 * e1
        LFV = 2.0 * (p00 * e0 + p01 * e1) * e1
        LGV = 2.0 * (p01 * e0 + p11 * e1)
        psi0 = LFV + alpha3 / gamma * V + robust_gain * jnp.abs(LGV)
        v_free = jnp.where((psi0 > 0) & (jnp.abs(LGV) >= 1e-12), -slack_weight * LGV * psi0 / (1.0 + slack_weight * LGV**2), 0.0)
        u_s = yd2 - v_ad
        v = jnp.minimum(jnp.maximum(v_free, u_s - abs(b0) * u_max), u_s + abs(b0) * u_max)
        u = (u_s - v) / b0

        def rhs(tt, a0, a1, q0, q1):
            ref0, ref1, _ = reference(tt)
            g0, g1 = jnp.sin(a0), a1 * jnp.abs(a1)
            xi_PG = (ref0 - a0) * p01 + (ref1 - a1) * p11
            return (a1, theta_true0 * g0 + theta_true1 * g1 + b_factor * u,
                    -eta_a * g0 * xi_PG - eta_b * (H00 * q0 + H01 * q1 - r0),
                    -eta_a * g1 * xi_PG - eta_b * (H01 * q0 + H11 * q1 - r1))

        y = (x0, x1, th0, th1)
        k1 = rhs(t, *y)
        k2 = rhs(t + dt / 2, *[a + dt / 2 * b for a, b in zip(y, k1, strict=True)])
        k3 = rhs(t + dt / 2, *[a + dt / 2 * b for a, b in zip(y, k2, strict=True)])
        k4 = rhs(t + dt, *[a + dt * b for a, b in zip(y, k3, strict=True)])
        y = [a + dt / 6 * (p + 2 * q_ + 2 * r + w) for a, p, q_, r, w in zip(y, k1, k2, k3, k4, strict=True)]
        new = {"x": (y[0], y[1]), "theta": (y[2], y[3]), "z0": z0, "z1": z1, "f": f, "mask": mask, "last": last,
               "has_last": s["has_last"] | accepted, "pending_phi": (phi0, phi1), "pending_velocity": x1, "pending_u": u,
               "pending_valid": ~false, "sum_e2": s["sum_e2"] + e0 * e0, "sum_u2": s["sum_u2"] + u * u}
        return new, None

    state = {"x": (zero, zero), "theta": (zero + theta0[0], zero + theta0[1]), "z0": [zero] * capacity, "z1": [zero] * capacity,
             "f": [zero] * capacity, "mask": [false] * capacity, "last": (zero, zero), "has_last": false,
             "pending_phi": (zero, zero), "pending_velocity": zero, "pending_u": zero, "pending_valid": false,
             "sum_e2": zero, "sum_u2": zero}
    if checkpoint:
        step = jax.checkpoint(step, prevent_cse=False)
    state, _ = jax.lax.scan(step, state, jnp.arange(steps))
    return jnp.mean(jnp.sqrt(state["sum_e2"] / steps) + effort_weight * jnp.sqrt(state["sum_u2"] / steps))

