"""Fig. 3.2: the quasi-static equilibria (3.64)–(3.65) of the foot-leg from Newton on the plant's own Phi_u."""

import jax.numpy as jnp
import numpy as np

from qpclbf_jax.experiments._ch3 import foot_leg_stabilisation_range, quasi_static_claims
from qpclbf_jax.plants._foot_leg import FootLeg


def _printed_364(plant, alpha, y, theta):
    """The two printed equations (3.64), written out by hand (no plant method)."""
    m_f, m_l, l_cm, d, k, g = (float(getattr(plant, n)) for n in ("m_f", "m_l", "l_cm", "delta", "k", "g"))
    return g * (m_f + m_l) + 2 * k * y, k * d**2 * np.sin(2 * theta) - g * l_cm * m_l * np.sin(theta + alpha)


def _bisection_root(plant, alpha):
    """Brute force: bisection of the second (3.64) equation on the stable bracket [-pi/4, pi/4] (sin 2theta monotone)."""
    lo, hi = -np.pi / 4, np.pi / 4
    f = lambda th: _printed_364(plant, alpha, 0.0, th)[1]
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if f(lo) * f(mid) > 0 else (lo, mid)
    return 0.5 * (lo + hi)


def test_qse_solves_364_and_matches_an_independent_root():
    stiff = FootLeg(k=1.05 * 5850.0)
    for plant in (FootLeg(), stiff):  # same pytree structure: one compile
        q = foot_leg_stabilisation_range(plant)
        r_y, r_theta = _printed_364(plant, q["alpha"], q["y_e"], q["theta_e"])
        assert np.max(np.abs(r_y)) < 1e-8 and np.max(np.abs(r_theta)) < 1e-8
        for a in (-0.25, 0.1, 0.175, 0.3):
            i = int(np.argmin(np.abs(q["alpha"] - a)))
            assert abs(q["theta_e"][i] - _bisection_root(plant, q["alpha"][i])) < 1e-10
        # (3.65) at the roots and the closed-form range end (spec §7.1), independently of the grid crossing.
        k, d = float(plant.k), float(plant.delta)
        np.testing.assert_allclose(q["F_sre"], -k * (q["y_e"] - d * np.sin(q["theta_e"])), rtol=1e-12, atol=1e-9)
        alpha_star = float(plant.stabilisation_range())
        assert abs(q["alpha_high"] - alpha_star) < 1e-4 and abs(q["alpha_low"] + alpha_star) < 1e-4
    # The spec's table (§7.1, computed there by its own root finding): alpha_0 = 0.175 -> theta_e 0.1051, F 309.09 / 63.69 N.
    q = foot_leg_stabilisation_range(FootLeg())
    i = int(np.argmin(np.abs(q["alpha"] - 0.175)))
    assert abs(q["theta_e"][i] - 0.1051) < 1e-4 and abs(q["F_sre"][i] - 309.09) < 0.01 and abs(q["F_sle"][i] - 63.69) < 0.01


def test_qse_claims_fail_when_the_range_is_not_the_thesis():
    soft = foot_leg_stabilisation_range(FootLeg(k=0.9 * 5850.0))  # a softer ground shrinks the range below 0.27
    out = {"quasi_static": {"alpha_low": soft["alpha_low"], "alpha_high": soft["alpha_high"], "reference_amplitude": 0.26,
                            "closed_form_alpha_star": 0.0, "max_residual": 0.0, "min_stiffness": 1.0}}
    held = [c["held"] for c in quasi_static_claims(None, out, "t")]
    assert held == [False, False, True]
    assert float(jnp.abs(soft["alpha_high"])) < 0.265
