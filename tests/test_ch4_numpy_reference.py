"""The proposed Chapter 4 controller (networks off, as the sweep runs it) against the independent NumPy loop of
`benchmarks/_numpy_ch4.py`: symbolic derivatives there, nested JVPs here, the same numbers.
"""

import importlib.util
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qpclbf_jax.experiments._build import build_controller, build_plant, build_reference
from qpclbf_jax.experiments._ch4 import ScaledDisturbance
from qpclbf_jax.experiments._schema import load_scenario
from qpclbf_jax.sim import SinusoidDisturbance, simulate

pytest.importorskip("sympy")


def _reference_module():
    path = Path(__file__).resolve().parent.parent / "benchmarks" / "_numpy_ch4.py"
    spec = importlib.util.spec_from_file_location("_numpy_ch4", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


ref = _reference_module()


def _sweep_controller(delta, dt=1e-3):
    """`(controller, plant, params, nominal)`: the proposed variant of the sweep scenario with nominal = true/(1 + delta), as
    `bench_ch4_sweep.make_sweep` builds it, and the NumPy loop's view of it (`params` from the unscaled controller)."""
    sc = load_scenario("ch4-sweep-flexible-joint")
    variant = next(v for v in sc.variants if v["type"] == "backstepping_tvr_qp")
    ctrl = build_controller(variant, build_plant(sc.model), build_reference(sc.reference), dt)
    params = ref.parameters_of(ctrl)
    scaled = eqx.tree_at(lambda c: c.model.plant, ctrl, ctrl.model.plant.scaled(1.0 / (1.0 + delta)))
    return scaled, build_plant(sc.plant), params, tuple(v / (1.0 + delta) for v in params["model"])


def test_parameters_match_the_scenario_defaults():
    _, plant, params, _ = _sweep_controller(0.0)
    for key, value in ref.DEFAULTS.items():
        np.testing.assert_allclose(params[key], value, rtol=1e-15, err_msg=key)
    assert ref.flexible_joint_parameters(plant) == ref.DEFAULTS["model"]


def _state_with_errors(t, z1, targets, kr, nominal, params):
    """z with e_1 = z1 - z1^d(t) and (e_2, e_3, e_4) = `targets`: e_{i+1} is affine in z_{i+1} (unit or 1 - beta slope)."""
    z = np.array([z1, 0.0, 0.0, 0.0])
    for i, target in zip((1, 2, 3), targets):
        at = [ref.evaluate_sample(t, np.where(np.arange(4) == i, c, z), kr, 0.0, nominal, params)[2][i] for c in (0.0, 1.0)]
        z[i] = (target - at[0]) / (at[1] - at[0])
    return z


def _jax_evaluate(ctrl):
    def one(t, z, kr, d_hat):
        theta = eqx.tree_at(lambda th: th.robust_gains, ctrl.init(t, jnp.zeros(4))[1].theta, kr)
        u, v, _, _, errors, ex = ctrl.evaluate(t, z, theta, None, d_hat)  # networks off: no CL moments
        return u, v, jnp.stack(errors), ex["a0"], ex["beta"]

    return jax.jit(jax.vmap(one))


def test_virtual_inputs_and_control_match_jax_pointwise():
    """e_1..e_4, A_0 = zdot^d_4,k, beta and (u, v_opt) at random samples, robust gains below and above k_r,max (projection on).

    The errors are drawn in the range the closed loop visits after its transient, where the QP is well conditioned. With
    z drawn at random in a box instead (|e_4| ~ 10^3-10^4, the TVRCLF row violated by up to ~10^10) e, A_0 and beta still
    agree to 1e-12, but the two QP solutions differ by up to ~1e-4 relative (see `test_closed_loop_matches_numpy_loop`).
    """
    delta = 0.4
    ctrl, _, params, nominal = _sweep_controller(delta)
    rng = np.random.default_rng(0)
    count = 24
    ts = rng.uniform(0, 20, count)
    krs = rng.uniform(0, 52, (count, 4))
    krs[: count // 2, :3] = rng.uniform(50.2, 52.4, (count // 2, 3))  # g(k) > 0: the projection is active
    d_hats = rng.uniform(-5, 5, count)
    targets = rng.uniform(-1, 1, (count, 3)) * np.array([1.0, 5.0, 30.0])
    zd1 = np.pi / 4 * np.sin(2 * ts)
    zs = np.stack(
        [_state_with_errors(ts[i], zd1[i] + rng.normal(0, 0.1), targets[i], krs[i], nominal, params) for i in range(count)]
    )
    out = [np.asarray(o) for o in _jax_evaluate(ctrl)(*(jnp.asarray(a) for a in (ts, zs, krs, d_hats)))]
    active = 0
    for i in range(count):
        u, v, e, a0, beta = ref.evaluate_sample(ts[i], zs[i], krs[i], d_hats[i], nominal, params)
        # e_i = z_i - z^d_i: relative to the terms of the difference (|z^d_4| ~ 10^3 here)
        np.testing.assert_array_less(np.abs(e - out[2][i]), 1e-12 * (1 + np.abs(zs[i]) + np.abs(zs[i] - e)))
        np.testing.assert_allclose(e[1:], targets[i], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(a0, out[3][i], rtol=1e-12, atol=1e-10)
        np.testing.assert_allclose(beta, out[4][i], rtol=1e-14)
        np.testing.assert_allclose([u, v], [out[0][i], out[1][i]], rtol=1e-10, atol=1e-9)
        active += sum(ref._projection_switch(krs[i][j], e[j] * np.tanh(e[j]), 50.0, 0.1) for j in range(3))
    assert active >= 6  # the active branch of the projection (and its derivatives) is exercised


@pytest.mark.slow  # slow: ~20 s; the pointwise virtual inputs and control against NumPy stay in the fast suite
def test_closed_loop_matches_numpy_loop():  # ~10 s on a 2-core CPU, most of it the one compile
    """1 s of a sweep member (Delta = 0.4, scale 1), no noise: errors, torques, states and robust gains.

    What limits the agreement is the JAX QP core, not the derivatives. Over this second |e_4| ~ 300-750, the TVRCLF row
    is violated by ~10^7 (rho_r ~ 10^7, multipliers ~ 10^13), and `ActiveSetQP`'s v_opt is accurate to 1e-9-1e-7
    relative (against a 50-digit solve; the NumPy enumeration, in whitened SVD form, to ~1e-13). u = (c0 + v)/b_eff
    then cancels c0 ~ -v. Fed JAX's own samples, the NumPy law gives the same e_1..e_4 to 2e-13 and u to 1e-7 of max |u|
    (measured); fed back through 1000 steps, the loops agree to 4e-7 (states, of their range) and 1e-6 (u, of max |u|).
    The tolerances below are ten times those.
    """
    delta, scale, t_final, dt = 0.4, 1.0, 1.0, 1e-3
    ctrl, plant, params, nominal = _sweep_controller(delta, dt)
    dist = SinusoidDisturbance(jnp.array([3.0, 5.0]), jnp.array([8.0, 5.0]), offset=jnp.array([3.0, 3.0]))
    x0 = jnp.array([0.2, 0.2, 0.0, 0.0])
    traj = simulate(plant, ctrl, x0, t_final=t_final, dt=dt, disturbance=ScaledDisturbance(dist, jnp.asarray(scale)))
    xs, us, ds = np.asarray(traj.xs), np.asarray(traj.us[:, 0]), traj.discrete_states
    errors, gains = np.asarray(ds.errors), np.asarray(ds.theta.robust_gains)
    u_scale = np.max(np.abs(us))

    # The law alone: each JAX sample (state, gains before the update, D-hat) through the NumPy law.
    for k in range(us.size):
        kr = gains[k - 1] if k else np.zeros(4)
        x = xs[k]
        z, d_hat = x[[0, 2, 1, 3]], float(ds.disturbance_estimate[k])
        u, _, e, _, _ = ref.evaluate_sample(k * dt, z, kr, d_hat, nominal, params)
        np.testing.assert_array_less(np.abs(e - errors[k]), 1e-11 * (1 + np.abs(z - e)))
        assert abs(u - us[k]) <= 1e-6 * u_scale, (k, u, us[k])

    # The closed loops.
    np_run = ref.numpy_proposed(delta, scale, t_final, dt, plant=ref.flexible_joint_parameters(plant), params=params)
    x_scale = np.max(np.abs(xs), axis=0)
    np.testing.assert_allclose(xs / x_scale, np_run["xs"][:-1] / x_scale, rtol=0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(traj.final_x) / x_scale, np_run["xs"][-1] / x_scale, rtol=0, atol=1e-5)
    np.testing.assert_allclose(us, np_run["us"], rtol=0, atol=1e-5 * u_scale)
    e_scale = np.max(np.abs(errors), axis=0)
    np.testing.assert_allclose(errors / e_scale, np_run["errors"] / e_scale, rtol=0, atol=1e-5)
    np.testing.assert_allclose(gains, np_run["robust_gains"], rtol=0, atol=1e-5)
    np.testing.assert_allclose(float(traj.metrics.rmse[0]), np_run["rms_e1"], rtol=1e-6)
    assert float(np.max(np_run["robust_gains"])) > 50.0  # k_r4 enters the projection band: the comparison covers it
