"""Claims tables: the thesis's (and the spec's) statements evaluated as held / not held on our numbers.

Each scenario may register a function `(scenario, output) -> list[claim]`; a claim is a dict with
`claim` (the statement and its source), `held` (bool) and `detail` (the numbers behind the verdict).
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


def _claim(text, held, detail):
    """`held` is True/False, or None when the run cannot decide it (e.g. too few grid points)."""
    return {"claim": text, "held": None if held is None else bool(held), "detail": detail}


def _input_bound_claims(scenario, output):
    claims = []
    for variant in scenario.variants:
        res = output["results"][variant["label"]]
        peak = float(np.nanmax(res["peak_u"]))
        claims.append(_claim(f"'{variant['label']}': |u| <= u_max = {variant['u_max']} at every sample (QP (2.40) control-bound rows, spec §4.1)",
                             peak <= variant["u_max"] * (1 + 1e-9), f"max peak |u| = {peak:.6g}"))
    return claims


def evaluate_claims(scenario, output) -> list[dict]:
    """Generic bounds every scenario must satisfy, then the scenario's registered claims."""
    claims = _input_bound_claims(scenario, output)
    for variant in scenario.variants:
        res = output["results"][variant["label"]]
        diverged = int(np.sum(res["diverged"]))
        claims.append(_claim(f"'{variant['label']}': no run diverged numerically (non-finite or |x| > bound)",
                             diverged == 0, f"{diverged} diverged run(s)"))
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
