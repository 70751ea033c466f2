"""Gain tuning: reparameterised gains, differentiable costs (against finite differences), the optax loop, searches."""

import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from qpclbf_jax.plants import InvertedPendulum
from qpclbf_jax.sim import simulate
from qpclbf_jax.tuning import (
    ClosedLoopCost,
    GainSpace,
    Interval,
    LogPositive,
    Positive,
    Real,
    aggregate,
    grid_search,
    plot_history,
    save_history,
    smooth_peak,
    smooth_violation,
    tune,
    worst_case_search,
)

from .helpers import make_qp_clbf, make_qp_clf


# --- reparameterisation -------------------------------------------------------------------
@pytest.mark.parametrize("bijector, value", [(Positive(), 0.7), (Positive(lower=1.0, scale=10.0), 35.0),
                                             (LogPositive(), 50.0), (Interval(0.5, 4.0), 3.9), (Real(), -2.0)])
def test_bijector_round_trip_and_range(bijector, value):
    np.testing.assert_allclose(bijector.forward(bijector.inverse(value)), value, rtol=1e-12)
    z = jnp.array([-40.0, -5.0, 0.0, 5.0, 40.0])
    g = np.asarray(bijector.forward(z))
    assert np.all(np.isfinite(g))
    if not isinstance(bijector, Real):
        # Never outside the range (at most at the bound in floating point), whatever the optimiser does.
        assert np.all(g >= bijector.lower)
        if isinstance(bijector, Interval):
            assert np.all(g <= bijector.upper)


def test_gain_space_rejects_bad_initial_gains():
    space = GainSpace({"gamma": Positive(), "beta": Interval(1.0, 100.0)})
    with pytest.raises(ValueError, match="'beta'.*outside"):
        space.to_params({"gamma": 1.0, "beta": 200.0})
    with pytest.raises(ValueError, match="'beta' missing"):
        space.to_params({"gamma": 1.0})
    with pytest.raises(ValueError, match="Interval.upper"):
        Interval(2.0, 1.0)


# --- cost terms ---------------------------------------------------------------------------
def test_smooth_surrogates_bound_the_hard_metrics():
    u = jnp.array([[0.1], [-2.0], [0.5], [1.0]])
    peak = float(smooth_peak(u, order=8))
    assert 2.0 * 4 ** (-1 / 8) - 1e-12 <= peak <= 2.0  # between S^(-1/p)·max and max
    np.testing.assert_allclose(float(smooth_peak(jnp.full((5, 1), -1.5))), 1.5, rtol=1e-12)
    h = jnp.array([[0.5, 0.2], [-0.3, 0.4], [1.0, -0.1]])
    hard = float(jnp.mean(jnp.sum(jnp.maximum(0.0, -h), axis=-1)))
    np.testing.assert_allclose(float(smooth_violation(h, 1e-4)), hard, atol=1e-4)
    assert float(smooth_violation(h, 0.05)) > hard  # a constraint close to binding already costs
    assert float(smooth_violation(jnp.zeros((3, 0)))) == 0.0


def test_cost_validation_names_the_field():
    with pytest.raises(ValueError, match="ClosedLoopCost.rms_u.*>= 0"):
        ClosedLoopCost(rms_u=-1.0)
    with pytest.raises(ValueError, match="ClosedLoopCost.peak_order"):
        ClosedLoopCost(peak_order=3)
    with pytest.raises(ValueError, match="aggregate: `how`"):
        aggregate(jnp.ones(3), how="median")


def test_aggregate_softmax_between_mean_and_max():
    c = jnp.array([0.1, 0.2, 0.5])
    soft = float(aggregate(c, "softmax", temperature=0.05))
    assert float(aggregate(c)) < soft < float(aggregate(c, "max")) == 0.5
    np.testing.assert_allclose(float(aggregate(c, "softmax", temperature=1e-4)), 0.5, atol=2e-3)


def test_estimation_term_needs_an_estimate():
    traj = simulate(InvertedPendulum(), make_qp_clf(), jnp.zeros(2), t_final=0.01, dt=1e-3)
    with pytest.raises(ValueError, match="ClosedLoopCost.estimation"):
        ClosedLoopCost(estimation=1.0)(traj, InvertedPendulum())


# --- gradients of the full cost against finite differences ----------------------------------
PLANT = InvertedPendulum().perturbed(0.3, -0.2)
COST = ClosedLoopCost(rmse=1.0, rms_u=0.1, peak_u=0.05, barrier=1.0, barrier_softness=0.05)


@jax.jit
def closed_loop_cost(gains):
    # |ẏ_d| = 1.2 > v_max = 1: the ZCBF rows bind, so β and the barrier term matter.
    controller = make_qp_clbf(amplitude=1.2, u_max=4.0)
    controller = eqx.tree_at(lambda c: (c.clf.gamma, c.robust_gain, c.barrier_gain), controller, tuple(gains))
    traj = simulate(PLANT, controller, jnp.array([0.0, 0.9]), t_final=3.0, dt=1e-3, save_every=10)
    return COST(traj, PLANT)


def test_closed_loop_cost_gradient_matches_central_differences():
    gains = jnp.array([0.3, 0.3, 5.0])
    grad = np.asarray(jax.grad(closed_loop_cost)(gains))
    fd = []
    for i in range(3):
        eps = 1e-6 * max(1.0, float(gains[i]))
        e = jnp.zeros(3).at[i].set(eps)
        fd.append((float(closed_loop_cost(gains + e)) - float(closed_loop_cost(gains - e))) / (2 * eps))
    assert np.all(np.abs(grad) > 1e-6), grad
    np.testing.assert_allclose(grad, np.asarray(fd), rtol=1e-4)


def test_checkpoint_modes_give_the_same_gradient():
    # Rematerialisation changes what reverse mode stores, never what it computes.
    def cost(gains, checkpoint):
        controller = make_qp_clbf(amplitude=1.2, u_max=4.0)
        controller = eqx.tree_at(lambda c: (c.clf.gamma, c.robust_gain, c.barrier_gain), controller, tuple(gains))
        traj = simulate(PLANT, controller, jnp.array([0.0, 0.9]), t_final=2.0, dt=1e-3, save_every=10, checkpoint=checkpoint)
        return COST(traj, PLANT)

    gains = jnp.array([0.3, 0.3, 5.0])
    grads = [np.asarray(jax.jit(jax.grad(cost), static_argnums=1)(gains, mode)) for mode in (False, "block", "step")]
    assert np.sum(np.abs(grads[0]) > 1e-8) >= 2, grads[0]  # a test of something: at least two gains matter
    for other in grads[1:]:
        np.testing.assert_allclose(other, grads[0], rtol=1e-12, atol=1e-15)


# --- the tuning loop ----------------------------------------------------------------------
def _bowl(gains):
    # Minimum at gamma = 0.5, beta = 20 (both positive): log-scale quadratic.
    return (jnp.log(gains["gamma"] / 0.5)) ** 2 + 0.5 * (jnp.log(gains["beta"] / 20.0)) ** 2


def test_tune_converges_within_range_and_records_history(tmp_path):
    space = GainSpace({"gamma": Positive(scale=1.0), "beta": LogPositive()})
    result = tune(_bowl, {"gamma": 2.0, "beta": 2.0}, space=space, optimizer=optax.adam(0.2), max_steps=300,
                  patience=300, progress=False)
    assert result.cost < 1e-4 < result.initial_cost
    np.testing.assert_allclose(result.gains["gamma"], 0.5, rtol=2e-2)
    np.testing.assert_allclose(result.gains["beta"], 20.0, rtol=2e-2)
    assert all(h["gains"]["gamma"] > 0 for h in result.history)
    assert result.num_evaluations == len(result.history) == 300
    path = save_history(result, tmp_path / "h.json", extra={"note": "bowl"})
    data = json.loads(path.read_text())
    assert data["note"] == "bowl" and len(data["history"]) == 300 and set(data["history"][0]) >= {"cost", "gains", "grad_norm"}
    png = plot_history(result, tmp_path / "h.png", grid_best=0.1)
    assert png.stat().st_size > 1000


def test_tune_stops_early_and_accepts_any_optax_transformation():
    flat = lambda g: jnp.asarray(1.0) + 0.0 * g["k"]  # no progress possible: patience must stop it
    result = tune(flat, {"k": 1.0}, optimizer=optax.sgd(0.1), max_steps=100, patience=3, progress=False)
    assert result.stop_reason == "patience" and result.num_evaluations == 4
    chained = optax.chain(optax.clip_by_global_norm(1.0), optax.sgd(0.05, momentum=0.9))
    result = tune(_bowl, {"gamma": 2.0, "beta": 2.0}, optimizer=chained, max_steps=40, patience=40, progress=False)
    assert result.cost < 0.5 * result.initial_cost
    with pytest.raises(ValueError, match="max_steps"):
        tune(_bowl, {"gamma": 1.0, "beta": 1.0}, max_steps=0)


def test_progress_bar_goes_to_the_stream(capsys):
    import io

    stream = io.StringIO()
    tune(_bowl, {"gamma": 2.0, "beta": 2.0}, max_steps=3, stream=stream)
    assert "3/3" in stream.getvalue() and "best=" in stream.getvalue()


def test_tuning_lowers_a_closed_loop_cost():
    # Robust tuning of (gamma, K_r) of the QP-CLF over three uncertain pendulums, short horizon.
    deltas = jnp.array([[-0.4, 0.3], [0.0, 0.0], [0.4, -0.3]])
    base = make_qp_clf()

    def objective(gains):
        controller = eqx.tree_at(lambda c: (c.clf.gamma, c.robust_gain), base, (gains["gamma"], gains["robust_gain"]))

        def cell(d):
            m = simulate(InvertedPendulum().perturbed(d[0], d[1]), controller, jnp.zeros(2), t_final=2.0, dt=2e-3,
                         save_every=1000).metrics
            return m.rmse[0] + 0.1 * m.rms_u[0]

        return jnp.mean(jax.vmap(cell)(deltas))

    result = tune(objective, {"gamma": 2.0, "robust_gain": 1.2}, optimizer=optax.adam(0.3), max_steps=6, progress=False)
    assert result.cost < 0.97 * result.initial_cost
    assert [h["cost"] for h in result.history][-1] < result.history[0]["cost"]


# --- grid search and worst-case search ----------------------------------------------------
def test_grid_search_finds_the_grid_minimum():
    res = grid_search(_bowl, {"gamma": jnp.array([0.25, 0.5, 1.0]), "beta": jnp.array([5.0, 20.0, 50.0])})
    assert res.gains == {"gamma": 0.5, "beta": 20.0} and res.num_evaluations == 9 and res.costs.shape == (3, 3)


def test_worst_case_search_reaches_corner_and_interior_maxima():
    box = {"a": (-0.5, 0.5), "b": (-0.5, 0.5)}
    corner = lambda p: (p["a"] + 0.2) ** 2 + 0.3 * p["b"] - p["a"] * p["b"]  # max on the boundary
    res = worst_case_search(corner, box, iterations=10)
    dense = np.linspace(-0.5, 0.5, 201)
    A, B = np.meshgrid(dense, dense, indexing="ij")
    true_max = float(np.max(corner({"a": A, "b": B})))
    assert res.cost >= true_max - 1e-9 and res.num_evaluations == 3 * 11
    bump = lambda p: -((p["a"] - 0.13) ** 2) - 2 * (p["b"] + 0.21) ** 2  # interior max 0
    res = worst_case_search(bump, box, iterations=25)
    assert res.cost > -1e-4
    with pytest.raises(ValueError, match=r"box\['a'\]"):
        worst_case_search(bump, {"a": (1.0, 0.0)})
    with pytest.raises(ValueError, match="starts"):
        worst_case_search(bump, box, starts=jnp.zeros((2, 3)))
    # A cliff in one corner: invisible to a local ascent from the centre, found from the vertices.
    cliff = lambda p: 0.1 * p["a"] + 0.1 * p["b"] + 100.0 * jax.nn.relu(p["a"] - 0.4) * jax.nn.relu(-0.4 - p["b"])
    assert worst_case_search(cliff, box, starts=jnp.zeros((1, 2)), iterations=6).cost < 0.2
    res = worst_case_search(cliff, box, starts="corners", iterations=2)
    assert res.params == {"a": 0.5, "b": -0.5} and res.cost > 0.4 and res.num_evaluations == 5 * 3
