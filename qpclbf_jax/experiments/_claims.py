"""Claims tables: the thesis's (and the spec's) statements evaluated as held / not held on our numbers.

Each scenario may register a function `(scenario, output) -> list[claim]`; a claim is a dict with
`claim` (the statement and its source), `held` (True / False, or None: *not tested*, the run cannot
evaluate it), `detail` (the numbers behind the verdict) and `kind`:

- ``"finding"``: could go either way on our numbers (the default);
- ``"construction"``: guaranteed by construction (a clip, a hard QP row, a projection): a sanity check
  that fails only on a bug, reported apart from the findings.

Nothing here tunes a scenario: a claim that does not hold is reported as such.
"""

from collections.abc import Callable

import numpy as np

_REGISTRY: dict[str, Callable] = {}


def register_claims(name: str):
    """Decorator registering the claims of the scenario called `name`."""

    def wrap(fn):
        _REGISTRY[name] = fn
        return fn

    return wrap


CLAIM_KINDS = ("finding", "construction")


def _claim(text, held, detail, kind: str = "finding"):
    """`held` is True/False, or None when the run cannot decide it (not tested: no event, too few grid points).

    `kind` is ``"finding"`` or ``"construction"`` (a sanity check guaranteed by the implementation).
    """
    if kind not in CLAIM_KINDS:
        raise ValueError(f"claim kind must be one of {CLAIM_KINDS}, got {kind!r}")
    return {"claim": text, "held": None if held is None else bool(held), "detail": detail, "kind": kind}


def events_in_horizon(scenario, kind: str = "push") -> bool:
    """Whether the run has a `kind` disturbance starting inside its horizon (else claims about it are not tested)."""
    return any(d["type"] == kind and d["start"] < scenario.simulation["t_final"] for d in scenario.disturbances)


def enters_and_stays(t, norm, radius, t_enter=None):
    """Whether a trajectory's `norm(t)` enters the ball of `radius` and stays in it (a theorem's ultimate bound).

    Returns ``(held, detail)`` for :func:`_claim`. With `t_enter` (the time the theorem gives) the check is
    ``norm <= radius`` at every sample with ``t >= t_enter``; without it, the first entry after which the
    trajectory never leaves. `radius` may be an array over time (a bound evaluated along the run). A run
    that never enters is NOT held; a non-finite trajectory is NOT held (a diverged run is not inside any ball).
    """
    t = np.asarray(t, dtype=float)
    norm = np.asarray(norm, dtype=float)
    radius = np.broadcast_to(np.asarray(radius, dtype=float), norm.shape)
    if not np.all(np.isfinite(norm)):
        return False, "the trajectory is not finite (diverged)"
    inside = norm <= radius
    if t_enter is not None:
        window = t >= t_enter
        if not np.any(window):
            return None, f"no sample after t = {t_enter:.3g} s"
        held = bool(np.all(inside[window]))
        worst = float(np.max(norm[window] - radius[window]))
        return held, (f"max over t >= {t_enter:.3g} s of (norm - radius) = {worst:.3g} "
                      f"(radius {float(np.min(radius[window])):.3g}..{float(np.max(radius[window])):.3g})")
    outside = np.flatnonzero(~inside)
    if outside.size == 0:
        return True, f"inside from t = {t[0]:.3g} s (radius {float(np.min(radius)):.3g})"
    last_out = outside[-1]
    if last_out == t.size - 1:
        return False, f"outside at the end: norm {norm[-1]:.3g} > radius {radius[-1]:.3g}"
    return True, f"enters at t = {t[last_out + 1]:.3g} s and stays (final norm {norm[-1]:.3g}, radius {radius[-1]:.3g})"


def claim_verdict(claim: dict) -> str:
    """'held', 'NOT held' or 'not tested'."""
    return {True: "held", False: "NOT held", None: "not tested"}[claim["held"]]


def count_claims(claims: list[dict]) -> dict:
    """Counts by verdict, findings and by-construction checks apart."""
    out = {}
    for kind in CLAIM_KINDS:
        sub = [c for c in claims if c.get("kind", "finding") == kind]
        out[kind] = {"held": sum(c["held"] is True for c in sub), "not_held": sum(c["held"] is False for c in sub),
                     "not_tested": sum(c["held"] is None for c in sub)}
    return out


def _input_bound_claims(scenario, output):
    """|u| <= u_max per variant: a sanity check where the bound rows are hard (or u is clipped), a finding where
    the controller relaxes them with a slack (Ch.4's torque rows of (4.66), weighted by `torque_slack_weight`)."""
    claims = []
    for variant in scenario.variants:
        res = output["results"][variant["label"]]
        peak = float(np.nanmax(res["peak_u"]))
        soft = "torque_slack_weight" in variant
        rows = (f"the QP's soft torque rows, slack weight {variant['torque_slack_weight']:g}" if soft
                else "the QP's control-bound rows")
        claims.append(_claim(f"'{variant['label']}': |u| <= u_max = {variant['u_max']} at every sample ({rows})",
                             peak <= variant["u_max"] * (1 + 1e-9), f"max peak |u| = {peak:.6g}",
                             kind="finding" if soft else "construction"))
    return claims


def _count(res, name):
    """(number flagged, number of runs) of a boolean per-run flag, or None when the result lacks it."""
    if name not in res:
        return None
    flags = np.asarray(res[name], dtype=bool)
    return int(flags.sum()), int(flags.size)


def _lost_rule(scenario) -> str:
    sim = scenario.simulation
    parts = ["diverged"]
    if np.isfinite(sim.get("lost_bound", np.inf)):
        parts.append(f"peak |e| > {sim['lost_bound']:.4g}")
    if np.isfinite(sim.get("lost_barrier_tolerance", np.inf)):
        parts.append(f"barrier breached by > {sim['lost_barrier_tolerance']:.4g}")
    if scenario.plant.get("type") == "foot_leg":
        parts.append("fell")
    return " or ".join(parts)


def evaluate_claims(scenario, output) -> list[dict]:
    """Generic bounds every scenario must satisfy, then the scenario's registered claims.

    Per variant: "no run diverged" (numerically: non-finite or |x| > bound; its metrics are NaN) and
    "no run lost" (diverged, tracking error beyond `lost_bound`, barrier breached by more than
    `lost_barrier_tolerance`, or a fall), counted apart; a result without the `lost` flag reads "not tested".
    """
    claims = _input_bound_claims(scenario, output)
    for variant in scenario.variants:
        res = output["results"][variant["label"]]
        diverged = _count(res, "diverged")
        claims.append(_claim(f"'{variant['label']}': no run diverged numerically (non-finite or |x| > bound)",
                             None if diverged is None else diverged[0] == 0,
                             "no divergence flag" if diverged is None else f"{diverged[0]} of {diverged[1]} run(s) diverged"))
        lost = _count(res, "lost")
        claims.append(_claim(f"'{variant['label']}': no run lost ({_lost_rule(scenario)})",
                             None if lost is None else lost[0] == 0,
                             "no lost flag" if lost is None else f"{lost[0]} of {lost[1]} run(s) lost"))
    if scenario.name in _REGISTRY:
        claims += _REGISTRY[scenario.name](scenario, output)
    return claims


def _mostly_increasing(rows: np.ndarray) -> float:
    """Fraction of consecutive steps along the last axis that increase."""
    steps = np.diff(rows, axis=-1)
    return float(np.mean(steps > 0))


@register_claims("e2.2-baseline-surface")
def _e2_2_baseline(scenario, output):
    axes = output["axes"]
    dth, db = np.asarray(axes["delta_theta"]), np.asarray(axes["delta_b"])
    res = output["results"]
    labels = list(res)
    plain = next((l for l in labels if "Kr=0" in l), labels[0])
    robust = next((l for l in labels if l != plain), None)
    claims = []
    # The thesis's Fig. 2.5 statements about the baseline (its half of claims (i) and (ii), spec §7.3).
    for label in labels:
        r = res[label]["rmse"]
        pos = r[dth > 0].mean(axis=1)  # mean over Δb of each Δθ > 0 row
        frac = _mostly_increasing(pos[None, :]) if pos.size > 1 else None
        claims.append(_claim(f"thesis §2.4.1 B (i), baseline half: the baseline '{label}' RMSEx grows with positive Δθ",
                             None if frac is None else frac >= 0.75, f"row means over Δb for Δθ > 0: {np.round(pos, 3).tolist()}"))
        neg = r[dth < 0]
        frac = _mostly_increasing(neg) if neg.size and neg.shape[1] > 1 else None
        claims.append(_claim(f"thesis §2.4.1 B (ii), baseline half: for negative Δθ, '{label}' RMSEx grows with Δb",
                             None if frac is None else frac >= 0.75,
                             "n/a" if frac is None else f"{frac:.0%} of the Δb steps in the Δθ < 0 rows increase RMSEx"))
    # The spec's non-normative NumPy-prototype values (spec §7.7), for a sanity check of our numbers.
    lost = res[plain]["rmse"] > 1.0
    claims.append(_claim(f"spec §7.7 (non-normative): the K_r = 0 baseline '{plain}' leaves the reference (RMSEx 2–25 rad) in about half the cells",
                         0.25 <= lost.mean() <= 0.75,
                         f"{int(lost.sum())} of {lost.size} cells with RMSEx > 1 rad; max {res[plain]['rmse'].max():.3g} rad"))
    if robust is not None:
        rr = res[robust]["rmse"]
        in_range = abs(rr.min() - 0.016) <= 0.1 * 0.016 + 1e-3 and abs(rr.max() - 1.66) <= 0.1 * 1.66
        claims.append(_claim(f"spec §7.7 (non-normative): the robust baseline '{robust}' spans RMSEx 0.016–1.66 rad",
                             in_range, f"ours: {rr.min():.4g}–{rr.max():.4g} rad"))
        iw, jw = np.unravel_index(np.argmax(rr), rr.shape)
        claims.append(_claim(f"spec §7.7 (non-normative): '{robust}' is worst at Δθ = +0.5, Δb = −0.5",
                             np.isclose(dth[iw], 0.5) and np.isclose(db[jw], -0.5),
                             f"worst cell Δθ = {dth[iw]:+.1f}, Δb = {db[jw]:+.1f} (RMSEx {rr[iw, jw]:.3g})"))
    return claims


def _find(labels, *keys, exclude=()):
    for label in labels:
        if all(k in label for k in keys) and not any(e in label for e in exclude):
            return label
    return None


def _rel(a, b):
    return abs(a - b) / abs(b)


@register_claims("e2.1-arclf-nominal")
def _e2_1(scenario, output):
    import jax

    claims = []
    thesis = scenario.thesis
    for label, traj in output["trajectories"].items():
        res = output["results"][label]
        ts = np.asarray(traj.ts)
        late = ts >= ts[-1] - 10.0
        claims.append(_claim(f"'{label}': position RMSE ≈ {thesis['rmse_position']} rad as in the thesis (within 10 %)",
                             _rel(float(res["rmse"]), thesis["rmse_position"]) <= 0.10, f"ours {float(res['rmse']):.4f} rad"))
        claims.append(_claim(f"'{label}': velocity RMSE ≈ {thesis['rmse_velocity']} rad/s as in the thesis (within 10 %)",
                             _rel(float(res["rmse_rate"]), thesis["rmse_velocity"]) <= 0.10, f"ours {float(res['rmse_rate']):.4f} rad/s"))
        rank = np.asarray(jax.vmap(lambda s: s.rank())(traj.discrete_states.stack))
        t_rank = float(ts[np.argmax(rank >= 2)]) if np.any(rank >= 2) else float("nan")
        v = np.asarray(traj.diagnostics.v_opt[:, 0])
        early = np.sqrt(np.mean(v[ts <= max(t_rank, ts[1])] ** 2))
        late_rms = np.sqrt(np.mean(v[late] ** 2))
        claims.append(_claim(f"'{label}': v_opt is driven to zero once rank(Z) = 2 (RMS over the last 10 s < 1e-3)",
                             late_rms < 1e-3, f"rank 2 at t = {t_rank:.2f} s; RMS v_opt {early:.3g} before, {late_rms:.2e} over the last 10 s"))
        theta_err = float(np.linalg.norm(np.asarray(traj.final_controller_state[0]) - np.asarray(scenario.plant["theta"])))
        claims.append(_claim(f"'{label}': θ̂ converges to θ* (‖θ̂(T) − θ*‖ < 1e-2)", theta_err < 1e-2,
                             f"θ̂(T) = {np.round(np.asarray(traj.final_controller_state[0]), 5).tolist()}, error {theta_err:.2e}"))
        eps = np.asarray(traj.final_controller_state[1].stack.residuals(traj.final_controller_state[0]))[:, 0]
        claims.append(_claim(f"'{label}': every ε̂_ei converges (max |ε̂_ei(T)| < 1e-2)", np.max(np.abs(eps)) < 1e-2,
                             f"max |ε̂_ei(T)| = {np.max(np.abs(eps)):.2e}"))
        claims.append(_theorem1_from_run(scenario, label, traj))
    return claims


def _variant(scenario, label):
    """The scenario's variant called `label`, or None."""
    return next((v for v in scenario.variants if v["label"] == label), None)


def stack_information(stack):
    r"""$H(t) = \sum_i \Phi_i^T\Phi_i$ of a saved stack trajectory (regressors `(T, m, q, r)`), in NumPy: no compile."""
    regressors = np.asarray(stack.regressors) * np.asarray(stack.mask)[..., None, None]
    return np.einsum("tmqr,tmqs->trs", regressors, regressors)


def _error_state(traj):
    """ξ = [e, ė] at the saved samples, shape (T, 2 n_outputs)."""
    return np.concatenate([np.asarray(traj.diagnostics.tracking_error), np.asarray(traj.diagnostics.tracking_error_rate)], axis=1)


def _theorem1_from_run(scenario, label, traj, theta_star=None, b_true=None, where=""):
    """Theorem 1 (2.51) on one QP-ARCLF run: the constants read off the run, then `arclf_theorem_claim`.

    `theta_star`, `b_true`: the true plant's values where the run is not on the scenario's `[plant]` (a sweep cell);
    `where` names that cell in the claim.
    """
    from ..certificates import rapid_exponential_clf

    v = _variant(scenario, label)
    if v is None:
        return _claim(f"'{label}': Theorem 1 (2.51)", None, "the run is not one of the scenario's variants: its gains are unknown")
    clf = rapid_exponential_clf(np.asarray(v["Q"], float), v["gamma"])
    lam = np.linalg.eigvalsh(stack_information(traj.discrete_states.stack))
    rank = np.sum(lam > 1e-8 * np.maximum(lam[:, -1:], 1e-300), axis=1)  # HistoryStack.rank's tolerance
    theta_star = np.asarray(scenario.plant["theta"] if theta_star is None else theta_star, float)
    b_true = scenario.plant.get("b", 1.0) if b_true is None else float(b_true)
    us = np.asarray(traj.us)[:, 0]
    # ε̄_b = max|Δb u*| (b − b0 is constant here); ε̄_u = 0: the QP's bound rows keep |u*| <= u_max and the
    # pendulum does not saturate on its own, so the applied u is u* (spec Ch.2 §4.1).
    eps_b = abs(b_true - v["b0"]) * float(np.max(np.abs(us)))
    return arclf_theorem_claim(label + where, np.asarray(traj.ts), _error_state(traj), np.asarray(traj.controller_states) - theta_star,
                               lam[:, 0], rank >= theta_star.size, eta_a=v["eta_a"], eta_b=v["eta_b"], P_gamma=np.asarray(clf.P_gamma),
                               alpha3=float(clf.alpha3), gamma=v["gamma"], robust_gain=v["robust_gain"], eps_b=eps_b, eps_u=0.0,
                               exact_targets=False)


def arclf_theorem_claim(label, ts, xi, theta_tilde, lam_min_H, full_rank, *, eta_a, eta_b, P_gamma, alpha3, gamma,
                        robust_gain, eps_b, eps_u, exact_targets):
    r"""Theorem 1 ((2.43), (2.51)) evaluated on a run: `(ts, xi (T, 2), theta_tilde (T, r), lam_min_H (T,), full_rank (T,))`.

    From the first sample with rank(Z) = r on (the theorem's hypothesis), with $K_r \ge \bar\varepsilon_b + \bar\varepsilon_u$
    (the exponential case) $V(t) \le V(t_r)\exp(-\int_{t_r}^t c)$, $c$ of `arclf_decay_rate` with the stack's
    $\lambda_{\min}(H(t))$, hence $\lVert(\xi,\tilde\theta)\rVert \le r(t) = \sqrt{2V_{env}(t)/\min(1/\eta, \lambda_{\min}(P_\gamma))}$;
    otherwise the balls of `arclf_ultimate_radii` (entered eventually). $\eta = \eta_b$ (the CL gain, which multiplies
    $H$); $\eta_a \ne \eta_b$ breaks the proof's cancellation and is reported.
    """
    from ..certificates._ultimate_bounds import arclf_decay_rate, arclf_ultimate_radii

    ts, xi, theta_tilde = np.asarray(ts, float), np.asarray(xi, float), np.asarray(theta_tilde, float)
    lam_min_H, full_rank = np.asarray(lam_min_H, float), np.asarray(full_rank, bool)
    eta = float(eta_b)
    lam_P = np.linalg.eigvalsh(np.asarray(P_gamma, float))
    hyp = [f"η_a = η_b: {'yes' if eta_a == eta_b else f'NO (η_a = {eta_a:g}, η_b = {eta_b:g})'}",
           "targets exact: " + ("yes" if exact_targets else "NO (difference/smoother targets, O(Δt) off; the proof takes ε̂_ei = Φ_iᵀθ̃)"),
           "sampled data with a zero-order hold and the QP's soft slack (l) in place of the PWMNC (2.39)"]
    if not np.any(full_rank):
        return _claim(f"'{label}': Theorem 1 (2.51): (ξ, θ̃) bounded as the theorem gives once rank(Z) = r", None,
                      "rank(Z) = r never reached: the theorem's hypothesis is not met in this run")
    i_r = int(np.argmax(full_rank))
    t_r = float(ts[i_r])
    excess = eps_b + eps_u - robust_gain
    norm = np.sqrt(np.sum(xi**2, axis=1) + np.sum(theta_tilde**2, axis=1))
    consts = f"ε̄_b = {eps_b:.3g}, ε̄_u = {eps_u:.3g} (from the run), K_r = {robust_gain:g}"
    if excess <= 0:
        V = 0.5 * np.sum(theta_tilde**2, axis=1) / eta + 0.5 * np.einsum("ti,ij,tj->t", xi, P_gamma, xi)
        c = np.asarray(arclf_decay_rate(lam_min_H, eta, alpha3, gamma, lam_P[0], lam_P[-1]))
        tail = slice(i_r, None)
        integral = np.concatenate([[0.0], np.cumsum(0.5 * (c[tail][1:] + c[tail][:-1]) * np.diff(ts[tail]))])
        V_env = np.full_like(V, np.inf)
        V_env[tail] = V[i_r] * np.exp(-integral)
        radius = np.sqrt(2.0 * V_env / min(1.0 / eta, lam_P[0]))
        # The verdict is on V itself, the sharp form of (2.51); the ball r(t) on ‖(ξ, θ̃)‖ is what it implies.
        held, detail = enters_and_stays(ts, V, V_env, t_enter=t_r)
        ratio = float(np.max(V[i_r + 1:] / V_env[i_r + 1:])) if ts.size > i_r + 1 else float("nan")
        return _claim(f"'{label}': Theorem 1 (2.51), exponential case K_r >= ε̄_b + ε̄_u: V(t) <= V(t_r) exp(−∫c) for "
                      f"t >= t_r = {t_r:.3g} s (rank(Z) = r), so ‖(ξ, θ̃)‖ <= r(t) = sqrt(2 V_env / min(1/η, λmin(P_γ)))", held,
                      f"V − V_env: {detail}; max V/V_env after t_r = {ratio:.3g}; V(t_r) = {V[i_r]:.3g}, V(T) = {V[-1]:.3g}, V_env(T) = {V_env[-1]:.3g}; "
                      f"c = min(2η λmin(H), (α3/γ) λmin(P_γ)/λmax(P_γ)) = {c[i_r]:.3g} at t_r, {c[-1]:.3g} at the end "
                      f"(λmin(H) {lam_min_H[i_r]:.3g} → {lam_min_H[-1]:.3g}); r(T) = {radius[-1]:.3g} vs ‖(ξ, θ̃)(T)‖ = {norm[-1]:.3g} "
                      f"(inside: {bool(np.all(norm[tail] <= radius[tail]))}); {consts}; hypotheses: " + "; ".join(hyp))
    norm_PG = float(np.linalg.norm(np.asarray(P_gamma) @ np.array([0.0, 1.0])))
    b_xi, b_theta = (float(x) for x in arclf_ultimate_radii(float(np.min(lam_min_H[full_rank])), alpha3, gamma, lam_P[0],
                                                             norm_PG, excess))
    held, detail = enters_and_stays(ts[i_r:], np.linalg.norm(xi, axis=1)[i_r:], b_xi)
    return _claim(f"'{label}': Theorem 1 (2.51), UUB case K_r < ε̄_b + ε̄_u: ‖ξ‖ enters and stays in B_ξ = {b_xi:.3g} "
                  f"(‖θ̃‖ ball {b_theta:.3g}) after rank(Z) = r", held,
                  f"{detail}; ‖θ̃(T)‖ = {np.linalg.norm(theta_tilde[-1]):.3g}; {consts}; hypotheses: " + "; ".join(hyp))


@register_claims("e2.2-arclf-surface")
def _e2_2(scenario, output):
    axes = output["axes"]
    dth, db = np.asarray(axes["delta_theta"]), np.asarray(axes["delta_b"])
    res = output["results"]
    labels = list(res)
    ours = _find(labels, "ARCLF")
    claims = []
    baselines = [l for l in labels if l != ours]
    r_ours = res[ours]["rmse"]
    pos = dth > 0
    if pos.sum() > 1:
        spread = r_ours[pos].max() / r_ours[pos].min()
        claims.append(_claim("(i) the proposed RMSEx stays unchanged and consistent for positive Δθ (max/min <= 1.5 over Δθ > 0)",
                             spread <= 1.5, f"range {r_ours[pos].min():.4f}–{r_ours[pos].max():.4f} rad"))
    for base in baselines:
        rb = res[base]["rmse"]
        if pos.sum() > 1:
            means = rb[pos].mean(axis=1)
            claims.append(_claim(f"(i) the baseline '{base}' RMSEx grows with positive Δθ",
                                 _mostly_increasing(means[None]) >= 0.75, f"row means {np.round(means, 3).tolist()}"))
        neg = dth < 0
        if neg.any() and len(db) > 1:
            grows = {l: _mostly_increasing(res[l]["rmse"][neg]) for l in (ours, base)}
            claims.append(_claim(f"(ii) for negative Δθ, RMSEx grows with Δb for both '{ours}' and '{base}', and the proposed is better",
                                 min(grows.values()) >= 0.75 and np.all(r_ours[neg] < rb[neg]),
                                 f"share of increasing Δb steps: {', '.join(f'{k}: {v:.0%}' for k, v in grows.items())}; "
                                 f"proposed lower in {np.mean(r_ours[neg] < rb[neg]):.0%} of the Δθ < 0 cells"))
        u_ours, u_base = res[ours]["rms_u"], res[base]["rms_u"]
        claims.append(_claim(f"(iii) the proposed RMSu is lower than '{base}' but similar (mean within 20 %)",
                             u_ours.mean() < u_base.mean() and _rel(u_ours.mean(), u_base.mean()) <= 0.2,
                             f"mean RMSu {u_ours.mean():.3f} vs {u_base.mean():.3f} N·m; lower in {np.mean(u_ours < u_base):.0%} of cells"))
        claims.append(_claim(f"(iv) the proposed RMSEx surface lies below '{base}' everywhere",
                             np.all(r_ours < rb), f"lower in {np.mean(r_ours < rb):.0%} of cells"))
    size = np.abs(dth)[:, None] + np.abs(db)[None, :]
    for metric, what in (("rmse_theta", "weight error"), ("rmse_eps", "ε̂_e error")):
        if metric in res[ours]:
            m = res[ours][metric]
            corr = _correlation(size.ravel(), m.ravel())
            claims.append(_claim(f"(v) Fig. 2.6: the proposed {what} grows with the uncertainty "
                                 "(positive correlation with |Δθ|+|Δb|)", None if corr is None else corr > 0,
                                 ("correlation undefined (fewer than 3 finite cells, or a constant |Δθ|+|Δb| or metric)"
                                  if corr is None else f"correlation {corr:.2f}") + f"; range {m.min():.3g}–{m.max():.3g}"))
    if "stack_lsq_residual" in res[ours] and np.any(np.isclose(dth, 0.0)) and np.any(np.isclose(db, 0.0)):
        i0, j0 = int(np.argmin(np.abs(dth))), int(np.argmin(np.abs(db)))
        resid = float(res[ours]["stack_lsq_residual"][i0, j0])
        theta_ls = np.asarray(res[ours]["stack_theta_ls"][i0, j0])
        claims.append(_claim("the nominal cell's stored stack is consistent with θ* (least-squares RMS residual <= 1e-8, θ_ls within 1e-6 of θ*)",
                             None if not np.isfinite(resid) else (resid <= 1e-8 and np.max(np.abs(theta_ls - np.asarray(scenario.plant['theta']))) <= 1e-6),
                             f"residual {resid:.3g}; θ_ls = {np.round(theta_ls, 8).tolist()} (pairing: {next(v for v in scenario.variants if v['label'] == ours).get('pairing', '—')})"))
    if "rmse_theta" in res[ours]:
        m = res[ours]["rmse_theta"]
        claims.append(_claim("(v) ... but stays in a small ball (weight RMSE < 0.25‖θ*‖ ≈ 0.354 in every cell; 'small' is our reading)",
                             np.all(m < 0.25 * np.sqrt(2)), f"max {m.max():.3g}"))
    return claims + _trajectory_cell_claims(scenario, output)


def _trajectory_cell_claims(scenario, output):
    """Theorem 1 on the sweep cell rerun with its trajectory (`[experiment] trajectory_cell`), and the rerun equal to the cell."""
    cell = output.get("trajectory_cell")
    if cell is None or cell["label"] not in output.get("trajectories", {}):
        return []
    from ._build import build_plant, perturb_plant

    plant_axes = {k: v for k, v in cell["point"].items() if "." not in k}  # the plant's axes (not controller. / disturbance.)
    plant = perturb_plant(scenario.plant, build_plant(scenario.plant), **plant_axes)
    where = " at the cell " + ", ".join(f"{k} = {v:+g}" for k, v in cell["point"].items())
    claims = [_theorem1_from_run(scenario, cell["label"], output["trajectories"][cell["label"]], theta_star=np.asarray(plant.theta),
                                 b_true=float(plant.b), where=where)]
    if cell["grid_index"] is not None:
        swept = float(np.asarray(output["results"][cell["label"]]["rmse"])[tuple(cell["grid_index"])])
        claims.append(_claim(f"'{cell['label']}'{where}: the rerun with its trajectory saved is the sweep's cell (RMSEx equal to 1e-9)",
                             abs(cell["rmse"] - swept) <= 1e-9 * max(1.0, abs(swept)), f"rerun {cell['rmse']:.12g}, sweep {swept:.12g}",
                             kind="construction"))
    return claims


def _correlation(x, y) -> float | None:
    """Pearson correlation of `x` and `y` over the cells where both are finite; None where it is undefined.

    Undefined: fewer than 3 such cells, or either constant there (`np.corrcoef` would warn and return NaN).
    """
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    finite = np.isfinite(x) & np.isfinite(y)
    x, y = x[finite], y[finite]
    if x.size < 3:
        return None
    dx, dy = x - x.mean(), y - y.mean()
    norm = np.sqrt(np.sum(dx * dx) * np.sum(dy * dy))
    return float(np.sum(dx * dy) / norm) if norm > 0 else None


@register_claims("e2.3-arclbf-push")
def _e2_3(scenario, output):
    import jax

    claims = []
    for label, traj in output["trajectories"].items():
        res = output["results"][label]
        ts = np.asarray(traj.ts)
        e = np.asarray(traj.diagnostics.tracking_error[:, 0])
        window = (ts >= 20.0) & (ts < 30.0)  # identified, before the push
        have = bool(window.sum() > 1)
        rmse_late = np.sqrt(np.mean(e[window] ** 2)) if have else float("nan")
        claims.append(_claim(f"'{label}': accurate tracking once identified (RMSEx over 20–30 s < 0.02 rad)",
                             rmse_late < 0.02 if have else None, f"RMSEx(20–30 s) = {rmse_late:.4f} rad, overall {float(res['rmse']):.4f}"))
        pushed = events_in_horizon(scenario)
        claims.append(_claim(f"'{label}': the velocity ZCBF holds through the push (Δv = 0 at the samples)",
                             float(res["barrier_violation"]) <= 1e-9 if pushed else None,
                             f"Δv = {float(res['barrier_violation']):.3g} rad/s" + ("" if pushed else "; no push inside the horizon")))
        rank = np.asarray(jax.vmap(lambda s: s.rank())(traj.discrete_states.stack))
        t4 = round(float(ts[np.argmax(rank >= 4)]), 2) if np.any(rank >= 4) else None
        W2 = np.asarray(traj.controller_states[1])
        drift = (np.max(np.abs(W2[window][-1] - W2[window][0])) / max(np.max(np.abs(W2[window][0])), 1e-9)) if have else float("nan")
        claims.append(_claim(f"'{label}': rank(H) reaches 4 and Ŵ settle (relative change of Ŵ2 over 20–30 s < 5 %)",
                             (t4 is not None and drift < 0.05) if have else None, f"rank 4 at t = {t4} s; relative Ŵ2 change {drift:.2%}"))
        v = np.asarray(traj.diagnostics.v_opt[:, 0])
        first = np.sqrt(np.mean(v[ts < 5.0] ** 2))
        settled = np.sqrt(np.mean(v[window] ** 2)) if have else float("nan")
        claims.append(_claim(f"'{label}': v_opt is minimised once the dynamics are identified (RMS over 20–30 s < 10 % of the first 5 s)",
                             settled < 0.1 * first if have else None, f"RMS v_opt {first:.3g} (0–5 s) vs {settled:.3g} (20–30 s)"))
        claims += _theorem2_from_run(scenario, label, traj, rank >= 4)
    return claims


def _theorem2_from_run(scenario, label, traj, full_rank):
    r"""Theorem 2 ((2.80)–(2.82)) on one QP-ARCLBF run.

    The ideal weights $W^*$ are not known for the NN; the final weights $\hat W(T)$ stand in for them (a proxy,
    said in the claim). The bounds of (2.78) are the run's maxima over $t \ge t_4$ (rank $\mathcal H = 4$):
    $Q_1$ along the trajectory, $Q_2$, $\bar\varepsilon_e$, $\bar\varepsilon_s$ over the stored points; $\bar D$ the largest
    push inside the horizon ($\Delta u = 0$: the QP keeps $|u^*| \le u_{max}$ and the plant does not saturate).
    """
    from ..certificates import rapid_exponential_clf
    from ..certificates._ultimate_bounds import arclbf_c1, arclbf_c2, arclbf_xi_radius

    v = _variant(scenario, label)
    title = f"'{label}': Theorem 2 (2.81): ‖ξ‖ enters and stays in B_ξ(‖W̃(t)‖) after rank(H) = 4"
    if v is None:
        return [_claim(title, None, "the run is not one of the scenario's variants: its gains are unknown")]
    ts = np.asarray(traj.ts)
    full_rank = np.asarray(full_rank, bool)
    if not np.any(full_rank):
        return [_claim(title, None, "rank(H) = 4 never reached: the theorem's hypothesis is not met in this run")]
    window = ts >= ts[np.argmax(full_rank)]
    clf = rapid_exponential_clf(np.asarray(v["Q"], float), v["gamma"])
    P_gamma = np.asarray(clf.P_gamma)
    W1, W2 = (np.asarray(w) for w in traj.controller_states)
    W1s, W2s = W1[-1], W2[-1]  # W* proxy
    dW1, dW2 = W1 - W1s, W2 - W2s
    w_err = np.sqrt(np.sum(dW1**2, axis=(1, 2)) + np.sum(dW2**2, axis=1))
    w_bound = float(np.sqrt(np.sum(W1s**2) + np.sum(W2s**2)))
    slope, b_in, b_h = v["slope"], v["bias_input"], v["bias_hidden"]

    def taylor_term(z, w1, dw2):
        """|W̃2ᵀ σ̇(Ŵ1ᵀz) W1*ᵀz| of (2.78), z (..., 4), weights broadcast over the leading axes."""
        s = 1.0 / (1.0 + np.exp(-slope * np.einsum("...i,...ih->...h", z, w1)))
        return np.abs(np.sum(dw2[..., 1:] * slope * s * (1 - s) * (z @ W1s), axis=-1))

    def network(z, w1, w2):
        s = 1.0 / (1.0 + np.exp(-slope * np.einsum("...i,...ih->...h", z, w1)))
        return w2[..., 0] * b_h + np.sum(w2[..., 1:] * s, axis=-1)

    xs, us = np.asarray(traj.xs), np.asarray(traj.us)[:, 0]
    z = np.stack([np.full_like(us, b_in), xs[:, 0], xs[:, 1], us], axis=1)
    q1 = float(np.max(taylor_term(z, W1, dW2)[window]))
    stack = traj.discrete_states.stack
    zs, targets, mask = np.asarray(stack.regressors)[:, :, 0, :], np.asarray(stack.targets)[:, :, 0], np.asarray(stack.mask)
    mask = mask & window[:, None]
    q2 = float(np.max(taylor_term(zs, W1[:, None], dW2[:, None])[mask]))
    eps_e = float(np.max(np.abs(network(zs, W1[:, None], W2[:, None]) - targets)[mask]))
    eps_s = float(np.max(np.abs(network(zs, W1s, W2s) - targets)[mask]))
    pushes = [abs(float(np.max(np.abs(d["magnitude"])))) for d in scenario.disturbances
              if d["type"] == "push" and d["start"] < ts[-1]]
    d_bar = max(pushes, default=0.0)
    alpha5 = v["robust_gain"] - q1 - d_bar
    m = int(v["capacity"])
    c2 = float(arclbf_c2(np.full(m, eps_e), q2, np.full(m, eps_s)))
    norm_PB = float(np.linalg.norm(P_gamma @ np.array([0.0, 1.0])))
    lam_P = float(np.linalg.eigvalsh(P_gamma)[0])
    c1 = np.asarray(arclbf_c1(v["eta_e"], w_bound, w_err, alpha5, norm_PB))
    radius = np.asarray(arclbf_xi_radius(float(clf.alpha3), v["gamma"], lam_P, c1, c2))
    xi_norm = np.linalg.norm(_error_state(traj), axis=1)
    held, detail = enters_and_stays(ts[window], xi_norm[window], radius[window])
    etas = (v["eta_a1"], v["eta_b1"], v["eta_a2"], v["eta_b2"])
    hyp = [f"η_a1 = η_b1 and η_a2 = η_b2: {'yes' if etas[0] == etas[1] and etas[2] == etas[3] else 'NO (η_a1, η_b1, η_a2, η_b2 = ' + ', '.join(f'{e:g}' for e in etas) + '; spec §9 item 18)'}",
           f"K_r = α5 + Q1 + D̄ with α5 > 0: {'yes' if alpha5 > 0 else 'NO'} (α5 = {alpha5:.3g})"]
    claims = [_claim(title, held,
                     f"{detail}; B_ξ over t >= t_4 {float(np.min(radius[window])):.3g}..{float(np.max(radius[window])):.3g}, "
                     f"max ‖ξ‖ there {float(np.max(xi_norm[window])):.3g}; constants estimated from the run (the thesis gives none): "
                     f"W* := Ŵ(T) (proxy; W̄* = {w_bound:.3g}), Q1 = {q1:.3g}, Q2 = {q2:.3g}, ε̄_e = {eps_e:.3g}, ε̄_s = {eps_s:.3g}, "
                     f"D̄ = {d_bar:g} (largest push), m = {m}, C2 = {c2:.3g}, ‖P_γB‖ = {norm_PB:.3g}; hypotheses: " + "; ".join(hyp))]
    claims.append(_claim(f"'{label}': Theorem 2 (2.81): ‖W̃‖ enters and stays in B_W̃", None,
                         "W* is unknown for the NN, and with the proxy W* := Ŵ(T) ‖W̃(T)‖ = 0 by construction, so the check would "
                         "decide nothing; note (2.81) prints the denominator ηe‖ξ‖, the larger root of (2.80) in ‖W̃‖ has 2ηe‖ξ‖"))
    return claims


def _strictly_below(a, b, rtol: float = 1e-9):
    """a < b by more than round-off: two saturated peaks of 2 and 2 + 4e-16 are a tie, not "lower"."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return a < b - rtol * np.maximum(np.abs(a), np.abs(b))


@register_claims("e2.4-dbeta-grid")
def _e2_4(scenario, output):
    axes = output["axes"]
    res = output["results"]
    labels = list(res)
    ours = _find(labels, "ARCLBF")
    d_values = np.asarray(axes["disturbance.0.magnitude"])
    if not events_in_horizon(scenario):  # every claim below is about the response to the push
        return [_claim("E2.4 (a)-(d): the d × β comparison through the push", None, "no push inside the horizon")]
    claims = []
    dv = res[ours]["barrier_violation"]
    claims.append(_claim("(a) the proposed Δv is unchanged and consistent across β and d (range <= 0.02 rad/s)",
                         dv.max() - dv.min() <= 0.02, f"Δv range {dv.min():.3g}–{dv.max():.3g} rad/s"))
    for base in (l for l in labels if l != ours):
        bv = res[base]["barrier_violation"]
        grows_d = _mostly_increasing(bv.T) if len(d_values) > 1 else None  # along d for each β
        shrinks_b = _mostly_increasing(-bv) if bv.shape[1] > 1 else None  # along β for each d
        claims.append(_claim(f"(a) the baseline '{base}' Δv grows with d and shrinks as β grows",
                             None if grows_d is None or shrinks_b is None else (grows_d >= 0.5 and shrinks_b >= 0.5),
                             f"Δv range {bv.min():.3g}–{bv.max():.3g}; increasing along d in {grows_d if grows_d is None else f'{grows_d:.0%}'}, "
                             f"decreasing along β in {shrinks_b if shrinks_b is None else f'{shrinks_b:.0%}'} of the steps (ties count as not)"))
        for metric, tag in (("rmse", "(b) RMSEx"), ("rms_u", "(c) RMSu"), ("peak_u", "(d) peak |u|")):
            a, b = res[ours][metric], res[base][metric]
            lower = _strictly_below(a, b)
            claims.append(_claim(f"{tag}: the proposed is below '{base}' at every (d, β)", np.all(lower),
                                 f"lower in {np.mean(lower):.0%} of cells (ties within 1e-9 relative, e.g. both saturated, are not lower); proposed {a.min():.3g}–{a.max():.3g}, baseline {b.min():.3g}–{b.max():.3g}"))
        claims.append(_claim(f"conclusion vs '{base}': lower Δv, RMSEx, RMSu and peak |u| for every β and d",
                             all(np.all(res[ours][m] <= res[base][m] - (0 if m != 'barrier_violation' else -1e-12)) for m in ("rmse", "rms_u", "peak_u"))
                             and np.all(dv <= bv + 1e-12), "all four metrics at every cell"))
    return claims
