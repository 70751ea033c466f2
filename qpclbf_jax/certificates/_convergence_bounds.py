r"""Rates and bounds that the thesis's stability theorems state, as pure formulas (jit/vmap/grad-safe).

- Theorem 6 (Chapter 4, the $2n$-step backstepping cascade): the rate $\kappa_i$, the drive $E_i$ and the ultimate
  bound $B_i$ of each step, (4.77)–(4.116), and the comparison-lemma envelope (4.81) of $\lVert\xi_i(t)\rVert$.
- Theorem 7 (Chapter 5, FCL): $\beta$ of (5.48) from an excitation Gram matrix, and the Gram of the filtered regressor
  $Y_f$ (5.32) along a given trajectory, so that $\beta$ can be evaluated from the plant's true parameters and the
  reference alone (independently of the stack a run happened to record).

The Chapter 4 step $i$ has the Lyapunov function $V_i = \tfrac12(e_i^2 + \tilde P^T\Gamma\tilde P + \tilde k_{ri}^2/l_i)$
((4.70), (4.85), (4.95), (4.104), (4.111); (4.95)'s $1/(2l_i)$ is read as $1/l_i$ like the others). Step 1 has no network,
and neither does any step of a controller run without networks: pass ``has_network=False`` and the weight terms vanish.
"""

import jax
import jax.numpy as jnp

# max_x (|x| - x tanh x) = 0.2785: |e| - e tanh(e/a) <= 0.2785 a for every e and a > 0 (Polycarpou & Ioannou's
# standard bound; the c_i of (4.75)-(4.113) "for some c_i > 0", spec §11).
TANH_GAP = 0.2785


def lyapunov_weights(gain_rate, gamma_min=1.0, gamma_max=1.0, has_network: bool = True):
    r"""$(c_{min}, c_{max})$ of (4.71): $\tfrac12c_{min}\lVert\xi\rVert^2 \le V \le \tfrac12c_{max}\lVert\xi\rVert^2$.

    $c_{min} = \min(1, \lambda_{min}(\Gamma), 1/l_i)$ and $c_{max} = \max(1, \lambda_{max}(\Gamma), 1/l_i)$; without a network
    the $\Gamma$ entry is absent ((4.111) for step 1).
    """
    inv_l = 1.0 / jnp.asarray(gain_rate)
    if has_network:
        return jnp.minimum(jnp.minimum(1.0, gamma_min), inv_l), jnp.maximum(jnp.maximum(1.0, gamma_max), inv_l)
    return jnp.minimum(1.0, inv_l), jnp.maximum(1.0, inv_l)


def step_rate(error_rate, gain_leakage, gain_rate, information_min=0.0, weight_leakage=0.0, gamma_max=1.0,
              has_network: bool = True):
    r"""$\kappa_i$ of (4.79), (4.90), (4.99), (4.107), (4.114).

    $\kappa_i = \min(r_i,\ 2\lambda_{min}(H_i) + 2\sigma_{f,i},\ 2\sigma_i) / \max(1, \lambda_{max}(\Gamma_i), 1/l_i)$ with
    `error_rate` $r_i = \lambda$ at the last step ($2n$, the TVRCLF) and $2k_i$ at the others. Without a network the
    middle entry and $\lambda_{max}(\Gamma)$ are absent.
    """
    _, c_max = lyapunov_weights(gain_rate, 1.0, gamma_max, has_network)
    rate = jnp.minimum(jnp.asarray(error_rate), 2.0 * jnp.asarray(gain_leakage))
    if has_network:
        rate = jnp.minimum(rate, 2.0 * jnp.asarray(information_min) + 2.0 * jnp.asarray(weight_leakage))
    return rate / c_max


def step_drive(ideal_gain, width, gain_leakage, gain_error, weight_leakage=0.0, weight_error_norm=0.0,
               ideal_weight_norm=0.0, tanh_gap=TANH_GAP):
    r"""$E_i$ of (4.77), (4.89), (4.98), (4.103), (4.107), (4.114).

    $E_i = k^*_{ri}\,(c_ia_i + \sigma_i\lvert\tilde k_{ri}\rvert) + \sigma_{f}\lVert\tilde P\rVert\lVert P\rVert$. In every step
    the factor in front of $(c_ia_i + \sigma_i\lvert\tilde k_{ri}\rvert)$ is the ideal gain of Assumption 9 (4.69):
    $\bar\varepsilon_f + \bar d$ at step $2n$, $B_{i+1} + \bar\varepsilon_f\,(+\bar d)$ at the middle steps, $B_2$ at step 1.
    """
    return (jnp.asarray(ideal_gain) * (tanh_gap * jnp.asarray(width) + jnp.asarray(gain_leakage) * jnp.abs(gain_error))
            + jnp.asarray(weight_leakage) * jnp.asarray(weight_error_norm) * jnp.asarray(ideal_weight_norm))


def step_ultimate_bound(drive, kappa2, gain_error, gain_rate, gamma_min=0.0, weight_error_norm=0.0):
    r"""$B_i$ of (4.84), (4.94), (4.102), (4.110), (4.116), as printed.

    $B_i = \sqrt{2E_i/\kappa_{i2} - \lambda_{min}(\Gamma)\lVert\tilde P\rVert^2 - \tilde k_{ri}^2/l_i}$, where
    $\kappa_i = \kappa_{i1} + \kappa_{i2}$ is a split the thesis leaves free. A negative radicand (the set where (4.83)
    fails is empty) gives 0.
    """
    radicand = (2.0 * jnp.asarray(drive) / jnp.asarray(kappa2) - jnp.asarray(gamma_min) * jnp.asarray(weight_error_norm) ** 2
                - jnp.asarray(gain_error) ** 2 / jnp.asarray(gain_rate))
    return jnp.sqrt(jnp.maximum(radicand, 0.0))


def comparison_envelope(t, xi0_norm, kappa, drive_sup, c_min, c_max):
    r"""The envelope (4.81)/(4.92)/(4.100)/(4.108)/(4.115) of $\lVert\xi_i(t)\rVert \ge \lvert e_i(t)\rvert$.

    From $\dot V_i \le -\kappa_iV_i + E_i$ with $E_i \le \bar E_i$ and the comparison lemma:
    $\lVert\xi_i(t)\rVert \le \sqrt{c_{max}/c_{min}}\,\lVert\xi_i(0)\rVert e^{-\kappa_it/2} + \sqrt{2\bar E_i/(\kappa_ic_{min})}$
    ($t$ measured from the run's start).
    """
    transient = jnp.sqrt(c_max / c_min) * xi0_norm * jnp.exp(-0.5 * kappa * jnp.asarray(t))
    return transient + jnp.sqrt(2.0 * drive_sup / (kappa * c_min))


def envelope_settling_time(xi0_norm, kappa, drive_sup, c_min, c_max):
    r"""The time the theorem implies: when the transient of (4.81) falls to its ultimate part (0 if it starts below)."""
    ultimate = jnp.sqrt(2.0 * drive_sup / (kappa * c_min))
    ratio = jnp.sqrt(c_max / c_min) * xi0_norm / ultimate
    return jnp.maximum(2.0 / kappa * jnp.log(jnp.maximum(ratio, 1.0)), 0.0)


def backstepping_cascade(t, errors, gains, *, error_gains, clf_rate, widths, gain_rates, gain_leakage,
                         lumped_bounds, gamma=1.0, weight_leakage=0.0, information_min=None,
                         weight_errors=None, ideal_weight_norms=None, kappa_split=0.5):
    r"""Theorem 6's $\kappa_i$, $E_i(t)$, $B_i(t)$ and envelope of every step along a run, from step $2n$ down to 1.

    The cascade is a loop over the $2n$ steps (not over time): step $i$ needs $B_{i+1}$ in its ideal gain $k^*_{ri}$
    (Assumption 9). $B_{i+1}$ enters as the largest value of (4.84) along the run (a constant, as $k^*$ must be).

    Args:
        t: sample times, shape `(T,)`.
        errors: $e_1..e_{2n}$ at the samples, `(T, 2n)`.
        gains: $k_{r1}..k_{r,2n}$ at the samples, `(T, 2n)`.
        error_gains: $k_1..k_{2n-1}$; `clf_rate`: $\lambda$ (the step-$2n$ rate).
        widths, gain_rates, gain_leakage: $a_i$, $l_i$, $\sigma_i$, `(2n,)`.
        lumped_bounds: $\bar\varepsilon_{f} + \bar d$ of the lumps of steps $2..2n$, `(2n-1,)`.
        gamma: $\Gamma$ of $V_i$ (the inverse of the law's gain $\Gamma^{-1}$), a scalar multiple of $I$.
        weight_leakage: $\sigma_f$. information_min: $\lambda_{min}(H)$ of the networks of steps $2..2n$, `(2n-1,)`;
            None: no networks (every step is then like step 1, without the weight terms).
        weight_errors: $\lVert\tilde P(t)\rVert$, `(T, 2n-1)`; ideal_weight_norms: $\lVert P\rVert$, `(2n-1,)`.
        kappa_split: $\kappa_{i2}/\kappa_i$ in (4.84) (the thesis leaves the split free; [P] 0.5).

    Returns:
        A dict of arrays indexed by step $i = 1..2n$ along the first axis: `kappa`, `ideal_gain` ($k^*$), `c_min`,
        `c_max`, `drive` $E_i(t)$ `(2n, T)`, `bound` $B_i(t)$ `(2n, T)`, `bound_sup`, `xi0`, `envelope` `(2n, T)`,
        `settling_time`.
    """
    t = jnp.asarray(t)
    errors, gains = jnp.asarray(errors), jnp.asarray(gains)
    m = errors.shape[1]
    if gains.shape != errors.shape:
        raise ValueError(f"backstepping_cascade: gains must have the shape of errors {errors.shape}, got {gains.shape}")
    if len(lumped_bounds) != m - 1:
        raise ValueError(f"backstepping_cascade: lumped_bounds must have {m - 1} entries (steps 2..{m}), "
                         f"got {len(lumped_bounds)}")
    networks = information_min is not None
    if networks and (weight_errors is None or ideal_weight_norms is None):
        raise ValueError("backstepping_cascade: weight_errors and ideal_weight_norms are required with information_min")
    out = {k: [None] * m for k in ("kappa", "ideal_gain", "c_min", "c_max", "drive", "bound", "bound_sup", "xi0",
                                   "envelope", "settling_time")}
    next_bound = None
    for i in range(m, 0, -1):  # step 2n first: each step's ideal gain needs the bound of the step after it
        j = i - 1
        has_net = networks and i >= 2
        rate = clf_rate if i == m else 2.0 * error_gains[j]
        lumped = lumped_bounds[i - 2] if i >= 2 else 0.0
        ideal = lumped + (next_bound if i < m else 0.0)
        k_err = gains[:, j] - ideal
        if has_net:
            p_err = jnp.asarray(weight_errors)[:, i - 2]
            p_norm = ideal_weight_norms[i - 2]
            kappa = step_rate(rate, gain_leakage[j], gain_rates[j], information_min[i - 2], weight_leakage, gamma)
            c_min, c_max = lyapunov_weights(gain_rates[j], gamma, gamma, True)
            drive = step_drive(ideal, widths[j], gain_leakage[j], k_err, weight_leakage, p_err, p_norm)
            bound = step_ultimate_bound(drive, kappa_split * kappa, k_err, gain_rates[j], gamma, p_err)
            xi0 = jnp.sqrt(errors[0, j] ** 2 + p_err[0] ** 2 + k_err[0] ** 2)
        else:
            kappa = step_rate(rate, gain_leakage[j], gain_rates[j], has_network=False)
            c_min, c_max = lyapunov_weights(gain_rates[j], has_network=False)
            drive = step_drive(ideal, widths[j], gain_leakage[j], k_err)
            bound = step_ultimate_bound(drive, kappa_split * kappa, k_err, gain_rates[j])
            xi0 = jnp.sqrt(errors[0, j] ** 2 + k_err[0] ** 2)
        drive_sup = jnp.max(drive)
        for key, value in (("kappa", kappa), ("ideal_gain", ideal), ("c_min", c_min), ("c_max", c_max), ("drive", drive),
                           ("bound", bound), ("bound_sup", jnp.max(bound)), ("xi0", xi0),
                           ("envelope", comparison_envelope(t, xi0, kappa, drive_sup, c_min, c_max)),
                           ("settling_time", envelope_settling_time(xi0, kappa, drive_sup, c_min, c_max))):
            out[key][j] = jnp.asarray(value)
        next_bound = jnp.max(bound)
    return {k: jnp.stack(v) for k, v in out.items()}


# --------------------------------------------------------------------------------------------- Theorem 7 (FCL)
def fcl_rate(eta, clf_P, abs_b, gamma, gram):
    r"""$\beta$ of (5.48).

    $\beta = \min(\eta\lambda_{min}(P), \lambda_{min}(H))/\max(\lambda_{max}(P), \lambda_{max}(\lvert b\rvert\Gamma^{-1}))$,
    $H = 2\lvert b\rvert\,ZZ^T$ (5.47), with `gram` $= ZZ^T$ (however it was obtained: a run's stack, or a model of it).
    """
    lam_P = jnp.linalg.eigvalsh(jnp.atleast_2d(clf_P))
    lam_H = jnp.linalg.eigvalsh(2.0 * abs_b * jnp.atleast_2d(gram))[0]
    lam_G = jnp.linalg.eigvalsh(abs_b * jnp.linalg.inv(jnp.atleast_2d(gamma)))[-1]
    return jnp.minimum(eta * lam_P[0], lam_H) / jnp.maximum(lam_P[-1], lam_G)


def filtered_regressor_gram(ts, states, regressor, filter_constant):
    r"""Time average of $Y_fY_f^T$ (5.32) along a trajectory $X(t)$ sampled at `ts` (uniform), shape `(p, p)`.

    $Y_f = [c_f(X_n - \bar\psi);\ -\varphi_f]$ with $\dot{\bar\psi} = c_f(X_n - \bar\psi)$, $\bar\psi(0) = X_n(0)$ and
    $\dot\varphi_f = c_f(\varphi(X) - \varphi_f)$, $\varphi_f(0) = 0$: the causal filters of spec §5.1, integrated exactly
    for an input held over each sample interval (one `lax.scan`). `regressor` maps one state $X$ to $\varphi(X)$.

    Returns:
        `(gram, Y_f)` with `Y_f` of shape `(T, p)`.
    """
    ts = jnp.asarray(ts)
    states = jnp.atleast_2d(jnp.asarray(states))
    decay = jnp.exp(-filter_constant * (ts[1] - ts[0]))
    basis = jax.vmap(regressor)(states)  # (T, r)
    inputs = jnp.concatenate([states[:, -1:], basis], axis=1)  # (T, 1 + r): X_n and phi(X)
    y0 = jnp.concatenate([states[0, -1:], jnp.zeros((basis.shape[1],), inputs.dtype)])

    def step(y, u):
        return decay * y + (1.0 - decay) * u, y  # exact for u held on the interval; emits the value at the sample

    _, filt = jax.lax.scan(step, y0, inputs)
    Y_f = jnp.concatenate([filter_constant * (states[:, -1:] - filt[:, :1]), -filt[:, 1:]], axis=1)
    return jnp.einsum("ti,tj->ij", Y_f, Y_f) / ts.shape[0], Y_f
