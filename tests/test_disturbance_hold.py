"""Plant disturbances in `simulate`: a stochastic one is drawn at the sample and held over the solver stages, a
deterministic one is evaluated at the stage times.

The plant is the pendulum with θ = 0 and u = 0 (a double integrator driven by d), so over period k the velocity
grows by exactly ∫ d dt as RK4 weighs it: d_k Δt for a held d_k; (d(t_k) + 2 d(t_k + Δt/2)·2 + d(t_{k+1})) Δt / 6
for a d read at the stages.
"""

import jax
import jax.numpy as jnp
import numpy as np

from qpclbf_jax.controllers import AbstractController, Diagnostics
from qpclbf_jax.plants import InvertedPendulum
from qpclbf_jax.sim import GaussianNoise, RectangularPush, SumDisturbance, simulate
from qpclbf_jax.sweep import BrownianDisturbance

DT = 1e-3
STEPS = 200


class _Zero(AbstractController):
    """u = 0, no state."""

    def init(self, t0, x0):
        return jnp.zeros(0), ()

    def sample(self, t, x, continuous, discrete):
        z = jnp.zeros(1)
        return jnp.zeros(1), discrete, Diagnostics(x[:1], x[1:], jnp.sum(x), z, z[0], jnp.asarray(0), jnp.zeros((0,)), z)

    def rate(self, t, x, u, continuous, discrete):
        return continuous


def _velocity_increments(disturbance):
    plant = InvertedPendulum(theta=jnp.zeros(2))
    traj = simulate(plant, _Zero(), jnp.zeros(2), t_final=STEPS * DT, dt=DT, disturbance=disturbance)
    v = np.concatenate([np.asarray(traj.xs[:, 1]), np.asarray(traj.final_x[1:])])
    return np.diff(v)


def _samples(disturbance):
    return np.asarray(jax.vmap(disturbance)(DT * jnp.arange(STEPS)))[:, 0]


def test_a_stochastic_disturbance_is_held_over_the_stages_of_its_period():
    # Read at the stages, RK4's last stage (t_{k+1}) would take the next period's draw: (5 d_k + d_{k+1}) Δt / 6.
    for d in (GaussianNoise(jax.random.PRNGKey(3), jnp.array([0.7]), DT),
              BrownianDisturbance.build(jax.random.PRNGKey(5), 0.7, t0=0.0, t1=STEPS * DT, period=DT)):
        held = _samples(d)
        assert np.all(np.diff(held) != 0.0) and np.std(held) > 0.1  # a fresh draw every period
        np.testing.assert_allclose(_velocity_increments(d), held * DT, rtol=1e-9, atol=1e-18)


def test_a_deterministic_disturbance_is_read_at_the_stage_times():
    # A push starting mid-period (t = 2.5 Δt): period 2 sees it at its middle and last stages only, 5/6 of d_0 Δt;
    # a hold at the sample would give 0 there. Summed with a held noise, each term keeps its own rule.
    push = RectangularPush(jnp.array([2.0]), 2.5 * DT, 1.0)
    expected = np.where(np.arange(STEPS) >= 3, 2.0 * DT, 0.0)
    expected[2] = 2.0 * DT * 5 / 6
    np.testing.assert_allclose(_velocity_increments(push), expected, rtol=1e-12, atol=1e-18)
    noise = GaussianNoise(jax.random.PRNGKey(3), jnp.array([0.7]), DT)
    np.testing.assert_allclose(_velocity_increments(SumDisturbance((push, noise))), expected + _samples(noise) * DT,
                               rtol=1e-9, atol=1e-15)
