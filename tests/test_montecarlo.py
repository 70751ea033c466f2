"""Monte Carlo: seeded members independent of chunking and sharding, summaries, histograms, Brownian disturbances."""

import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qpclbf_jax.plants import InvertedPendulum
from qpclbf_jax.sim import RectangularPush, simulate
from qpclbf_jax.sweep import BrownianDisturbance, monte_carlo, plot_histograms, sample_uniform, summarise

from .helpers import make_qp_clf

BOX = {"delta_theta": (-0.5, 0.5), "delta_b": (-0.5, 0.5), "x1": (-0.2, 0.2), "push": (0.0, 2.0)}
CONTROLLER = make_qp_clf()


def member(key):
    s = sample_uniform(key, BOX)
    plant = InvertedPendulum().perturbed(s["delta_theta"], s["delta_b"])
    push = RectangularPush(s["push"], 0.3, 0.1)
    m = simulate(plant, CONTROLLER, jnp.stack([s["x1"], 0.0]), t_final=0.6, dt=2e-3, disturbance=push, save_every=300).metrics
    return {"rmse": m.rmse[0], "peak_u": m.peak_u[0], **s}


def test_members_do_not_depend_on_chunking_and_can_be_rerun_alone():
    key = jax.random.PRNGKey(3)
    whole = monte_carlo(member, key, 24)
    chunked = monte_carlo(member, key, 24, chunk_size=5)  # 24 = 4 chunks of 5 plus a remainder
    for name in whole.outputs:
        np.testing.assert_allclose(chunked.outputs[name], whole.outputs[name], rtol=0, atol=1e-12)
    alone = jax.jit(member)(whole.keys[7])
    np.testing.assert_allclose(alone["rmse"], whole.outputs["rmse"][7], rtol=0, atol=1e-12)
    # The samples cover the box and differ between members.
    d = np.asarray(whole.outputs["delta_theta"])
    assert np.all((d >= -0.5) & (d <= 0.5)) and np.unique(d).size == 24
    assert np.ptp(np.asarray(whole.outputs["rmse"])) > 0


def test_summary_matches_numpy_and_counts_non_finite(tmp_path):
    values = {"a": jnp.array([1.0, 2.0, 3.0, 4.0, jnp.nan]), "b": jnp.arange(5.0), "vector": jnp.ones((5, 3))}
    s = summarise(values, percentiles=(50.0, 95.0))
    assert s["a"]["non_finite"] == 1 and s["a"]["p50"] == 2.5 and s["a"]["max"] == 4.0
    np.testing.assert_allclose(s["b"]["p95"], np.percentile(np.arange(5.0), 95))
    assert "vector" not in s
    png = plot_histograms(values, tmp_path / "h.png", names=["a", "b"])
    assert png.stat().st_size > 1000


def test_validation():
    with pytest.raises(ValueError, match="num_members"):
        monte_carlo(member, jax.random.PRNGKey(0), 0)
    with pytest.raises(ValueError, match="chunk_size"):
        monte_carlo(member, jax.random.PRNGKey(0), 3, chunk_size=0)
    with pytest.raises(ValueError, match=r"box\['x'\]"):
        sample_uniform(jax.random.PRNGKey(0), {"x": (1.0, 0.0)})
    with pytest.raises(ValueError, match="period"):
        BrownianDisturbance.build(jax.random.PRNGKey(0), 1.0, t0=0.0, t1=1.0, period=0.0)


def test_brownian_disturbance_integrates_to_brownian_increments():
    # ∫ d dt over [0, T] = σ W(T): variance σ² T over many paths; the value is constant within a period.
    period, steps, sigma = 0.01, 50, 0.7

    def integral(key):
        d = BrownianDisturbance.build(key, sigma, t0=0.0, t1=steps * period, period=period)
        ts = period * jnp.arange(steps)
        inside = d(ts[3] + 0.4 * period) - d(ts[3])
        return jnp.sum(jax.vmap(d)(ts)[:, 0]) * period, inside[0], d.brownian.evaluate(0.0, steps * period)[0]

    total, inside, w = jax.jit(jax.vmap(integral))(jax.random.split(jax.random.PRNGKey(0), 2000))
    np.testing.assert_allclose(total, sigma * w, rtol=1e-9, atol=1e-9)  # telescoping increments
    np.testing.assert_allclose(float(jnp.var(total)), sigma**2 * steps * period, rtol=0.1)
    assert float(jnp.max(jnp.abs(inside))) < 1e-12


_SHARDED = textwrap.dedent("""
    import json, jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    from tests.test_montecarlo import member
    from qpclbf_jax.sweep import monte_carlo, summarise
    assert len(jax.devices()) == 4, jax.devices()
    key = jax.random.PRNGKey(11)
    single = monte_carlo(member, key, 30, chunk_size=4)
    sharded = monte_carlo(member, key, 30, chunk_size=4, shard=True)  # 30 members: padded to 32 over 4 devices
    devices = len(sharded.outputs["rmse"].sharding.device_set)
    diff = max(float(np.max(np.abs(np.asarray(sharded.outputs[k]) - np.asarray(single.outputs[k])))) for k in single.outputs)
    s1, s4 = summarise(single.outputs), summarise(sharded.outputs)
    sdiff = max(abs(s1[k][q] - s4[k][q]) for k in s1 for q in s1[k])
    print(json.dumps({"devices": devices, "diff": diff, "summary_diff": sdiff, "n": int(sharded.outputs["rmse"].shape[0])}))
""")


def test_sharded_over_four_cpu_devices_matches_single_device():
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4",
           "PYTHONPATH": root + os.pathsep + os.environ.get("PYTHONPATH", "")}
    out = subprocess.run([sys.executable, "-c", _SHARDED], env=env, cwd=root, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["devices"] == 4 and res["n"] == 30
    assert res["diff"] <= 1e-12 and res["summary_diff"] <= 1e-12, res
