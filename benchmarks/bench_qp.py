"""Benchmark of the QP layer: ActiveSetQP vs qpax, ElastiQP, cvxpy+OSQP, with a Clarabel reference.

For each shape (n x k) = 1x2, 2x4, 3x5, 4x8, one batch of random feasible QPs
(SPD H, b = A z0 + s, s >= 0) is solved by

- ours: `jax.jit(jax.vmap(ActiveSetQP().solve))`, float64 and float32 (compile timed apart);
- qpax: `jax.jit(jax.vmap(qpax.solve_qp))` (PDIP) at its default tolerance and at a tight one;
- ElastiQP (`elastiqp.jax.solve`, dual active set, L1-elastic with a large penalty so that it is
  exact on feasible problems; float64 only; its FFI vmaps sequentially);
- cvxpy + OSQP (eps 1e-10, polish) in a per-problem Python loop on a subset, extrapolated;
- Clarabel (tol 1e-10 + an active-set polish in numpy) as the accuracy reference.

Times are `min` over repeats of `block_until_ready`, in microseconds per problem.
Usage: `python benchmarks/bench_qp.py [--quick] [--out benchmarks/results/qp.json]`.
"""

import argparse
import datetime
import importlib.metadata
import json
import os
import platform
import time
import timeit
import warnings

import jax

jax.config.update("jax_enable_x64", True)

import clarabel  # noqa: E402
import cvxpy as cp  # noqa: E402
import elastiqp.jax as ejax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import qpax  # noqa: E402
import scipy.sparse as sp  # noqa: E402

import qpclbf_jax.qp as qp  # noqa: E402

SHAPES = [(1, 2), (2, 4), (3, 5), (4, 8)]


def random_problems(rng, batch, n, k, cond=1e2):
    R = rng.normal(size=(batch, n, n))
    H = np.einsum("bji,bjk->bik", R, R) / n
    H += np.eye(n) * (np.linalg.eigvalsh(H)[:, -1:, None] / cond + 1e-3)
    c = rng.normal(size=(batch, n)) * 3.0
    A = rng.normal(size=(batch, k, n))
    z0 = rng.normal(size=(batch, n))
    b = np.einsum("bkn,bn->bk", A, z0) + rng.exponential(size=(batch, k))
    return H, c, A, b


def time_min(fn, repeat):
    return min(
        timeit.repeat(lambda: jax.block_until_ready(fn()), number=1, repeat=repeat)
    )


def compile_and_time(f, args, repeat):
    t0 = time.perf_counter()
    jax.block_until_ready(f(*args))
    first = time.perf_counter() - t0
    run = time_min(lambda: f(*args), repeat)
    return first, run


_CL = clarabel.DefaultSettings()
_CL.verbose = False
_CL.tol_gap_abs = _CL.tol_gap_rel = _CL.tol_feas = 1e-10


def clarabel_ref(H, c, A, b):
    n, k = H.shape[0], A.shape[0]
    res = clarabel.DefaultSolver(
        sp.csc_matrix(np.triu(H)),
        c,
        sp.csc_matrix(A),
        b,
        [clarabel.NonnegativeConeT(k)],
        _CL,
    ).solve()
    x, lam = np.array(res.x), np.array(res.z)
    act = lam > 1e-7 * (1 + lam.max())
    K = np.block([[H, A[act].T], [A[act], np.zeros((act.sum(), act.sum()))]])
    try:
        z = np.linalg.solve(K, np.concatenate([-c, b[act]]))[:n]
    except np.linalg.LinAlgError:
        return x
    ok = (A @ z - b).max() <= 1e-9 * (1 + np.abs(b).max())
    return z if ok else x


def cvxpy_osqp(H, c, A, b):
    z = cp.Variable(H.shape[0])
    prob = cp.Problem(
        cp.Minimize(0.5 * cp.quad_form(z, cp.psd_wrap(H)) + c @ z), [A @ z <= b]
    )
    prob.solve(
        solver=cp.OSQP, eps_abs=1e-10, eps_rel=1e-10, polish=True, max_iter=100_000
    )
    return z.value


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--quick", action="store_true", help="1,000-problem batches, fewer repeats"
    )
    parser.add_argument(
        "--out", default=os.path.join(os.path.dirname(__file__), "results", "qp.json")
    )
    args = parser.parse_args()
    batch = 1_000 if args.quick else 10_000
    repeat = 3 if args.quick else 7
    n_loop = 50 if args.quick else 200
    rng = np.random.default_rng(0)
    results = []
    for n, k in SHAPES:
        H, c, A, b = random_problems(rng, batch, n, k)
        row = {"n": n, "k": k, "batch": batch}
        print(f"--- {n}x{k}, batch {batch}")

        # Reference: Clarabel + polish, every problem.
        t0 = time.perf_counter()
        z_ref = np.stack([clarabel_ref(H[i], c[i], A[i], b[i]) for i in range(batch)])
        row["clarabel_loop_us"] = (time.perf_counter() - t0) / batch * 1e6

        ours_f = jax.jit(jax.vmap(lambda *p: qp.ActiveSetQP().solve(*p)))
        for dtype in (np.float64, np.float32):
            P = [jnp.asarray(x, dtype) for x in (H, c, A, b)]
            first, run = compile_and_time(ours_f, P, repeat)
            sol = ours_f(*P)
            z = np.asarray(sol.z, np.float64)
            tag = "ours_f64" if dtype == np.float64 else "ours_f32"
            row[tag] = {
                "compile_s": first,
                "us_per_problem": run / batch * 1e6,
                "max_err_vs_clarabel": float(np.abs(z - z_ref).max()),
                "solved_fraction": float(np.mean(np.asarray(sol.status._value) == 0)),
            }
            if dtype == np.float64:
                z_ours = z
            else:
                row[tag]["max_err_vs_ours_f64"] = float(np.abs(z - z_ours).max())
            print(tag, row[tag])

        for tol, name in ((1e-5, "qpax_default_tol"), (1e-10, "qpax_tight_tol")):
            for dtype in (np.float64, np.float32):
                if dtype == np.float32 and tol < 1e-6:
                    continue  # float32 cannot reach a 1e-10 tolerance
                f = jax.jit(
                    jax.vmap(
                        lambda Q, q, G, h, tol=tol: qpax.solve_qp(
                            Q,
                            q,
                            jnp.zeros((0, Q.shape[0]), Q.dtype),
                            jnp.zeros((0,), Q.dtype),
                            G,
                            h,
                            solver_tol=tol,
                            max_iter=50,
                        )
                    )
                )
                P = [jnp.asarray(x, dtype) for x in (H, c, A, b)]
                first, run = compile_and_time(f, P, repeat)
                out = f(*P)
                z = np.asarray(out[0], np.float64)
                conv = np.asarray(out[4])
                tag = f"{name}_{'f64' if dtype == np.float64 else 'f32'}"
                bad = ~np.isfinite(z).all(axis=1)
                row[tag] = {
                    "solver_tol": tol,
                    "compile_s": first,
                    "us_per_problem": run / batch * 1e6,
                    "max_err_vs_ours": float(np.nanmax(np.abs(z - z_ours))),
                    "max_err_vs_clarabel": float(np.nanmax(np.abs(z - z_ref))),
                    "converged_fraction": float(conv.astype(bool).mean()),
                    "nonfinite_count": int(bad.sum()),
                    "speedup_ours_f64_vs_this": (run / batch * 1e6)
                    / row["ours_f64"]["us_per_problem"],
                }
                print(tag, row[tag])

        # ElastiQP: L1-elastic min ½x'Qx + q'x + penalty·t, Gx - t <= h, t >= 0; a penalty far above
        # every multiplier makes it exact on feasible problems. Float64 only; vmap is sequential.
        f = jax.jit(
            jax.vmap(
                lambda Q, q, G, h: (
                    ejax.solve(Q, q, G, h, 1e6, eps_abs=1e-10, target_kappa=0.0).x
                )
            )
        )
        P = [jnp.asarray(x) for x in (H, c, A, b)]
        first, run = compile_and_time(f, P, repeat)
        z = np.asarray(f(*P))
        row["elastiqp_das_f64"] = {
            "compile_s": first,
            "us_per_problem": run / batch * 1e6,
            "max_err_vs_ours": float(np.abs(z - z_ours).max()),
            "max_err_vs_clarabel": float(np.abs(z - z_ref).max()),
            "speedup_ours_f64_vs_this": (run / batch * 1e6)
            / row["ours_f64"]["us_per_problem"],
        }
        print("elastiqp", row["elastiqp_das_f64"])

        # cvxpy + OSQP: a fresh problem per QP (the naive loop), on a subset, extrapolated.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            t0 = time.perf_counter()
            zs = np.stack([cvxpy_osqp(H[i], c[i], A[i], b[i]) for i in range(n_loop)])
            t = time.perf_counter() - t0
        row["cvxpy_osqp_loop_f64"] = {
            "problems_timed": n_loop,
            "extrapolated_from_subset": True,
            "us_per_problem": t / n_loop * 1e6,
            "max_err_vs_ours": float(np.abs(zs - z_ours[:n_loop]).max()),
            "max_err_vs_clarabel": float(np.abs(zs - z_ref[:n_loop]).max()),
            "speedup_ours_f64_vs_this": (t / n_loop * 1e6)
            / row["ours_f64"]["us_per_problem"],
        }
        print("cvxpy+osqp", row["cvxpy_osqp_loop_f64"])
        results.append(row)

    versions = {
        p: importlib.metadata.version(p)
        for p in (
            "jax",
            "jaxlib",
            "equinox",
            "qpax",
            "elastiqp",
            "cvxpy",
            "osqp",
            "clarabel",
            "numpy",
        )
    }
    out = {
        "benchmark": "qp",
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(
            timespec="seconds"
        ),
        "device": str(jax.devices()[0]),
        "device_kind": jax.devices()[0].device_kind,
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "quick": args.quick,
        "timing": "min over repeats of block_until_ready, microseconds per problem; compile_s is the "
        "first call (trace + compile + one run)",
        "dtype_note": "ours and qpax in float64 and float32; ElastiQP, OSQP and Clarabel float64 only",
        "reference": "Clarabel tol 1e-10 followed by a numpy KKT solve on its active set",
        "versions": versions,
        "results": results,
    }
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump(out, fh, indent=2)
    print("wrote", args.out)


if __name__ == "__main__":
    main()
