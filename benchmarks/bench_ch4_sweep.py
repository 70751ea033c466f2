"""Chapter 4 sweep benchmark: flexible joint, disturbance scale x parameter error (>= 100 members, 20 s), both controllers,
one vmapped call each; compile and run timed apart; ratio of each to a NumPy per-step loop of the same controller, measured
in the same run on a subset and extrapolated.

    python benchmarks/bench_ch4_sweep.py [--quick] [--t-final 20] [--grid 10] [--out FILE.json]

NumPy loops: the baseline QP-CLBF/FL with the spec §12 closed forms (`numpy_baseline` below), and the proposed controller with
networks off (`_numpy_ch4.numpy_proposed`), whose virtual-input derivatives, nested forward-mode JVPs in JAX, are derived
symbolically with sympy at import and lambdified into NumPy functions (tests/test_ch4_numpy_reference.py checks it against
`simulate`).
"""

import argparse
import functools
import itertools
import json
import os
import platform
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _numpy_ch4 import flexible_joint_parameters, numpy_proposed, parameters_of  # noqa: E402  (benchmarks/, the script's folder)

from qpclbf_jax.experiments._build import build_controller, build_plant, build_reference  # noqa: E402
from qpclbf_jax.experiments._ch4 import ScaledDisturbance, table_metrics  # noqa: E402
from qpclbf_jax.experiments._schema import load_scenario  # noqa: E402
from qpclbf_jax.sim import SinusoidDisturbance, simulate  # noqa: E402


def make_sweep(controller, plant, t_final, dt):
    dist = SinusoidDisturbance(jnp.array([3.0, 5.0]), jnp.array([8.0, 5.0]), offset=jnp.array([3.0, 3.0]))
    nominal0 = controller.model.plant

    def member(delta, scale):
        ctrl = eqx.tree_at(lambda c: c.model.plant, controller, nominal0.scaled(1.0 / (1.0 + delta)))
        tr = simulate(
            plant,
            ctrl,
            jnp.array([0.2, 0.2, 0.0, 0.0]),
            t_final=t_final,
            dt=dt,
            disturbance=ScaledDisturbance(dist, scale),
            save_every=round(t_final / dt),
        )
        return table_metrics(tr)

    return jax.jit(jax.vmap(member))


# --------------------------------------------------------------------------------------------- NumPy reference (baseline)
def numpy_baseline(
    delta,
    scale,
    t_final,
    dt,
    P_eps,
    decay,
    I=1.0,
    J=1.0,
    mgl=9.81,
    K=15.0,
    bound=2 * np.pi / 5,
    a_hd=20.0,
    a_h=100.0,
    u_max=1000.0,
    w=(1e4, 1e4, 1.0),
):
    """Per-step NumPy loop of QP-CLBF/FL (spec §12 closed forms, 3-variable QP by active-set enumeration, RK4, ZOH).

    Returns `(rms_e1, fallbacks)`: `fallbacks` counts the samples where no active set passed the tolerance tests
    (ill-conditioned first samples); the loop then applies v = 0, and the benchmark reports the count with its timing.
    """
    In, Jn, mn, Kn = (v / (1 + delta) for v in (I, J, mgl, K))
    F = np.diag(np.ones(3), 1)
    G = np.array([0.0, 0.0, 0.0, 1.0])
    H = np.diag(2 * np.asarray(w))
    Hinv = np.linalg.inv(H)
    subsets = [list(s) for k in range(4) for s in itertools.combinations(range(5), k)]
    fallbacks = 0

    def qp(A, b):
        nonlocal fallbacks
        best = None
        for S in subsets:
            if S:
                AS = A[S]
                if np.linalg.matrix_rank(AS) < len(S):
                    continue
                lam = np.linalg.solve(AS @ Hinv @ AS.T, -b[S])
                z = -Hinv @ AS.T @ lam
            else:
                lam, z = np.zeros(0), np.zeros(3)
            # relative tolerances: the RES-CLF row carries eps^-3-scaled numbers (~1e6)
            tol = 1e-8 * (1 + np.abs(b).max())
            if np.all(lam >= -1e-9 * (1 + np.abs(lam).max(initial=0))) and np.all(A @ z <= b + tol):
                cost = z @ H @ z
                if best is None or cost < best[0]:
                    best = (cost, z)
        if best is None:
            fallbacks += 1
            return np.zeros(3)
        return best[1]

    def field(t, x, u):
        q1, q2, q1d, q2d = x
        d = scale * np.array([3 + 3 * np.sin(8 * t), 3 + 5 * np.sin(5 * t)])
        return np.array([q1d, q2d, (d[0] - mgl * np.sin(q1) - K * (q1 - q2)) / I, (u + d[1] + K * (q1 - q2)) / J])

    x = np.array([0.2, 0.2, 0.0, 0.0])
    steps = round(t_final / dt)
    sum_e2 = 0.0
    for k in range(steps):
        t = k * dt
        q1, q2, q1d, q2d = x
        y = np.array([q1, q1d, -mn / In * np.sin(q1) - Kn / In * (q1 - q2), -mn / In * np.cos(q1) * q1d - Kn / In * (q1d - q2d)])
        a = mn / In * np.sin(q1) * (q1d**2 + mn / In * np.cos(q1) + Kn / In) + Kn / In * (q1 - q2) * (
            Kn / In + Kn / Jn + mn / In * np.cos(q1)
        )
        b = Kn / (In * Jn)
        yd = np.array([(np.pi / 4) * 2.0**j * np.sin(2 * t + j * np.pi / 2) for j in range(5)])
        eps = y - yd[:4]
        V = eps @ P_eps @ eps
        LFV, LGV = 2 * (P_eps @ eps) @ (F @ eps), 2 * (P_eps @ eps) @ G
        offset = (yd[4] - a) / b
        acc0 = Kn / Jn * (q1 - q2) + offset / Jn
        coef = 1 / (Jn * b)
        h1, h2 = q2 + bound, bound - q2
        A = np.array([[-1, 0, LGV], [0, 0, coef], [0, 0, -coef], [0, -1, 1 / b], [0, -1, -1 / b]])
        bb = np.array(
            [-LFV - decay * V, -acc0 - a_hd * q2d + a_h * h2, acc0 + a_hd * q2d + a_h * h1, u_max - offset, u_max + offset]
        )
        mu = qp(A, bb)[2]
        u = mu / b + offset
        sum_e2 += eps[0] ** 2
        k1 = field(t, x, u)
        k2 = field(t + dt / 2, x + dt / 2 * k1, u)
        k3 = field(t + dt / 2, x + dt / 2 * k2, u)
        k4 = field(t + dt, x + dt * k3, u)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return np.sqrt(sum_e2 / steps), fallbacks


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--t-final", type=float, default=20.0)
    parser.add_argument("--dt", type=float, default=1e-3)
    parser.add_argument("--grid", type=int, default=10, help="grid points per axis (members = grid^2)")
    parser.add_argument("--numpy-members", type=int, default=2)
    parser.add_argument("--numpy-t-final", type=float, default=1.0)
    parser.add_argument("--out", default=None, help="default: benchmarks/results/ch4_sweep.json (quick: results/quick/)")
    args = parser.parse_args()
    load_at_start = os.getloadavg()[0]
    t_final, grid = (1.0, 3) if args.quick else (args.t_final, args.grid)
    sc = load_scenario("ch4-sweep-flexible-joint")
    plant, nominal, reference = build_plant(sc.plant), build_plant(sc.model), build_reference(sc.reference)
    de, ds = np.meshgrid(np.linspace(0.0, 0.9, grid), np.linspace(0.0, 2.25, grid), indexing="ij")
    de, ds = jnp.asarray(de.ravel()), jnp.asarray(ds.ravel())
    steps = round(t_final / args.dt)
    rows = {}
    for variant in sc.variants:
        ctrl = build_controller(variant, nominal, reference, args.dt)
        sweep = make_sweep(ctrl, plant, t_final, args.dt)
        t0 = time.perf_counter()
        compiled = sweep.lower(de, ds).compile()
        compile_s = time.perf_counter() - t0
        run_s = float("inf")
        for _ in range(2):  # best of 2 (the NumPy loop below is best of 2 too)
            t0 = time.perf_counter()
            out = jax.block_until_ready(compiled(de, ds))
            run_s = min(run_s, time.perf_counter() - t0)
        rows[variant["label"]] = {
            "members": int(de.size),
            "compile_s": compile_s,
            "run_s": run_s,
            "sim_steps_per_s": de.size * steps / run_s,
            "median_rms_e1": float(np.median(out["rms_e1"])),
            "safe_members": int(np.sum(np.asarray(out["violation"]) <= 1e-6)),
        }
        print(
            f"{variant['label']:>28}: {de.size} members x {steps} steps: compile {compile_s:6.1f} s, run {run_s:7.2f} s, "
            f"{de.size * steps / run_s:12,.0f} steps/s"
        )
        # NumPy per-step loop of the same controller, in this run: a subset of members over a shorter horizon.
        common = dict(t_final=args.numpy_t_final, dt=args.dt)
        if variant["type"] == "qp_clbf_fl":
            numpy_loop = functools.partial(
                numpy_baseline, **common, P_eps=np.asarray(ctrl.clf.P_gamma), decay=float(ctrl.clf.decay_rate)
            )
        elif variant["type"] == "backstepping_tvr_qp":
            numpy_loop = functools.partial(
                numpy_proposed, **common, plant=flexible_joint_parameters(plant), params=parameters_of(ctrl)
            )
        else:
            continue
        np_members = [(0.4, 1.0), (0.0, 0.0), (0.9, 2.25)][: args.numpy_members]
        np_s, np_fallbacks = float("inf"), 0
        for _ in range(2):
            t0 = time.perf_counter()
            for delta, scale in np_members:
                result = numpy_loop(delta, scale)
                np_fallbacks += result[1] if isinstance(result, tuple) else 0
            np_s = min(np_s, time.perf_counter() - t0)
        np_steps = len(np_members) * round(args.numpy_t_final / args.dt)
        np_rate = np_steps / np_s
        row = rows[variant["label"]]
        row.update(
            numpy_steps_measured=np_steps,
            numpy_seconds=np_s,
            numpy_steps_per_s=np_rate,
            numpy_qp_fallback_samples=np_fallbacks // 2,  # per pass: samples where the baseline loop's enumeration found no set
            numpy_extrapolated_s=de.size * steps / np_rate,
            ratio_vs_numpy=(de.size * steps / np_rate) / run_s,
            ratio_vs_numpy_including_compile=(de.size * steps / np_rate) / (run_s + compile_s),
        )
        print(
            f"{'NumPy per-step loop':>28}: {np_rate:,.0f} steps/s -> extrapolated {de.size * steps / np_rate:,.0f} s; "
            f"ratio {row['ratio_vs_numpy']:.0f}x (run), {row['ratio_vs_numpy_including_compile']:.0f}x (with compile)"
        )
    info = {
        "device": str(jax.devices()[0]),
        "cpu_count": __import__("os").cpu_count(),
        "dtype": "float64",
        "jax": jax.__version__,
        "python": platform.python_version(),
        "t_final": t_final,
        "dt": args.dt,
        "grid": grid,
        "quick": args.quick,
        "note": "disturbance without the noise term (the NumPy loops cannot reproduce JAX's PRNG); each row's ratio is to a "
        "NumPy per-step loop of that controller (the proposed one with networks off: sympy-derived virtual-input "
        "derivatives, QP by active-set enumeration), timed on a subset and extrapolated (best of 2 on both sides)",
        "load_average_1min_at_start": load_at_start,
        "rows": rows,
    }
    print(json.dumps({k: v for k, v in info.items() if k != "rows"}))
    results = Path(__file__).resolve().parent / "results"
    out_path = Path(args.out) if args.out else (results / "quick" if args.quick else results) / "ch4_sweep.json"
    out_path.parent.mkdir(parents=True, exist_ok=True)
    with open(out_path, "w") as f:
        json.dump(info, f, indent=1)
    print(f"wrote {out_path}")


if __name__ == "__main__":
    main()
