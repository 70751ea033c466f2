"""Closed-loop tests: independent NumPy reference, thesis properties, validation, batching."""

import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import qpclbf_jax as qj
from qpclbf_jax.certificates import rapid_exponential_clf
from qpclbf_jax.plants import InvertedPendulum
from qpclbf_jax.sim import RectangularPush, SinusoidReference, simulate
from qpclbf_jax.testing import numpy_baseline_loop

from .helpers import make_qp_clbf, make_qp_clf


def test_qp_clf_matches_independent_numpy_loop():
    plant = InvertedPendulum().perturbed(0.3, -0.2)
    traj = simulate(plant, make_qp_clf(robust_gain=1.2), jnp.zeros(2), t_final=2.0, dt=1e-3)
    ref = numpy_baseline_loop((1.3, -1.3), 0.8, robust_gain=1.2, t_final=2.0)
    np.testing.assert_allclose(np.asarray(traj.xs), ref["xs"][:-1], atol=1e-10)
    np.testing.assert_allclose(np.asarray(traj.final_x), ref["xs"][-1], atol=1e-10)
    np.testing.assert_allclose(np.asarray(traj.us[:, 0]), ref["us"], atol=1e-9)
    np.testing.assert_allclose(float(traj.metrics.rmse[0]), ref["rmse"], rtol=1e-9)
    np.testing.assert_allclose(float(traj.metrics.peak_u[0]), ref["peak_u"], rtol=1e-9)


def test_qp_clbf_with_push_matches_independent_numpy_loop():
    plant = InvertedPendulum().perturbed(0.5, 0.5)
    push = RectangularPush(6.0, 0.5, 0.2)
    traj = simulate(plant, make_qp_clbf(robust_gain=0.0, barrier_gain=5.0), jnp.zeros(2), t_final=1.5, dt=1e-3, disturbance=push)
    ref = numpy_baseline_loop((1.5, -1.5), 1.5, gamma=1.0, robust_gain=0.0, slack_weight=20.0, u_max=2.0,
                              barrier_gain=5.0, t_final=1.5, push=(6.0, 0.5, 0.2))
    np.testing.assert_allclose(np.asarray(traj.final_x), ref["xs"][-1], atol=1e-9)
    np.testing.assert_allclose(float(traj.metrics.barrier_violation), ref["barrier_violation"], atol=1e-9)
    assert ref["barrier_violation"] > 0  # the push does break the barrier: the comparison is not vacuous


def _vdot_at_samples(controller, plant, traj):
    """V̇ at each saved sample from the true vector field with the held input."""
    P_gamma = controller.clf.P_gamma

    def one(t, x, u):
        y_d, y_d1, y_d2 = controller.reference.derivatives(t)
        xi = jnp.stack([y_d[0] - x[0], y_d1[0] - x[1]])
        dx = plant.vector_field(t, x, u, jnp.zeros(1))
        dxi = jnp.stack([y_d1[0] - dx[0], y_d2[0] - dx[1]])
        return 2.0 * xi @ P_gamma @ dxi

    return jax.vmap(one)(traj.ts, traj.xs, traj.us)


def test_clf_decrease_with_exact_model_on_grid_of_initial_states():
    controller = make_qp_clf(robust_gain=0.0)
    plant = InvertedPendulum()
    rate = controller.clf.alpha3 / controller.clf.gamma
    x0s = jnp.stack(jnp.meshgrid(jnp.linspace(-1.0, 1.0, 5), jnp.linspace(-1.5, 1.5, 5)), -1).reshape(-1, 2)

    def run(x0):
        traj = simulate(plant, controller, x0, t_final=3.0, dt=1e-3)
        vdot = _vdot_at_samples(controller, plant, traj)
        inactive = traj.diagnostics.slack <= 0.0
        decrease = vdot + rate * traj.diagnostics.lyapunov
        # Soft CLF row: V̇ + (α3/γ)V = Ψ0 + Ψ1 v_opt − K_r|L_GV| <= ρ at every sample ...
        soft_excess = jnp.max(decrease - traj.diagnostics.slack)
        # ... and the hard decrease V̇ <= −(α3/γ)V wherever the slack is inactive.
        hard_excess = jnp.max(jnp.where(inactive, decrease, -jnp.inf))
        return soft_excess, hard_excess, jnp.mean(inactive.astype(float))

    soft_excess, hard_excess, frac_inactive = jax.vmap(run)(x0s)
    assert float(jnp.max(soft_excess)) <= 1e-9
    assert float(jnp.max(hard_excess)) <= 1e-9
    assert float(jnp.mean(frac_inactive)) > 0.02  # exercised on thousands of samples


ZCBF_X0S = jnp.stack(jnp.meshgrid(jnp.linspace(-0.5, 0.5, 4), jnp.linspace(-0.95, 0.95, 5)), -1).reshape(-1, 2)


def _zcbf_runs(control, dt):
    # |ẏ_d| reaches 1.2 > v_max = 1, so the trajectories are pressed against the barrier.
    controller = make_qp_clbf(barrier_gain=20.0, amplitude=1.2, robust_gain=0.0)

    def run(x0):
        traj = simulate(InvertedPendulum(), controller, x0, t_final=4.0, dt=dt, control=control)
        h = traj.diagnostics.barrier
        return jnp.min(h), traj.metrics.relaxed_fraction, jnp.min(jnp.abs(h))

    return jax.vmap(run)(ZCBF_X0S)


def test_zcbf_forward_invariant_with_exact_model_continuous_time():
    """Theorem: with the exact model and continuous-time feedback, C = {h >= 0} is forward invariant."""
    min_h, relaxed, closest = _zcbf_runs("continuous", 1e-3)
    assert float(jnp.max(relaxed)) == 0.0
    assert float(jnp.min(min_h)) >= -1e-9
    assert float(jnp.median(closest)) < 1e-3  # most runs are pressed against the boundary


def test_zcbf_sampled_data_excursion_is_first_order_in_dt():
    """Under the zero-order hold the barrier may dip by O(Δt); it vanishes as Δt → 0."""
    coarse = float(jnp.min(_zcbf_runs("zoh", 2e-3)[0]))
    fine = float(jnp.min(_zcbf_runs("zoh", 5e-4)[0]))
    assert coarse < 0  # the sampling effect is real (not an artefact of the test) ...
    assert 2.5 < coarse / fine < 6.0  # ... and first order: 4x smaller for a 4x shorter period


def test_grid_sweep_equals_individual_runs():
    controller = make_qp_clf(robust_gain=1.2)
    axes = {"dth": jnp.array([-0.5, 0.5]), "db": jnp.array([-0.3, 0.4])}

    def cell(dth, db):
        return simulate(InvertedPendulum().perturbed(dth, db), controller, jnp.zeros(2), t_final=1.0, dt=1e-3).metrics.rmse[0]

    grid = qj.sweep.grid_sweep(cell, axes)
    assert grid.outputs.shape == (2, 2)
    for i, dth in enumerate(axes["dth"]):
        for j, db in enumerate(axes["db"]):
            np.testing.assert_allclose(grid.outputs[i, j], cell(dth, db), rtol=1e-12)


def test_changing_gains_does_not_recompile():
    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def run(controller):
        return simulate(InvertedPendulum(), controller, jnp.zeros(2), t_final=0.1, dt=1e-3).metrics.rmse

    run(make_qp_clf(gamma=2.0, robust_gain=1.2))
    run(make_qp_clf(gamma=1.5, robust_gain=0.3, u_max=2.5))


def test_float32_run_is_finite_and_close_to_float64():
    controller = make_qp_clf(robust_gain=1.2)
    f64 = simulate(InvertedPendulum(), controller, jnp.zeros(2), t_final=5.0, dt=1e-3)
    c32 = jax.tree_util.tree_map(lambda a: a.astype(jnp.float32) if eqx.is_inexact_array(a) else a, controller)
    p32 = jax.tree_util.tree_map(lambda a: a.astype(jnp.float32), InvertedPendulum())
    f32 = simulate(p32, c32, jnp.zeros(2, jnp.float32), t_final=5.0, dt=1e-3)
    assert f32.xs.dtype == jnp.float32
    assert bool(jnp.all(jnp.isfinite(f32.xs)))
    np.testing.assert_allclose(float(f32.metrics.rmse[0]), float(f64.metrics.rmse[0]), rtol=2e-2)


def test_divergence_is_flagged_and_frozen():
    # Anti-damping x2|x2| with too little torque blows up in finite time; the run must freeze, not go NaN.
    plant = InvertedPendulum(theta=jnp.array([1.0, 1.0]))
    traj = simulate(plant, make_qp_clf(u_max=0.1), jnp.array([0.0, 2.0]), t_final=5.0, dt=1e-3, divergence_bound=1e3)
    assert bool(traj.diverged)
    assert bool(jnp.all(jnp.isfinite(traj.xs)))


def test_metrics_window():
    controller = make_qp_clf(robust_gain=1.2)
    full = simulate(InvertedPendulum(), controller, jnp.zeros(2), t_final=2.0, dt=1e-3)
    late = simulate(InvertedPendulum(), controller, jnp.zeros(2), t_final=2.0, dt=1e-3, metrics_window=(1.0, 2.0))
    e = np.asarray(full.diagnostics.tracking_error[:, 0])
    ts = np.asarray(full.ts)
    np.testing.assert_allclose(float(late.metrics.rmse[0]), np.sqrt(np.mean(e[ts >= 1.0 - 1e-12] ** 2)), rtol=1e-10)
    assert int(late.metrics.num_samples) == 1000  # samples t_k = 1.000, ..., 1.999


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(x0=jnp.zeros(3)), "x0"),
        (dict(dt=-1e-3), "dt"),
        (dict(t_final=1.0005), "integer number"),
        (dict(save_every=7), "save_every"),
        (dict(substeps=0), "substeps"),
    ],
)
def test_simulate_validates_arguments(kwargs, match):
    args = dict(x0=jnp.zeros(2), t_final=1.0, dt=1e-3)
    args.update(kwargs)
    x0 = args.pop("x0")
    with pytest.raises(ValueError, match=match):
        simulate(InvertedPendulum(), make_qp_clf(), x0, **args)


@pytest.mark.parametrize(
    "field, value, match",
    [("robust_gain", -1.0, "robust_gain"), ("slack_weight", 0.0, "slack_weight"), ("u_max", 0.0, "u_max")],
)
def test_controller_rejects_bad_gains(field, value, match):
    with pytest.raises(ValueError, match=match):
        make_qp_clf(**{field: value})


def test_import_changes_no_global_setting():
    code = "import jax; before = jax.config.jax_enable_x64; import qpclbf_jax; assert jax.config.jax_enable_x64 == before; print('ok')"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "ok"


def test_every_exported_name_has_a_docstring():
    missing = []
    for module in (qj, qj.sim, qj.plants, qj.controllers, qj.qp, qj.certificates, qj.sweep):
        for name in dir(module):
            if name.startswith("_"):
                continue
            obj = getattr(module, name)
            if callable(obj) and not (obj.__doc__ or "").strip():
                missing.append(f"{module.__name__}.{name}")
    assert not missing, missing


def test_measurement_noise_reaches_sample_and_rate():
    from qpclbf_jax.controllers import AbstractController, Diagnostics
    from qpclbf_jax.sim import SinusoidDisturbance

    class Recorder(AbstractController):
        def init(self, t0, x0):
            return jnp.zeros(2), ()

        def sample(self, t, x, continuous, discrete):
            z = jnp.zeros(1)
            diag = Diagnostics(x[:1], x[1:], jnp.sum(x), z, z[0], jnp.asarray(0), jnp.zeros((0,)), jnp.ones(1))
            return jnp.zeros(1), discrete, diag

        def rate(self, t, x, u, continuous, discrete):
            return x  # ∫ x_meas dt

    noise = SinusoidDisturbance(jnp.array([0.0, 0.0]), jnp.array([1.0, 1.0]), offset=jnp.array([1.0, -2.0]))
    traj = simulate(InvertedPendulum(), Recorder(), jnp.zeros(2), t_final=1.0, dt=1e-3, measurement_noise=noise)
    # The plant stays at rest (u = 0, x = 0 is an equilibrium); the controller integrates the offset.
    np.testing.assert_allclose(np.asarray(traj.final_controller_state[0]), [1.0, -2.0], rtol=1e-9)
    np.testing.assert_allclose(np.asarray(traj.diagnostics.tracking_error[:, 0]), 1.0)


def test_unroll_gives_identical_results():
    controller = make_qp_clf(robust_gain=1.2)
    a = simulate(InvertedPendulum().perturbed(0.2, 0.1), controller, jnp.zeros(2), t_final=0.3, dt=1e-3, save_every=30)
    b = simulate(InvertedPendulum().perturbed(0.2, 0.1), controller, jnp.zeros(2), t_final=0.3, dt=1e-3, save_every=30, unroll=4)
    np.testing.assert_array_equal(np.asarray(a.final_x), np.asarray(b.final_x))
    np.testing.assert_array_equal(np.asarray(a.xs), np.asarray(b.xs))


@pytest.mark.slow  # 40 s; test_tuning checks the checkpoint modes' gradients in the fast suite
def test_checkpoint_modes_give_identical_gradients():
    from qpclbf_jax.controllers import QPARCLF

    ctrl = QPARCLF(reference=SinusoidReference(0.5, 1.0), model=InvertedPendulum(), clf=rapid_exponential_clf(jnp.eye(2), 2.0),
                   robust_gain=1.2, slack_weight=100.0, u_max=3.0, eta_a=1.0, eta_b=1.0, theta0=jnp.array([1.0, -1.0]))
    plant = InvertedPendulum().perturbed(0.3, -0.2)

    def cost(gain, checkpoint):
        c = eqx.tree_at(lambda c: c.robust_gain, ctrl, gain)
        m = simulate(plant, c, jnp.zeros(2), t_final=0.4, dt=1e-3, save_every=50, checkpoint=checkpoint).metrics
        return m.rmse[0] + 0.1 * m.rms_u[0]

    grads = [jax.jit(jax.grad(lambda g, ck=ck: cost(g, ck)))(1.2) for ck in (False, "block", "step")]
    np.testing.assert_allclose(grads[1], grads[0], rtol=1e-12)
    np.testing.assert_allclose(grads[2], grads[0], rtol=1e-12)
    with pytest.raises(ValueError, match="checkpoint"):
        simulate(plant, ctrl, jnp.zeros(2), t_final=0.1, dt=1e-3, checkpoint="always")
