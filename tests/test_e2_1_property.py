r"""E2.1 (QP-ARCLF on the nominal pendulum) checked by a property of the CL law, not by pinned numbers.

The CL law (2.41)–(2.42) with the stack held reads, since the targets are $\hat f_i = \theta^{*T}\Phi_i + O(\Delta t)$,

$$\dot{\tilde\theta} = -\eta_b H\tilde\theta - \eta_a\Phi(x)\,\xi^TP_\gamma G + O(\Delta t),\qquad
  H = \sum_i\Phi_i\Phi_i^T = ZZ^T.$$

Once $\mathrm{rank}\,Z = r$ (Theorem 1's condition) and the tracking error is small, $\tilde\theta$ therefore decays at least at
$\eta_b\lambda_{\min}(H) = \eta_b\sigma_{\min}(Z)^2$, and — because it aligns with the slowest eigenvector — at about that rate.
The test measures $-\tfrac{d}{dt}\ln\lVert\tilde\theta\rVert$ along the library's closed loop and compares it with
$\eta_b\lambda_{\min}(H(t))$
computed here from the stored regressors. It replaces nothing: `test_e2_1_parameters_converge_and_rmse_matches_spec_prototype`
(which pins the spec prototype's RMSE) is kept.
"""

import jax.numpy as jnp
import numpy as np
import pytest

from qpclbf_jax.certificates import rapid_exponential_clf
from qpclbf_jax.controllers import QPARCLF
from qpclbf_jax.plants import InvertedPendulum
from qpclbf_jax.sim import SinusoidReference, simulate

THETA_STAR = np.array([1.0, -1.0])
ETA_A, ETA_B = 1.0, 1.0


@pytest.fixture(scope="module")
def run():
    # E2.1 as stated (§2.4.1 A) and the scenario's proposals:
    # γ = 2, u_max = 3, l = 100, η_a = η_b = 1, m = 5, K_r = 1.2, θ̂(0) = 0.
    ctrl = QPARCLF(reference=SinusoidReference(0.5, 1.0), model=InvertedPendulum(), clf=rapid_exponential_clf(jnp.eye(2), 2.0),
                   robust_gain=1.2, slack_weight=100.0, u_max=3.0, eta_a=ETA_A, eta_b=ETA_B, theta0=jnp.zeros(2))
    traj = simulate(InvertedPendulum(), ctrl, jnp.zeros(2), t_final=10.0, dt=1e-3, save_every=10)
    assert not bool(traj.diverged)
    ts = np.asarray(traj.ts)
    err = np.linalg.norm(np.asarray(traj.controller_states) - THETA_STAR, axis=1)
    stack = traj.discrete_states.stack
    Z = np.asarray(stack.regressors)[:, :, 0, :] * np.asarray(stack.mask)[:, :, None]  # (t, m, r)
    lam = np.linalg.eigvalsh(np.einsum("tmr,tms->trs", Z, Z))
    xi = np.hypot(np.asarray(traj.diagnostics.tracking_error[:, 0]), np.asarray(traj.diagnostics.tracking_error_rate[:, 0]))
    return ts, err, lam[:, 0], lam[:, -1], xi


def test_stack_reaches_full_rank_early(run):
    ts, _, lam_min, _, _ = run
    full = lam_min > 1e-8
    assert full.any() and ts[np.argmax(full)] < 1.0  # measured: rank(Z) = 2 at 0.54 s
    assert np.all(full[np.argmax(full):])  # the σ_min-maximising replacement never loses rank


def test_estimate_error_decays_at_the_rate_of_the_stack_sigma_min(run):
    ts, err, lam_min, lam_max, xi = run
    rate = -np.gradient(np.log(err), ts)
    # Where the law's premise holds: full stack whose H has not changed for 0.5 s (θ̃ re-aligns with the slow
    # eigenvector after a replacement) and a small tracking error (the instantaneous term is O(|ξ|)).
    hold = int(round(0.5 / (ts[1] - ts[0])))
    steady = np.array([i >= hold and np.ptp(lam_min[i - hold:i + 1]) <= 1e-3 * lam_min[i] for i in range(ts.size)])
    qualifying = steady & (lam_min > 1e-8) & (xi < 0.03)
    assert qualifying.sum() * (ts[1] - ts[0]) > 2.0, qualifying.sum()  # measured: 4.0 s of the 10 s, from 4.2 s on
    lo, hi = ETA_B * lam_min[qualifying], ETA_B * lam_max[qualifying]
    # d/dt ½|θ̃|² = −η_b θ̃ᵀHθ̃ + O(|ξ|) brackets the rate between η_b λmin(H) and η_b λmax(H).
    # Measured: rate/(η_b λmin) 1.01–1.44 and rate/(η_b λmax) <= 0.99, with λmax/λmin = 1.13–1.78.
    assert np.min(rate[qualifying] / lo) > 0.95, np.min(rate[qualifying] / lo)
    assert np.max(rate[qualifying] / hi) < 1.05, np.max(rate[qualifying] / hi)
    # Aligned with the slowest eigenvector over the last 1.5 s: the rate is η_b λmin(H) itself.
    aligned = rate[qualifying][-150:].mean() / lo[-150:].mean()
    assert abs(aligned - 1) < 0.12, aligned
    # Integrated over the qualifying samples: |θ̃| falls by a factor between exp(η_b ∫λmin) and exp(η_b ∫λmax).
    dt = ts[1] - ts[0]
    measured = np.sum(rate[qualifying]) * dt
    assert 0.95 * np.sum(lo) * dt < measured < 1.05 * np.sum(hi) * dt, (measured, np.sum(lo) * dt, np.sum(hi) * dt)
