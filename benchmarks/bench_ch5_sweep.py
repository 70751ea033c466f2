"""Chapter 5 sweep benchmark: Case 3 (underwater vehicle, FCL QP-CLBF) over a vmapped grid of initial
parameter guesses x sensor-noise seeds, one call per grid size; compile and run timed apart.

    python benchmarks/bench_ch5_sweep.py [--quick] [--t-final 20] [--sizes 10 100 1000] [--out FILE.json]
"""

import argparse
import json
import platform
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from qpclbf_jax.certificates import quadratic_clf  # noqa: E402
from qpclbf_jax.controllers import FCLQPCLBF, theta_from_estimates  # noqa: E402
from qpclbf_jax.laws import FilteredConcurrentLearning  # noqa: E402
from qpclbf_jax.plants import UnderwaterVehicle  # noqa: E402
from qpclbf_jax.sim import GaussianNoise, SinusoidReference, simulate  # noqa: E402


def make_sweep(t_final, dt, record_period):
    plant = UnderwaterVehicle()
    base = FCLQPCLBF(reference=SinusoidReference(1.0, 1.0), model=plant, clf=quadratic_clf(jnp.eye(2), 1.0),
                     law=FilteredConcurrentLearning(gamma=jnp.eye(2)), theta0=jnp.ones(2), barrier_gains=(10.0, 25.0),
                     measurement_noise=GaussianNoise(jax.random.PRNGKey(0), jnp.array([0.0, 1e-3]), dt),
                     record_period=record_period)

    @jax.jit
    def sweep(a_scale, b_scale, seeds):
        def member(sa, sb, seed):
            ctrl = eqx.tree_at(lambda c: (c.theta0, c.measurement_noise.key), base,
                               (theta_from_estimates(sa * plant.a, sb * plant.b), jax.random.PRNGKey(seed)))
            tr = simulate(plant, ctrl, jnp.array([0.5, 0.0]), t_final=t_final, dt=dt, save_every=int(round(t_final / dt)))
            th = tr.final_controller_state[0].theta_hat
            return jnp.linalg.norm(th - plant.theta) / jnp.linalg.norm(plant.theta)

        return jax.vmap(member)(a_scale, b_scale, seeds)

    return sweep


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--t-final", type=float, default=20.0)
    parser.add_argument("--dt", type=float, default=1e-3)
    parser.add_argument("--record-period", type=float, default=0.01)
    parser.add_argument("--sizes", type=int, nargs="+", default=[10, 100, 1000])
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "ch5_sweep.json"))
    args = parser.parse_args()
    t_final, sizes = (1.0, [8, 64]) if args.quick else (args.t_final, args.sizes)
    steps = round(t_final / args.dt)
    sweep = make_sweep(t_final, args.dt, args.record_period)
    rows = []
    for n in sizes:
        rng = np.random.default_rng(0)
        a, b = (jnp.asarray(rng.uniform(0.3, 3.0, n)) for _ in range(2))
        seeds = jnp.arange(n, dtype=jnp.int32)
        t0 = time.perf_counter()
        compiled = sweep.lower(a, b, seeds).compile()
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        err = jax.block_until_ready(compiled(a, b, seeds))
        run_s = time.perf_counter() - t0
        rows.append({"members": n, "compile_s": compile_s, "run_s": run_s, "simulations_per_s": n / run_s,
                     "sim_steps_per_s": n * steps / run_s, "median_final_rel_error": float(jnp.median(err))})
        print(f"{n:>6} members: compile {compile_s:6.1f} s, run {run_s:7.2f} s, {n / run_s:8.2f} sims/s, "
              f"{n * steps / run_s:12,.0f} steps/s, median final rel. error {float(jnp.median(err)):.2e}")
    info = {"device": str(jax.devices()[0]), "dtype": "float64", "jax": jax.__version__, "equinox": eqx.__version__,
            "python": platform.python_version(), "quick": args.quick, "t_final": t_final, "dt": args.dt, "record_period": args.record_period,
            "rows": rows}
    print(json.dumps({k: v for k, v in info.items() if k != "rows"}))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(info, f, indent=1)


if __name__ == "__main__":
    main()
