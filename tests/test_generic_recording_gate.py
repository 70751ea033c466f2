"""The generic ConcurrentLearning layer with Chapter 3's prediction-error recording gate (recording="prediction_error")."""

import functools

import jax.numpy as jnp
import numpy as np
import pytest

from qpclbf_jax import simulate
from qpclbf_jax.controllers import ConcurrentLearning, NominalFunction, QPController
from qpclbf_jax.plants import ControlAffinePlant
from qpclbf_jax.sim import RectangularPush

THETA = 0.5  # true linear drag: v' = -theta v + u + d


def _plant(theta):
    return ControlAffinePlant(drift=lambda x, p: jnp.stack([x[1], 0.0 * x[1]]), input_matrix=lambda x, p: jnp.array([[0.0], [1.0]]),
                              regressor=lambda x, p: jnp.stack([0.0 * x[1], -x[1]])[:, None], theta=jnp.array([theta]),
                              state_dim=2, input_dim=1)


def _controller(recording, scale_rate=0.05):
    learn = ConcurrentLearning(theta0=jnp.zeros(1), eta_b=5.0, rows=(1,), capacity=8, record_threshold=1e-4, recording=recording,
                               record_scale_rate=scale_rate)
    # No CLF, no barrier: u = u_nom, a persistently exciting open-loop force, so every sample is a CL candidate.
    return QPController(model=_plant(0.0), nominal=NominalFunction(lambda t, x, p: 2.0 * jnp.sin(2.0 * t)), layers=(learn,))


@functools.cache
def _stored_errors(recording, scale_rate=0.05):
    # A 0.5 s push of 6 m/s^2 at t = 2 s: its difference targets carry the push, which no theta explains, and its speeds
    # are the largest of the run, so the sigma_min replacement of the (full) stack wants them.
    traj = simulate(_plant(THETA), _controller(recording, scale_rate), jnp.zeros(2), t_final=5.0, dt=0.01,
                    disturbance=RectangularPush(6.0, start=2.0, duration=0.5))
    continuous, discrete = traj.final_controller_state
    stack = discrete[0].stack
    errors = np.abs(np.asarray(stack.residuals(jnp.array([THETA]))[:, 0]))[np.asarray(stack.mask)]
    return errors, float(continuous[0][0])


@pytest.mark.parametrize("scale_rate", [0.05, 0.01])
def test_gate_keeps_the_pushed_points_out_of_the_stack(scale_rate):
    """From theta_hat(0) = 0 (every early point's error is large) the gate still admits the excitation, at either scale rate.

    A slow scale (0.01) is where the gate's per-unit-regressor error matters: with the raw error, the first, barely excited
    candidates set a tiny scale and the growing excitation stays rejected for longer than the run.
    """
    literal, theta_literal = _stored_errors("novelty")
    gated, theta_gated = _stored_errors("prediction_error", scale_rate)
    # Novelty alone stores pushed points (error of the order of the push) and learns the push as drag ...
    assert literal.max() > 0.5 and abs(theta_literal - THETA) > 0.05
    # ... the gate stores only points the true model explains (midpoint-difference error, O(dt^2)) and keeps a full stack.
    assert gated.size == 8 and gated.max() < 1e-2 and abs(theta_gated - THETA) < 1e-2


def test_gate_rejects_a_pushed_candidate_and_admits_a_clean_one():
    ctrl = _controller("prediction_error")
    layer, model = ctrl.layers[0], ctrl.model
    theta_hat = jnp.array([THETA])
    _, state = layer.init(0.0, jnp.zeros(2), model)
    truth = _plant(THETA)

    def offer(state, t, v, push):
        # The pending sample at speed v, with u = theta v + 0.2 held (so every clean candidate has the same small
        # one-step error); the next sample from the true plant by one Euler step of dt = 0.01, plus a push.
        x, u = jnp.array([0.0, v]), jnp.array([THETA * v + 0.2])
        state = layer.after_solve(t, x, u, theta_hat, state, None, model, ctrl)
        x_next = x + 0.01 * (truth.vector_field(t, x, u, jnp.zeros(1)) + jnp.array([0.0, push]))
        state, _ = layer.before_solve(t + 0.01, x_next, theta_hat, state, model, ctrl)
        return state

    for k in range(5):  # clean candidates set the gate's scale
        state = offer(state, 0.02 * k, 1.0 + 0.3 * k, 0.0)
    count = int(state.stack.count)
    assert count == 5
    pushed = offer(state, 0.2, 3.0, 3.0)
    assert int(pushed.stack.count) == count  # the pushed point is rejected
    clean = offer(pushed, 0.2, 3.0, 0.0)
    assert int(clean.stack.count) == count + 1  # the same point without the push is admitted
    literal = ConcurrentLearning(theta0=jnp.zeros(1), rows=(1,), capacity=8, record_threshold=1e-4)
    assert literal.recording == "novelty"  # default: the rule as before


def test_bad_gate_settings_name_the_field():
    for kwargs, field in (({"recording": "median"}, "recording"), ({"record_outlier_factor": 0.0}, "record_outlier_factor"),
                          ({"record_scale_rate": 1.5}, "record_scale_rate")):
        with pytest.raises(ValueError, match=field):
            ConcurrentLearning(theta0=jnp.zeros(1), **kwargs)
