"""Cross-check with cbfpy: the adaptive-cruise-control safety filter, same QP, same closed loop.

cbfpy side: a `CBFConfig` subclass as cbfpy's own ACC demo writes it (state [v, v_lead, D], wheel force,
relative-degree-1 barrier h = D - 1.8 v - (v_lead - v)^2 / (2 * 0.3 g), alpha(h) = 5 h, input bounds),
its `CBF.safety_filter` (qpax, hard QP: relax_qp=False, so the problem is exactly ours), and the closed
loop a cbfpy user writes: RK4 with a zero-order hold inside `jax.lax.scan`, vmapped over initial states.
qpclbf_jax side: `ControlAffinePlant`, `Barrier`, `QPController` in safety-filter mode, `simulate`
(RK4, zero-order hold), vmapped over the same initial states.

Reports: the largest |u_ours - u_cbfpy| along one trajectory (cbfpy's filter evaluated on our states,
and the two closed loops side by side), and the throughput ratio of the vmapped closed loops, timed in
one process in interleaved rounds (benchmarks/_timing.py). Writes benchmarks/results/cbfpy.json.

    python benchmarks/bench_cbfpy.py [--quick]
"""

import argparse
import datetime
import json
import os
import pathlib
import platform
import sys

os.environ.setdefault("JAX_ENABLE_X64", "True")
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import cbfpy  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from cbfpy import CBF, CBFConfig  # noqa: E402

import qpclbf_jax  # noqa: E402
from qpclbf_jax import simulate  # noqa: E402
from qpclbf_jax.certificates import Barrier  # noqa: E402
from qpclbf_jax.controllers import NominalFunction, QPController  # noqa: E402
from qpclbf_jax.plants import ControlAffinePlant  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from _timing import paired_ratio, timed_side_by_side  # noqa: E402

G, MASS, DRAG, V_DES, T_HEAD, CD, GAIN, K_P = 9.81, 1650.0, (0.1, 5.0, 0.25), 24.0, 1.8, 0.3, 5.0, 2000.0
U_MIN, U_MAX = -CD * MASS * G, 0.3 * MASS * G


def resistance(v):
    return DRAG[0] + DRAG[1] * v + DRAG[2] * v**2


def nominal(z):
    return jnp.reshape(resistance(z[0]) + K_P * (V_DES - z[0]), (1,))


# ---------------------------------------------------------------------- cbfpy, as its ACC demo writes it
class ACCConfig(CBFConfig):
    """cbfpy configuration of the ACC safety filter (hard QP, so it is the same problem as ours)."""

    def __init__(self):
        super().__init__(n=3, m=1, u_min=U_MIN, u_max=U_MAX, relax_qp=False, solver_tol=1e-10)

    def f(self, z):
        v_f, v_l, D = z
        return jnp.array([-resistance(v_f) / MASS, 0.0, v_l - v_f])

    def g(self, z):
        return jnp.array([1 / MASS, 0.0, 0.0]).reshape(-1, 1)

    def h_1(self, z):
        v_f, v_l, D = z
        return jnp.array([D - T_HEAD * v_f - 0.5 * (v_l - v_f) ** 2 / (CD * G)])

    def alpha(self, h):
        return GAIN * h


config = ACCConfig()
cbf = CBF.from_config(config)


def cbfpy_closed_loop(z0, t_final, dt):
    field = lambda z, u: config.f(z) + config.g(z) @ u

    def step(z, _):
        u = cbf.safety_filter(z, nominal(z))
        k1 = field(z, u)
        k2 = field(z + 0.5 * dt * k1, u)
        k3 = field(z + 0.5 * dt * k2, u)
        k4 = field(z + dt * k3, u)
        return z + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4), (z, u)

    _, (zs, us) = jax.lax.scan(step, z0, None, length=int(round(t_final / dt)))
    return zs, us


# ---------------------------------------------------------------------- qpclbf_jax
plant = ControlAffinePlant(
    drift=lambda x, p: jnp.stack([-(p[1] + p[2] * x[0] + p[3] * x[0] ** 2) / p[0], 0.0 * x[0], x[1] - x[0]]),
    input_matrix=lambda x, p: jnp.zeros((3, 1)).at[0, 0].set(1.0 / p[0]),
    params=jnp.array([MASS, *DRAG]), state_dim=3, input_dim=1,
)
barrier = Barrier(lambda x, p: x[2] - T_HEAD * x[0] - 0.5 * (x[1] - x[0]) ** 2 / (CD * G), GAIN)
controller = QPController(model=plant, barriers=(barrier,), nominal=NominalFunction(lambda t, x, p: nominal(x)),
                          u_min=U_MIN, u_max=U_MAX)


controller_active_set = QPController(model=plant, barriers=(barrier,), nominal=controller.nominal, u_min=U_MIN, u_max=U_MAX,
                                     solver="active_set")


def ours_closed_loop(z0, t_final, dt, ctrl=controller):
    tr = simulate(plant, ctrl, z0, t_final=t_final, dt=dt)
    return tr.xs, tr.us


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default=str(pathlib.Path(__file__).parent / "results" / "cbfpy.json"))
    args = parser.parse_args()
    t_final, dt = (10.0, 0.01) if args.quick else (20.0, 0.01)
    batch = 64 if args.quick else 256
    rounds = 3 if args.quick else 5

    # Agreement along one trajectory (the leader is slower: the barrier becomes active).
    z0 = jnp.array([22.0, 14.0, 60.0])
    xs, us = jax.jit(ours_closed_loop, static_argnums=(1, 2))(z0, t_final, dt)
    u_cbfpy_on_ours = jax.jit(jax.vmap(lambda z: cbf.safety_filter(z, nominal(z))))(xs)
    zs, us_cbfpy = jax.jit(cbfpy_closed_loop, static_argnums=(1, 2))(z0, t_final, dt)
    _, us_active = jax.jit(lambda z: ours_closed_loop(z, t_final, dt, controller_active_set))(z0)
    h = jax.vmap(barrier.value)(xs)
    active = jnp.abs(us[:, 0] - jax.vmap(nominal)(xs)[:, 0]) > 1e-6
    agreement = {
        "max_abs_du_on_our_states_N": float(jnp.max(jnp.abs(us - u_cbfpy_on_ours))),
        "max_abs_du_closed_loops_N": float(jnp.max(jnp.abs(us - us_cbfpy))),
        "max_abs_dx_closed_loops": float(jnp.max(jnp.abs(xs - zs))),
        "max_abs_du_active_set_vs_closed_form_N": float(jnp.max(jnp.abs(us_active - us))),
        "samples": int(xs.shape[0]),
        "samples_with_filter_active": int(jnp.sum(active)),
        "min_h_m": float(jnp.min(h)),
        "u_scale_N": float(jnp.max(jnp.abs(us))),
    }
    print(json.dumps(agreement, indent=1))

    # Throughput of the vmapped closed loops over a batch of initial states, interleaved rounds.
    key = jax.random.PRNGKey(0)
    z0s = jnp.stack([jax.random.uniform(key, (batch,), minval=18.0, maxval=26.0), jnp.full((batch,), 14.0),
                     jax.random.uniform(jax.random.fold_in(key, 1), (batch,), minval=50.0, maxval=120.0)], axis=1)
    fns = {
        "qpclbf_jax": qpclbf_jax.jit(jax.vmap(lambda z: ours_closed_loop(z, t_final, dt)[1])),
        "cbfpy": jax.jit(jax.vmap(lambda z: cbfpy_closed_loop(z, t_final, dt)[1])),
        "qpclbf_jax_active_set": qpclbf_jax.jit(jax.vmap(lambda z: ours_closed_loop(z, t_final, dt, controller_active_set)[1])),
    }
    compile_s, best, per_round = timed_side_by_side(fns, (z0s,), rounds=rounds, rotate=True)
    ratio = paired_ratio(per_round, "cbfpy", "qpclbf_jax")
    steps = batch * int(round(t_final / dt))
    timing = {
        "batch": batch, "t_final_s": t_final, "dt_s": dt, "rounds": rounds, "compile_s": compile_s, "best_run_s": best,
        "member_steps_per_s": {k: steps / v for k, v in best.items()},
        "ratio_cbfpy_over_qpclbf_jax_median_paired": ratio,
        "ratio_cbfpy_over_qpclbf_jax_active_set_median_paired": paired_ratio(per_round, "cbfpy", "qpclbf_jax_active_set"),
        "ratio_by_round": [r["cbfpy"] / r["qpclbf_jax"] for r in per_round],
        "paths": ("qpclbf_jax: solver='auto', one input -> the closed form of the core (clip to the interval); "
                  "qpclbf_jax_active_set: the same QP through the exact active-set solver ActiveSetQP; "
                  "cbfpy: qpax interior point, hard QP, solver_tol 1e-10"),
    }
    print(json.dumps(timing, indent=1))
    result = {
        "benchmark": "cbfpy ACC safety filter cross-check",
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "device": str(jax.devices()[0]), "cpu_count": os.cpu_count(), "platform": platform.platform(), "quick": args.quick,
        "timing_note": ("timed in one process, the two vmapped closed loops in interleaved, rotated rounds; the machine "
                        "was shared with other jobs (2 cores, several processes), so absolute times are noisy and only the "
                        "paired ratio within a round is meaningful"),
        "same_qp": ("min |u - u_nom|^2 s.t. -Lgh u <= Lfh + 5 h, U_MIN <= u <= U_MAX; cbfpy relax_qp=False (qpax "
                    "interior point, solver_tol 1e-10), qpclbf_jax closed form (one input: clip to the interval)"),
        "versions": {"cbfpy": getattr(cbfpy, "__version__", "0.1.0"), "jax": jax.__version__, "qpclbf_jax": qpclbf_jax.__version__},
        "agreement": agreement, "timing": timing,
    }
    pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    print("wrote", args.out)


if __name__ == "__main__":
    main()
