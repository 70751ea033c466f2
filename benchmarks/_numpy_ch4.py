r"""A NumPy per-step loop of the proposed Chapter 4 controller (`BacksteppingTVRQP`) on the flexible joint, networks off.

It shares no code with the JAX library: the benchmark's reference for the proposed controller, and what
`tests/test_ch4_numpy_reference.py` compares `simulate` against. It follows `qpclbf_jax/controllers/_backstepping.py` as
the sweep configures it (`networks = false`, the scenario's defaults), one sample at a time with Python control flow.

**Virtual-input derivatives.** The JAX controller gets $\dot z^d_{s,k}$ by nested forward-mode JVPs along the nominal
field (spec §3.2). Here the same quantities are derived *symbolically*, once at import, for $n = 2$: with the total
derivative along $(\dot z, \dot t, \dot k_r) = (f_{nom}(z, 0), 1, \Lambda(z, t, k_r))$,

$$D = \partial_t + f_{nom}(z,0)\cdot\nabla_z + \Lambda\cdot\nabla_{k_r},\qquad z^d_2 = Dz^d_1 - k_1e_1 - k_{r1}\tanh(e_1/a_1),$$
$$z^d_3 = Dz^d_2 - f_{k1} - k_2e_2 - k_{r2}\tanh(e_2/a_2),\quad z^d_4 = Dz^d_3 - k_3e_3 - k_{r3}\tanh(e_3/a_3),\quad
A_0 = Dz^d_4,\quad \beta = \partial z^d_4/\partial z_4,$$

and `sympy.lambdify` turns them into plain NumPy functions. The projection of (4.46) switches on
$g(k_r) > 0 \wedge k_re\tanh(e/a) > 0$; as `jnp.where` does under a JVP, the switch is a constant of the differentiation:
it enters as a symbol $\varsigma_i\in\{0, 1\}$, $\mathrm{Proj} = y(1 - \varsigma_ig)$, whose value is decided at each sample.
Every $z^d_s$ depends only on $k_{r,1..s-1}$, so $\Lambda$ needs only the rates of $k_{r1..r3}$ (the JAX code zeroes the
others), and $e_i$ depends only on $\varsigma_{1..i-2}$: the switches are decided in order.

The rest is per sample as in `BacksteppingTVRQP.sample`: the Kalman filter (4.61) for $\hat D$, the QP (4.66) in
$(\rho_r, \rho_c, v_{opt})$ by enumerating its active sets (as the baseline's NumPy loop does, in a better-conditioned
form, see `enumerate_qp`), the gain step of (4.46). The plant is integrated by RK4 over each control period with the torque
held, and the disturbance is the §4.7 sinusoid times `scale`, without the noise term (JAX's PRNG has no NumPy
counterpart). Agreement with `simulate` (tests/test_ch4_numpy_reference.py): the errors $e_1..e_4$ to ~1e-13, the
trajectories to ~1e-6, a limit set by the conditioning of the QP at the first samples (the JAX QP core is the less
accurate of the two there).
"""

import itertools

import numpy as np
import sympy as sp

# --------------------------------------------------------------------------------------------- symbolic derivation (n = 2)
_z = sp.symbols("z1:5")
_t = sp.Symbol("t")
_kr = sp.symbols("kr1:4")  # k_r1..k_r3: the robust gains the virtual inputs depend on (k_r4 is only in the TVRCLF)
_switch = sp.symbols("s1:4")  # projection switches of k_r1..k_r3
_I, _J, _mgl, _K = sp.symbols("I_hat J_hat mgl_hat K_hat", positive=True)
_gains = sp.symbols("k1:4", positive=True)
_widths = sp.symbols("a1:4", positive=True)
_rates = sp.symbols("l1:4", positive=True)
_leak = sp.symbols("sigma1:4", nonnegative=True)
_bound, _tol = sp.symbols("kr_max nu", positive=True)
_amp, _omega, _phase, _offset = sp.symbols("ref_A ref_w ref_phi ref_c")
_PARAMS = (_I, _J, _mgl, _K, *_gains, *_widths, *_rates, *_leak, _bound, _tol, _amp, _omega, _phase, _offset)


def _derive():
    """`(e_1..e_4, A_0, beta)` as sympy expressions of `(z, t, k_r, switches, params)`."""
    z1, z2, z3, z4 = _z
    # Nominal accelerations with u = 0 (M = diag(I, J), C = 0, G = grad of MgL(1 - cos q1) + K(q1 - q2)^2 / 2).
    qdd1 = (-_mgl * sp.sin(z1) - _K * (z1 - z3)) / _I
    qdd2 = _K * (z1 - z3) / _J
    f_nom = (z2, qdd1, z4, qdd2)
    f_k1 = qdd1 - z3  # (4.3): the -z_{2i+1} term gives the next virtual control a unit coefficient
    zd1 = _offset + _amp * sp.sin(_omega * _t + _phase)
    errors, zds = [], [zd1]

    def rate(i, e):
        """(4.46) for k_r,i: l_i (Proj(k_ri, e tanh(e/a_i)) - sigma_i k_ri), the projection switch held."""
        y = e * sp.tanh(e / _widths[i])
        g = (_kr[i] ** 2 - _bound**2) / (_tol * _bound**2)
        return _rates[i] * (y * (1 - _switch[i] * g) - _leak[i] * _kr[i])

    def total_derivative(expr, num_rates):
        """D expr along (f_nom(z, 0), 1, Lambda) with the rates of k_r1..k_r,num_rates (the parameters `expr` depends on)."""
        out = sp.diff(expr, _t) + sum(sp.diff(expr, zj) * fj for zj, fj in zip(_z, f_nom))
        return out + sum(sp.diff(expr, _kr[i]) * rate(i, errors[i]) for i in range(num_rates))

    for s in range(1, 4):
        e = _z[s - 1] - zds[-1]
        errors.append(e)
        known = total_derivative(zds[-1], s - 1)
        fk = f_k1 if s == 2 else 0
        zds.append(known - fk - _gains[s - 1] * e - _kr[s - 1] * sp.tanh(e / _widths[s - 1]))
    errors.append(z4 - zds[-1])
    a0 = total_derivative(zds[-1], 3)
    beta = sp.diff(zds[-1], z4)
    return errors, a0, beta


def _lambdify():
    errors, a0, beta = _derive()
    args = (*_z, _t, *_kr, *_switch, *_PARAMS)
    # e_1, e_2 need no switch, e_3 needs s_1 (decided from e_1), the rest every switch: one function per stage.
    first = sp.lambdify(args, errors[:2], "numpy", cse=True)
    third = sp.lambdify(args, errors[2], "numpy", cse=True)
    last = sp.lambdify(args, [errors[3], a0, beta], "numpy", cse=True)
    return first, third, last


_ERRORS_12, _ERROR_3, _LAST_STEP = _lambdify()


# --------------------------------------------------------------------------------------------- the loop
# The scenario's values (ch4-sweep-flexible-joint.toml, i.e. the [controller] defaults of `_ch4._PROPOSED`).
DEFAULTS = dict(
    gains=(20.0, 20.0, 20.0),
    clf_rate=40.0,
    widths=(1.0, 1.0, 1.0, 1.0),
    gain_rates=(5.0, 5.0, 5.0, 5.0),
    gain_leakage=(0.01, 0.01, 0.01, 0.01),
    gain_bound=50.0,
    gain_tolerance=0.1,
    gain_init=0.0,
    barrier_lower=-2 * np.pi / 5,
    barrier_upper=2 * np.pi / 5,
    alpha_hdot=20.0,
    alpha_h=100.0,
    Kb0=2.0,
    rho=0.05,
    clf_slack_weight=100.0,
    torque_slack_weight=1e4,
    u_max=1000.0,
    kf_jerk=100.0,
    kf_position_std=1e-4,
    kf_velocity_std=1e-3,
    reference=(np.pi / 4, 2.0, 0.0, 0.0),
    model=(1.0, 1.0, 9.81, 15.0),  # (I, J, MgL, K) of the nominal model before the sweep's 1/(1 + Delta)
)


def flexible_joint_parameters(plant) -> tuple:
    """$(I, J, MgL, K)$ of a `FlexibleJoint`."""
    inertias, stiffness = np.asarray(plant.inertias, float), np.asarray(plant.stiffness, float)
    return float(inertias[0]), float(inertias[1]), float(np.asarray(plant.gravity_torque)), float(stiffness[0])


def parameters_of(controller) -> dict:
    """The `DEFAULTS` keys read off a `BacksteppingTVRQP` (networks off), so a loop runs exactly what JAX was given."""
    if controller.networks is not None or controller.last_step != "exact" or not controller.enforce_barriers:
        raise ValueError("numpy_proposed covers networks off, last_step='exact', enforce_barriers=True only.")
    if controller.model.num_dof != 2:
        raise ValueError(f"numpy_proposed is derived for n = 2, got n = {controller.model.num_dof}.")

    def number(a):
        return float(np.asarray(a).reshape(-1)[0])

    def vector(a):
        return tuple(float(v) for v in np.asarray(a).reshape(-1))

    ref = controller.reference
    out = {k: number(getattr(controller, k)) for k in DEFAULTS if k not in ("reference", "model") and not k.startswith("kf_")}
    out.update({k: vector(getattr(controller, k)) for k in ("gains", "widths", "gain_rates", "gain_leakage")})
    est = controller.estimator
    out.update(
        kf_jerk=number(est.jerk_intensity), kf_position_std=number(est.position_std), kf_velocity_std=number(est.velocity_std)
    )
    out["reference"] = tuple(number(getattr(ref, k)) for k in ("amplitude", "angular_frequency", "phase", "offset"))
    if number(est.dt) != number(controller.dt):
        raise ValueError(f"the Kalman filter runs at dt = {number(est.dt)}, the laws at dt = {number(controller.dt)}.")
    out["dt"] = number(controller.dt)
    out["model"] = flexible_joint_parameters(controller.model.plant)
    return out


def enumerate_qp(weights, A, b):
    r"""$\min \sum_i w_iU_i^2$ s.t. $AU \le b$ by enumerating the active sets of at most 3 rows (the baseline loop's method).

    Unlike the baseline loop, each candidate is computed in whitened coordinates $u = \sqrt{2w}\odot U$ from one SVD of the
    active rows (minimum-norm $u$ with $V_S^Tu = b_S$, then $\lambda_S = -V_S^+u$), not from the dual solve
    $\lambda_S = -(A_SH^{-1}A_S^T)^{-1}b_S$: at the first samples $e_4 \approx -500$ and the TVRCLF row has
    $\phi_0 \approx 5\cdot10^6$; recovering $U$ from $\lambda \sim 10^{13}$ cancels away the accuracy the feasibility test
    needs (the baseline's tolerance then rejects the optimal set and no candidate is left).
    """
    scale = np.sqrt(2.0 * np.asarray(weights, float))  # H = diag(2w) = L L^T, L = diag(scale)
    V = A.T / scale[:, None]  # A U = V^T u
    tol = 1e-8 * (1 + np.abs(b).max())
    best = None
    for size in range(4):
        for S in itertools.combinations(range(A.shape[0]), size):
            S = list(S)
            if S:
                left, sv, right = np.linalg.svd(V[:, S].T, full_matrices=False)  # V_S^T = left diag(sv) right
                if sv.min() <= sv.max() * max(V.shape[0], len(S)) * np.finfo(float).eps:
                    continue  # dependent rows (np.linalg.matrix_rank's test)
                pinv = right.T @ (left.T / sv[:, None])  # (V_S^T)^+
                u = pinv @ b[S]
                lam = -pinv.T @ u
            else:
                lam, u = np.zeros(0), np.zeros(A.shape[1])
            if np.all(lam >= -1e-9 * (1 + np.abs(lam).max(initial=0))) and np.all(V.T @ u <= b + tol):
                cost = u @ u
                if best is None or cost < best[0]:
                    best = (cost, u / scale)
    if best is None:  # the CBF rows are the only hard pair, and alpha_h (h1 + h2) > Kb(h1) + Kb(h2) keeps them compatible
        raise RuntimeError("infeasible QP: the JAX solver would relax it; this loop does not")
    return best[1]


def _projection_switch(k, y, bound, tol):
    """The active branch of the scalar projection (4.7): g(k) > 0 and the update points outward."""
    return 1.0 if ((k * k - bound * bound) / (tol * bound * bound) > 0 and y * k > 0) else 0.0


def evaluate_sample(t, z, kr, d_hat, nominal, p):
    r"""One sample of the control law (`BacksteppingTVRQP.evaluate`): `(u, v, errors, a0, beta)`.

    Args:
        t: Sample time.
        z: $[q_1, \dot q_1, q_2, \dot q_2]$.
        kr: $k_{r1..r4}$ at this sample.
        d_hat: The disturbance estimate $\hat D$ (4.61).
        nominal: The nominal $(\hat I, \hat J, \widehat{MgL}, \hat K)$.
        p: Controller values (`DEFAULTS` keys).
    """
    In, Jn, mn, Kn = nominal
    widths, bound, tol = p["widths"], p["gain_bound"], p["gain_tolerance"]
    sym_params = (In, Jn, mn, Kn, *p["gains"], *widths[:3], *p["gain_rates"][:3], *p["gain_leakage"][:3], bound, tol,
                  *p["reference"])
    q1, q1d, q2, q2d = z
    # The virtual inputs and their known rates, the projection switches decided in order (module docstring).
    args = (*z, t, *kr[:3])
    e1, e2 = _ERRORS_12(*args, 0.0, 0.0, 0.0, *sym_params)
    s1 = _projection_switch(kr[0], e1 * np.tanh(e1 / widths[0]), bound, tol)
    s2 = _projection_switch(kr[1], e2 * np.tanh(e2 / widths[1]), bound, tol)
    e3 = _ERROR_3(*args, s1, s2, 0.0, *sym_params)
    s3 = _projection_switch(kr[2], e3 * np.tanh(e3 / widths[2]), bound, tol)
    e4, a0, beta = _LAST_STEP(*args, s1, s2, s3, *sym_params)
    # Last step solved exactly in u (spec §3.3): u = (c0 + v)/b_eff.
    b0 = 1.0 / Jn
    f_k2 = Kn / Jn * (q1 - q2)
    c0 = a0 - f_k2
    b_eff = b0 * (1.0 - beta)
    K2 = b0 / b_eff
    K1 = f_k2 + K2 * c0
    phi0 = 0.5 * p["clf_rate"] * e4**2 + kr[3] * e4 * np.tanh(e4 / widths[3])  # TVRCLF (4.42)
    h1, h2 = q2 - p["barrier_lower"], p["barrier_upper"] - q2
    kb1, kb2 = (p["Kb0"] * (1.0 - np.exp(-(h**2) / (2.0 * p["rho"] ** 2))) for h in (h1, h2))  # (4.63)
    H1 = -(K1 + d_hat)
    u_max = p["u_max"]
    A = np.array([[-1.0, 0.0, e4], [0.0, 0.0, K2], [0.0, 0.0, -K2], [0.0, -1.0, 1.0 / b_eff], [0.0, -1.0, -1.0 / b_eff]])
    b = np.array(
        [
            -phi0,
            H1 - kb2 - p["alpha_hdot"] * q2d + p["alpha_h"] * h2,  # TVRZCBF (4.62) on h2 = upper - z3
            -H1 - kb1 + p["alpha_hdot"] * q2d + p["alpha_h"] * h1,  # and on h1 = z3 - lower
            u_max - c0 / b_eff,  # |u| <= u_max + rho_c in u = (c0 + v)/b_eff
            u_max + c0 / b_eff,
        ]
    )
    v = enumerate_qp((p["clf_slack_weight"], p["torque_slack_weight"], 1.0), A, b)[2]
    return (c0 + v) / b_eff, v, np.array([e1, e2, e3, e4]), a0, beta


def numpy_proposed(delta, scale, t_final, dt, plant=(1.0, 1.0, 9.81, 15.0), x0=(0.2, 0.2, 0.0, 0.0), params=None):
    r"""Per-step NumPy loop of `BacksteppingTVRQP` with networks off on the flexible joint (module docstring).

    Args:
        delta: Parameter error: the nominal model is `params["model"] / (1 + delta)` (every parameter, as the sweep).
        scale: Disturbance scale: $d = $ `scale` $[3 + 3\sin 8t,\ 3 + 5\sin 5t]$.
        t_final, dt: Horizon and control period (s).
        plant: True $(I, J, MgL, K)$.
        x0: Initial state in the library's order $[q_1, q_2, \dot q_1, \dot q_2]$.
        params: Controller values (`DEFAULTS` keys; `parameters_of(controller)` reads them off a JAX controller).

    Returns:
        dict with `xs` (N+1, 4) at the samples and the end, `us` (N,), `errors` (N, 4) at the samples, `robust_gains`
        (N, 4) after each sample's update, `v_opt` (N,), `beta` (N,) and `rms_e1`.
    """
    p = {**DEFAULTS, **(params or {})}
    if p.get("dt", dt) != dt:
        raise ValueError(f"the controller was built for dt = {p['dt']}, the loop runs dt = {dt}")
    p.update({k: np.asarray(p[k], float) for k in ("gains", "widths", "gain_rates", "gain_leakage")})
    I, J, mgl, K = (float(v) for v in plant)
    nominal = tuple(float(v) / (1.0 + delta) for v in p["model"])
    b0 = 1.0 / nominal[1]
    widths, rates, leak = p["widths"], p["gain_rates"], p["gain_leakage"]
    bound, tol = p["gain_bound"], p["gain_tolerance"]

    # Kalman filter (4.61): constant-acceleration model per coordinate, measurement [q, q-dot], Joseph-form update.
    A_kf = np.array([[1.0, dt, dt**2 / 2], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    Q_kf = p["kf_jerk"] * np.array(
        [[dt**5 / 20, dt**4 / 8, dt**3 / 6], [dt**4 / 8, dt**3 / 3, dt**2 / 2], [dt**3 / 6, dt**2 / 2, dt]]
    )
    H_kf = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    R_kf = np.diag([p["kf_position_std"] ** 2, p["kf_velocity_std"] ** 2])

    def kf_update(mean, cov, q, qdot):
        mean = mean @ A_kf.T
        cov = A_kf @ cov @ A_kf.T + Q_kf
        S = H_kf @ cov @ H_kf.T + R_kf
        gain = np.swapaxes(np.linalg.solve(S, np.swapaxes(cov @ H_kf.T, -1, -2)), -1, -2)
        innovation = np.stack([q, qdot], axis=-1) - mean @ H_kf.T
        mean = mean + (gain @ innovation[:, :, None])[:, :, 0]
        I_KH = np.eye(3) - gain @ H_kf
        cov = I_KH @ cov @ np.swapaxes(I_KH, -1, -2) + gain @ R_kf @ np.swapaxes(gain, -1, -2)
        return mean, cov

    def gain_step(kr, e):
        """(4.46) at one sample: forward Euler, backward Euler where it would cross k_r,max (the library's `gain_step`)."""
        y = e * np.tanh(e / widths)
        g = (kr * kr - bound**2) / (tol * bound**2)
        proj = np.where((g > 0) & (y * kr > 0), y * (1.0 - g), y)
        explicit = kr + dt * rates * (proj - leak * kr)
        dly = dt * rates * y
        a = dly / (tol * bound**2)
        bq = 1.0 + dt * rates * leak
        c = -(kr + dly * (1.0 + 1.0 / tol))
        safe_a = np.where(a > 0, a, 1.0)
        implicit = (-bq + np.sqrt(bq**2 - 4.0 * safe_a * c)) / (2.0 * safe_a)
        crossing = (y > 0) & (kr >= 0) & (explicit > bound) & (a > 0)
        return np.where(crossing, implicit, explicit)

    def field(t, x, u):
        q1, q2, q1d, q2d = x
        d1 = scale * (3.0 + 3.0 * np.sin(8.0 * t))
        d2 = scale * (3.0 + 5.0 * np.sin(5.0 * t))
        spring = K * (q1 - q2)
        return np.array([q1d, q2d, (d1 - mgl * np.sin(q1) - spring) / I, (d2 + u + spring) / J])

    x = np.asarray(x0, float)
    kr = np.full(4, float(p["gain_init"]))
    kf_mean = np.stack([x[:2], x[2:], np.zeros(2)], axis=-1)
    kf_cov = np.broadcast_to(np.diag([p["kf_position_std"] ** 2, p["kf_velocity_std"] ** 2, 1.0]), (2, 3, 3)).copy()
    u_prev = 0.0
    steps = round(t_final / dt)
    xs, us, errs, krs, vs, betas = [x.copy()], [], [], [], [], []
    for k in range(steps):
        t = k * dt
        q1, q2, q1d, q2d = x
        kf_mean, kf_cov = kf_update(kf_mean, kf_cov, x[:2], x[2:])
        d_hat = kf_mean[1, 2] - nominal[3] / nominal[1] * (q1 - q2) - b0 * u_prev  # (4.61): q2-ddot-hat - f_k2 - b0 u_prev
        u, v, e, _, beta = evaluate_sample(t, (q1, q1d, q2, q2d), kr, d_hat, nominal, p)
        kr = gain_step(kr, e)
        u_prev = u
        us.append(u)
        errs.append(e)
        krs.append(kr)
        vs.append(v)
        betas.append(beta)
        # RK4 over the period with u held, in the stage form of qpclbf_jax.sim.RK4 (k_i = dt f).
        tb = t + dt
        tm = t + (tb - t) / 2
        k1 = dt * field(t, x, u)
        k2 = dt * field(tm, x + 0.5 * k1, u)
        k3 = dt * field(tm, x + 0.5 * k2, u)
        k4 = dt * field(tb, x + k3, u)
        x = x + (k1 + 2 * k2 + 2 * k3 + k4) / 6
        xs.append(x.copy())
    errs = np.asarray(errs)
    return dict(
        xs=np.asarray(xs),
        us=np.asarray(us),
        errors=errs,
        robust_gains=np.asarray(krs),
        v_opt=np.asarray(vs),
        beta=np.asarray(betas),
        rms_e1=float(np.sqrt(np.mean(errs[:, 0] ** 2))),
    )
