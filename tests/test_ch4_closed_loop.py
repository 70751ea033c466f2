"""Chapter 4 closed loops: the generated backstepping for n = 2 and n = 3, Theorem 5, the projection bound, gradients, RBF-CL.

Each test shares one compiled `simulate` between its runs (same static structure, different traced leaves).
"""

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

from qpclbf_jax.controllers._backstepping import BacksteppingTVRQP, StrictFeedbackModel, random_networks
from qpclbf_jax.estimators import KinematicKalmanFilter
from qpclbf_jax.experiments._ch4 import ScaledDisturbance, true_lumps
from qpclbf_jax.plants._flexible_joint import DoubleFlexibleJoint, FlexibleJoint
from qpclbf_jax.sim import SinusoidDisturbance, SinusoidReference, simulate


def _controller(plant, gains, networks=None, **kw):
    m = 2 * plant.num_dof
    return BacksteppingTVRQP(
        reference=SinusoidReference(jnp.pi / 4, 2.0),
        model=StrictFeedbackModel(plant),
        networks=networks,
        estimator=KinematicKalmanFilter(1e-3, 100.0, 1e-4, 1e-3, lag=1),
        gains=jnp.full(m - 1, gains),
        clf_rate=2 * gains,
        widths=jnp.ones(m),
        gain_rates=jnp.full(m, 5.0),
        gain_leakage=jnp.full(m, 0.01),
        **kw,
    )


def _disturbance(scale):
    # d1 = 3 + 3 sin 8t, d2 = 3 + 5 sin 5t (§4.7), times `scale` (0: the disturbance-free run, same compiled loop).
    return ScaledDisturbance(
        SinusoidDisturbance(jnp.array([3.0, 5.0]), jnp.array([8.0, 5.0]), offset=jnp.array([3.0, 3.0])), jnp.asarray(scale)
    )


def _decays_exponentially(ts, errors, t_a, t_b, factor):
    """|e_i| over [t_b - 0.2, t_b] is `factor` times smaller than over [t_a, t_a + 0.2], for every i."""
    early = np.max(np.abs(errors[(ts >= t_a) & (ts <= t_a + 0.2)]), axis=0)
    late = np.max(np.abs(errors[(ts >= t_b - 0.2) & (ts <= t_b)]), axis=0)
    return late, early, bool(np.all(late <= early / factor))


def test_flexible_joint_exponential_decay_safety_and_gain_bound():
    """n = 2: (a) exact model, no disturbance: every e_i decays exponentially (Theorem 6, d = 0, f_un = 0);
    (b) 40 % parameter error and the §4.7 disturbances with K = 15: h1, h2 >= -1e-6 (Theorem 5) and k_ri <= bound."""
    plant = FlexibleJoint()
    x0 = jnp.array([0.2, 0.2, 0.0, 0.0])
    ctrl = _controller(plant, 20.0, enforce_barriers=True)

    def run(nominal, scale):
        c = eqx.tree_at(lambda k: k.model.plant, ctrl, nominal)
        return simulate(plant, c, x0, t_final=4.0, dt=1e-3, disturbance=_disturbance(scale), save_every=5)

    exact = run(plant, 0.0)
    ts, E = np.asarray(exact.ts), np.asarray(exact.discrete_states.errors)
    late, early, ok = _decays_exponentially(ts, E, 0.3, 4.0, 8.0)  # ZOH: a sampling floor ~1e-3 on e_4
    assert ok, (early, late)
    assert float(np.abs(E[-1, 0])) < 1e-5
    assert not bool(exact.diverged)

    disturbed = run(plant.scaled(1 / 1.4), 1.0)
    h = np.asarray(disturbed.diagnostics.barrier)
    assert float(h.min()) >= -1e-6
    assert float(disturbed.metrics.barrier_violation) <= 1e-6
    kr = np.asarray(disturbed.discrete_states.theta.robust_gains)
    assert float(kr.max()) <= float(ctrl.gain_ultimate_bound) * (1 + 1e-12)
    assert float(kr.min()) >= 0.0
    # bounded errors (eDES): tracking stays within a few tenths of a radian despite d and the 40 % model error
    assert float(np.max(np.abs(np.asarray(disturbed.discrete_states.errors)[ts > 1.0, 0]))) < 0.3


@pytest.mark.slow  # the 5-deep nested JVPs take minutes to compile on a 2-core CPU
def test_three_dof_chain_closes_the_loop():
    """n = 3 (6-step backstepping, 5-deep nested JVPs): bounded with a model error, exponential decay with the exact model."""
    plant = DoubleFlexibleJoint()
    x0 = jnp.array([0.2, 0.2, 0.2, 0.0, 0.0, 0.0])
    ctrl = _controller(plant, 5.0, enforce_barriers=False, u_max=1e6)
    exact = simulate(plant, ctrl, x0, t_final=4.0, dt=1e-3, save_every=5)
    ts, E = np.asarray(exact.ts), np.asarray(exact.discrete_states.errors)
    assert E.shape[1] == 6
    assert not bool(exact.diverged)
    late, early, ok = _decays_exponentially(ts, E, 1.5, 4.0, 20.0)
    assert ok, (early, late)
    kr = np.asarray(exact.discrete_states.theta.robust_gains)
    assert float(kr.max()) <= float(ctrl.gain_ultimate_bound) * (1 + 1e-12)


@pytest.mark.slow
def test_gradient_wrt_gains_kb0_rho_matches_finite_differences():
    """d/d(k_i, Kb0, rho) of a tracking + safety cost through the whole closed loop (nested JVPs, QP core) vs central FD."""
    plant = FlexibleJoint()
    x0 = jnp.array([1.0, 1.15, 0.0, 2.0])  # the motor heads for the bound at once: the barrier rows are active
    base = _controller(plant, 10.0, enforce_barriers=True)

    def cost(params):
        gains, Kb0, rho = params
        c = eqx.tree_at(lambda k: (k.gains, k.Kb0, k.rho), base, (gains, Kb0, rho))
        tr = simulate(plant, c, x0, t_final=0.3, dt=1e-3, disturbance=_disturbance(0.5), save_every=1)
        h = tr.diagnostics.barrier
        return jnp.mean(tr.diagnostics.tracking_error[:, 0] ** 2) + jnp.mean(jnp.exp(-h / 0.05))

    params = (jnp.array([10.0, 10.0, 10.0]), jnp.asarray(2.0), jnp.asarray(0.05))
    grad = jax.grad(cost)(params)
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    g_flat = jax.flatten_util.ravel_pytree(grad)[0]
    f = jax.jit(lambda p: cost(unravel(p)))
    for i in range(flat.shape[0]):
        h = 1e-5 * max(1.0, abs(float(flat[i])))
        fd = (f(flat.at[i].add(h)) - f(flat.at[i].add(-h))) / (2 * h)
        assert float(g_flat[i]) == pytest.approx(float(fd), rel=2e-3, abs=1e-8), (i, g_flat, fd)
    assert float(jnp.abs(g_flat[3])) > 0 and float(jnp.abs(g_flat[4])) > 0  # the barrier terms do act


@pytest.mark.slow
def test_rbf_estimates_of_the_unknown_functions_improve():
    """40 % model error, no disturbance: the RBF-CL estimate error of f_un (steps 2..4) shrinks over the run."""
    plant = FlexibleJoint()
    x0 = jnp.array([0.05, 0.05, 0.0, 0.0])
    nets = random_networks(jax.random.PRNGKey(0), 2, 25, [1.2, 3.0, 1.26, 6.0])
    ctrl = _controller(plant.scaled(1 / 1.4), 20.0, networks=nets, enforce_barriers=False)
    tr = simulate(plant, ctrl, x0, t_final=6.0, dt=1e-3, save_every=10)
    lumps = np.asarray(true_lumps(ctrl, plant, None, tr))
    est = np.asarray(tr.discrete_states.estimates)
    err = np.abs(est - lumps)
    first, last = np.sqrt(np.mean(err[50:150] ** 2, axis=0)), np.sqrt(np.mean(err[-100:] ** 2, axis=0))
    assert np.all(last < first), (first, last)
