"""Measurement noise drawn at the sample from a counter-based key: white, held over the period, horizon-free memory.

`GaussianNoise` draws the sample of period k from `fold_in(key, k)`; `simulate` evaluates it once per control
sample and holds it over the solver stages. These tests check the draws' statistics, the hold, that a Monte Carlo
driven by them is equal in distribution to one driven by a table of i.i.d. normals (the earlier `TabulatedNoise`
model) and repeats bit for bit from its seed, and that nothing of the horizon's size is carried per member.
"""

import pytest

import math

import equinox as eqx
import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import scipy.stats

from qpclbf_jax.certificates import rapid_exponential_clf
from qpclbf_jax.controllers import QPARCLF, AbstractController, Diagnostics
from qpclbf_jax.plants import InvertedPendulum
from qpclbf_jax.sim import AbstractDisturbance, GaussianNoise, SinusoidReference, simulate
from qpclbf_jax.sweep import monte_carlo

DT = 1e-3


class _TableNoise(AbstractDisturbance):
    """Reference model: one table of i.i.d. σ N(0, I) rows per member, row k held on [kT, (k+1)T)."""

    samples: jax.Array
    period: float = eqx.field(static=True)

    def __call__(self, t):
        index = jnp.clip(jnp.floor(t / self.period + 1e-9).astype(jnp.int32), 0, self.samples.shape[0] - 1)
        return self.samples[index]


def test_gaussian_noise_is_white_with_the_stated_std():
    std, num = jnp.array([0.5, 2.0]), 20_000
    noise = GaussianNoise(jax.random.PRNGKey(1), std, DT)
    ts = DT * jnp.arange(num)
    z = np.asarray(jax.vmap(noise)(ts)) / np.asarray(std)  # N(0, 1) per channel if the draws are right
    # Tolerances from the sample size: 4 standard errors (mean: 1/√K, std: 1/√(2K), correlations: 1/√K).
    assert np.all(np.abs(z.mean(axis=0)) < 4 / math.sqrt(num)), z.mean(axis=0)
    assert np.all(np.abs(z.std(axis=0) - 1) < 4 / math.sqrt(2 * num)), z.std(axis=0)
    lag1 = [np.corrcoef(z[:-1, i], z[1:, i])[0, 1] for i in range(2)]
    assert np.all(np.abs(lag1) < 4 / math.sqrt(num)), lag1
    assert abs(np.corrcoef(z[:, 0], z[:, 1])[0, 1]) < 4 / math.sqrt(num)
    # Held within a period (the boundary guard puts t = kT in period k), new at the next one.
    k = 123
    inside = jax.vmap(noise)(jnp.array([k * DT, (k + 0.5) * DT, (k + 0.999) * DT]))
    np.testing.assert_array_equal(inside, np.repeat(np.asarray(noise(jnp.asarray(k * DT)))[None], 3, axis=0))
    assert not np.any(np.asarray(noise(jnp.asarray((k + 1) * DT))) == np.asarray(inside[0]))
    # Another key, other draws.
    other = GaussianNoise(jax.random.PRNGKey(2), std, DT)
    assert abs(np.corrcoef(z[:, 0], np.asarray(jax.vmap(other)(ts))[:, 0])[0, 1]) < 4 / math.sqrt(num)


class _Integrator(AbstractController):
    """u = 0; its continuous state integrates the measured state; the tracking error reports x_meas[0]."""

    def init(self, t0, x0):
        return jnp.zeros(2), ()

    def sample(self, t, x, continuous, discrete):
        z = jnp.zeros(1)
        diag = Diagnostics(x[:1], x[1:], jnp.sum(x), z, z[0], jnp.asarray(0), jnp.zeros((0,)), jnp.ones(1))
        return jnp.zeros(1), discrete, diag

    def rate(self, t, x, u, continuous, discrete):
        return x


def test_noise_is_drawn_at_the_sample_and_held_over_the_solver_stages():
    # The plant rests at x = 0 (u = 0), so x_meas = n(t): the controller reads n(t_k) at sample k, and its
    # state grows by exactly n(t_k) dt over period k (RK4 integrates a constant exactly). Evaluating the noise
    # at each stage instead would put n(t_{k+1}) in RK4's last stage: increments (5 n_k + n_{k+1}) dt / 6.
    noise = GaussianNoise(jax.random.PRNGKey(4), jnp.array([0.3, 0.5]), DT)
    traj = simulate(InvertedPendulum(), _Integrator(), jnp.zeros(2), t_final=0.2, dt=DT, measurement_noise=noise)
    n = np.asarray(jax.vmap(noise)(DT * jnp.arange(200)))
    np.testing.assert_array_equal(np.asarray(traj.diagnostics.tracking_error[:, 0]), n[:, 0])
    increments = np.diff(np.concatenate([np.asarray(traj.controller_states), np.asarray(traj.final_controller_state[0])[None]]), axis=0)
    np.testing.assert_allclose(increments, n * DT, rtol=1e-12, atol=1e-18)
    np.testing.assert_array_equal(np.asarray(traj.final_x), 0.0)  # the noise never reaches the plant


STD = jnp.array([2e-2, 2e-1])  # large enough that the noise, not round-off, sets the statistics below
T_FINAL = 1.0
STEPS = int(round(T_FINAL / DT))
CONTROLLER = QPARCLF(reference=SinusoidReference(0.5, 1.0), model=InvertedPendulum(),
                     clf=rapid_exponential_clf(jnp.eye(2), 2.0), robust_gain=1.2, slack_weight=100.0, u_max=3.0,
                     eta_a=1.0, eta_b=1.0, theta0=jnp.array([1.0, -1.0]))
PLANT = InvertedPendulum().perturbed(0.3, -0.2)


def _noisy_member(key, tabulated=False, t_final=T_FINAL):
    """One member whose only randomness is the measurement noise (same plant and x(0) for every member)."""
    steps = int(round(t_final / DT))
    if tabulated:
        noise = _TableNoise(STD[None] * jax.random.normal(key, (steps, 2), dtype=STD.dtype), DT)
    else:
        noise = GaussianNoise(key, STD, DT)
    traj = simulate(PLANT, CONTROLLER, jnp.array([0.05, 0.0]), t_final=t_final, dt=DT, measurement_noise=noise,
                    save_every=steps)
    theta_hat = traj.final_controller_state[0]
    theta_hat = theta_hat.theta_hat if hasattr(theta_hat, "theta_hat") else theta_hat
    return {"final_error": traj.final_x[0] - CONTROLLER.reference.value(jnp.asarray(t_final))[0],
            "rmse": traj.metrics.rmse[0], "theta_hat_0": jnp.ravel(theta_hat)[0]}


@pytest.mark.slow  # slow: ~30 s; the per-sample hold and the key schedule are checked in the fast tests above
def test_monte_carlo_with_counter_based_noise_equals_the_tabulated_one_in_distribution():
    # N members each, from independent keys. Two-sample KS at level 1e-3 per statistic, and mean and std within
    # 4 standard errors of their difference (std's standard error from the normal approximation, σ/√(2N)).
    num = 300
    counter = monte_carlo(_noisy_member, jax.random.PRNGKey(10), num).outputs
    table = monte_carlo(lambda k: _noisy_member(k, tabulated=True), jax.random.PRNGKey(11), num).outputs
    for name in counter:
        a, b = np.asarray(counter[name]), np.asarray(table[name])
        assert np.all(np.isfinite(a)) and np.all(np.isfinite(b)), name
        assert np.std(a) > 0 and np.std(b) > 0, name
        assert scipy.stats.ks_2samp(a, b).pvalue > 1e-3, (name, scipy.stats.ks_2samp(a, b))
        se_mean = math.sqrt((a.var() + b.var()) / num)
        assert abs(a.mean() - b.mean()) < 4 * se_mean, (name, a.mean(), b.mean(), se_mean)
        se_std = math.sqrt((a.var() + b.var()) / (2 * num))
        assert abs(a.std() - b.std()) < 4 * se_std, (name, a.std(), b.std(), se_std)
    # The noise sets these statistics: the same members without noise are all one run.
    quiet = simulate(PLANT, CONTROLLER, jnp.array([0.05, 0.0]), t_final=T_FINAL, dt=DT, save_every=STEPS)
    assert np.std(np.asarray(counter["rmse"])) > 1e-3 * float(quiet.metrics.rmse[0])
    # Seeded: the same root key gives the same members, bit for bit, whatever the chunking.
    again = monte_carlo(_noisy_member, jax.random.PRNGKey(10), num, chunk_size=128).outputs
    for name in counter:
        np.testing.assert_array_equal(np.asarray(again[name]), np.asarray(counter[name]))


def _float_shapes(jaxpr, out):
    for eqn in jaxpr.eqns:
        for var in eqn.outvars:
            aval = getattr(var, "aval", None)
            if aval is not None and hasattr(aval, "shape") and jnp.issubdtype(aval.dtype, jnp.floating):
                out.add(tuple(aval.shape))
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            _float_shapes(sub, out)
    return out


def test_no_float_array_of_the_horizons_size_in_a_30_s_monte_carlo():
    # 30 s at 1 kHz: a per-member table would be f64[members, 30000, 2]. Only the scan's integer step counter
    # may be horizon-sized; every floating intermediate is at most members x (state, controller) sized.
    t_final, members = 30.0, 4
    steps = int(round(t_final / DT))
    keys = jax.random.split(jax.random.PRNGKey(0), members)
    jaxpr = jax.make_jaxpr(jax.vmap(lambda k: _noisy_member(k, t_final=t_final)))(keys)
    shapes = _float_shapes(jaxpr.jaxpr, set())
    largest = max(max(s, default=1) for s in shapes)
    assert largest < steps // 10, sorted(s for s in shapes if max(s, default=1) >= steps // 10)
    # ... and the check sees a table when there is one.
    tabulated = jax.make_jaxpr(jax.vmap(lambda k: _noisy_member(k, tabulated=True, t_final=t_final)))(keys)
    assert (members, steps, 2) in _float_shapes(tabulated.jaxpr, set())
