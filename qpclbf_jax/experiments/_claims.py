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
    return {"claim": text, "held": bool(held), "detail": detail}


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


@register_claims("e2.2-baseline-surface")
def _e2_2_baseline(scenario, output):
    axes = output["axes"]
    dth, db = np.asarray(axes["delta_theta"]), np.asarray(axes["delta_b"])
    res = output["results"]
    claims = []
    labels = list(res)
    plain = next((l for l in labels if "Kr=0" in l), labels[0])
    robust = next((l for l in labels if l != plain), None)
    i0, j0 = int(np.argmin(np.abs(dth))), int(np.argmin(np.abs(db)))
    for label in labels:
        r = res[label]["rmse"][i0, j0]
        claims.append(_claim(f"'{label}' tracks the nominal plant (RMSEx < 0.05 rad at Δθ = Δb = 0)", r < 0.05,
                             f"RMSEx(0, 0) = {r:.4g} rad"))
    lost = res[plain]["rmse"] > 1.0
    claims.append(_claim(f"spec §7.7 (non-normative): the K_r = 0 baseline '{plain}' leaves the reference (RMSEx > 1 rad) in about half the cells",
                         0.25 <= lost.mean() <= 0.75, f"{int(lost.sum())} of {lost.size} cells lost"))
    if robust is not None:
        rr = res[robust]["rmse"]
        claims.append(_claim(f"spec §7.7 (non-normative): the robust baseline '{robust}' stays bounded (RMSEx < 2 rad in every cell)",
                             np.all(rr < 2.0), f"RMSEx range {rr.min():.3g}–{rr.max():.3g} rad"))
        iw, jw = np.unravel_index(np.argmax(rr), rr.shape)
        claims.append(_claim(f"spec §7.7 (non-normative): '{robust}' is worst at Δθ = +0.5, Δb = −0.5",
                             np.isclose(dth[iw], 0.5) and np.isclose(db[jw], -0.5),
                             f"worst cell Δθ = {dth[iw]:+.1f}, Δb = {db[jw]:+.1f} (RMSEx {rr[iw, jw]:.3g})"))
        better = np.mean(rr <= res[plain]["rmse"] + 1e-9)
        claims.append(_claim(f"a robust term K_r|L_GV| never hurts tracking: '{robust}' RMSEx <= '{plain}' RMSEx in every cell",
                             better == 1.0, f"{better:.0%} of cells"))
    return claims
