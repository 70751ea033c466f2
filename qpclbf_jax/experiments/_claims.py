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
    return claims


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
    return claims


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
            claims.append(_claim(f"{tag}: the proposed is below '{base}' at every (d, β)", np.all(a < b),
                                 f"lower in {np.mean(a < b):.0%} of cells; proposed {a.min():.3g}–{a.max():.3g}, baseline {b.min():.3g}–{b.max():.3g}"))
        claims.append(_claim(f"conclusion vs '{base}': lower Δv, RMSEx, RMSu and peak |u| for every β and d",
                             all(np.all(res[ours][m] <= res[base][m] - (0 if m != 'barrier_violation' else -1e-12)) for m in ("rmse", "rms_u", "peak_u"))
                             and np.all(dv <= bv + 1e-12), "all four metrics at every cell"))
    return claims
