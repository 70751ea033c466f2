"""Fuzz test of the QP core's statuses: every `solved` verifies, nothing is ever non-finite.

Problems come in categories (well-conditioned, duplicate/parallel/zero rows, weakly active rows,
cond(H) = 1e8, entries scaled over 1e-8..1e8, rank-deficient H + 1e-12 I, certified infeasible,
non-PD H, and NaN/+inf/-inf in each argument), batched with `vmap`. The scaled KKT residual is
recomputed here in NumPy, independently of the solver's own check.

Run as a script (`python tests/test_qp_fuzz.py [per_category]`) to print the status counts.
"""

import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import qpclbf_jax.qp as qp

SHAPES = [(1, 2), (2, 4), (3, 5), (4, 8)]
STATUS_NAMES = ["solved", "relaxed", "max_iter", "inaccurate", "invalid_input"]
STATUS = {name: int(getattr(qp.QPStatus, name)._value) for name in STATUS_NAMES}
KKT_LIMIT = 1e-6  # the acceptance threshold of issue #18 on the scaled KKT residual


# ---------------------------------------------------------------------------- problem generator


def _spd(rng, batch, n, cond):
    """SPD matrices with eigenvalues log-spaced over [1/cond, 1] and random eigenvectors."""
    Q, _ = np.linalg.qr(rng.normal(size=(batch, n, n)))
    if n == 1:
        ev = np.ones((batch, 1))
    else:
        ev = np.exp(-np.log(cond) * rng.permuted(np.linspace(0, 1, n)[None].repeat(batch, 0), axis=1))
    return np.einsum("bij,bj,bkj->bik", Q, ev, Q)


def _feasible(rng, H, n, k, z_scale=1.0):
    batch = H.shape[0]
    c = rng.normal(size=(batch, n)) * 3
    A = rng.normal(size=(batch, k, n))
    z0 = rng.normal(size=(batch, n)) * z_scale
    b = np.einsum("bkn,bn->bk", A, z0) + rng.exponential(size=(batch, k))
    return c, A, b


def _category(name, rng, batch, n, k):
    """(H, c, A, b, feasible-by-construction) of one category."""
    H = _spd(rng, batch, n, 1e2)
    if name == "random":
        c, A, b = _feasible(rng, H, n, k)
    elif name == "duplicate_rows":
        c, A, b = _feasible(rng, H, n, k)
        A[:, -1], b[:, -1] = A[:, 0], b[:, 0]
    elif name == "parallel_rows":
        c, A, b = _feasible(rng, H, n, k)
        s = np.exp(rng.normal(size=(batch, 1)))
        A[:, -1] = s * A[:, 0]
        b[:, -1] = s[:, 0] * b[:, 0] + rng.choice([0.0, 1.0], size=batch) * rng.exponential(size=batch)
    elif name == "zero_rows":
        c, A, b = _feasible(rng, H, n, k)
        A[:, -1] = 0
        b[:, -1] = rng.choice([0.0, 1.0], size=batch) * rng.exponential(size=batch)
    elif name == "weakly_active":
        # Built from its KKT point: rows S active with lambda > 0, rows W active with lambda = 0
        # (weakly active), the rest slack; c = -H z* - A_S^T lambda_S.
        A = rng.normal(size=(batch, k, n))
        z_star = rng.normal(size=(batch, n))
        n_strong = n // 2
        lam = np.zeros((batch, k))
        lam[:, :n_strong] = rng.exponential(size=(batch, n_strong)) + 0.1
        c = -np.einsum("bij,bj->bi", H, z_star) - np.einsum("bkn,bk->bn", A, lam)
        slack = rng.exponential(size=(batch, k)) + 0.1
        slack[:, :n] = 0
        b = np.einsum("bkn,bn->bk", A, z_star) + slack
    elif name == "cond_1e8":
        H = _spd(rng, batch, n, 1e8)
        c, A, b = _feasible(rng, H, n, k)
    elif name == "scaled":
        # Variables and rows scaled by 10^U(-8, 8), plus an overall scale of the objective.
        c, A, b = _feasible(rng, H, n, k)
        d = 10.0 ** rng.uniform(-8, 8, size=(batch, n))
        e = 10.0 ** rng.uniform(-8, 8, size=(batch, k))
        f = 10.0 ** rng.uniform(-8, 8, size=(batch, 1))
        H = f[..., None] * d[:, :, None] * H * d[:, None, :]
        c = f * d * c
        A = e[..., None] * A * d[:, None, :]
        b = e * b
    elif name == "rank_deficient":
        r = max(1, n // 2)
        R = rng.normal(size=(batch, r, n))
        H = np.einsum("bri,brj->bij", R, R) + 1e-12 * np.eye(n)
        c, A, b = _feasible(rng, H, n, k)
    elif name == "infeasible":
        # A certified infeasible system: y >= 0 with A^T y = 0 and b^T y < 0.
        c, A, b = _feasible(rng, H, n, k)
        y = rng.exponential(size=(batch, k)) * (rng.random((batch, k)) < 0.6)
        y[:, -1] = 1 + rng.exponential(size=batch)
        A[:, -1] = -np.einsum("bk,bkn->bn", y[:, :-1], A[:, :-1]) / y[:, -1:]
        gap = np.einsum("bk,bk->b", y[:, :-1], b[:, :-1])
        b[:, -1] = -(gap + 0.1 + rng.exponential(size=batch)) / y[:, -1]
        return H, c, A, b, False
    elif name in ("H_neg_identity", "H_zero", "H_indefinite"):
        c, A, b = _feasible(rng, H, n, k)
        if name == "H_neg_identity":
            H = -np.broadcast_to(np.eye(n), H.shape).copy()
        elif name == "H_zero":
            H = np.zeros_like(H)
        else:
            H = H.copy()
            ev, Q = np.linalg.eigh(H)
            ev[:, 0] = -ev[:, -1] * rng.uniform(1e-3, 1, size=batch)
            H = np.einsum("bij,bj,bkj->bik", Q, ev, Q)
        return H, c, A, b, None
    elif name.startswith("nonfinite_"):
        _, arg, kind = name.split("_")
        c, A, b = _feasible(rng, H, n, k)
        value = {"nan": np.nan, "posinf": np.inf, "neginf": -np.inf}[kind]
        target = {"H": H, "c": c, "A": A, "b": b}[arg]
        flat = target.reshape(batch, -1)
        flat[np.arange(batch), rng.integers(flat.shape[1], size=batch)] = value
        if arg == "H":
            # The same value at the mirrored entry too, so symmetrising cannot cancel it.
            H = np.where(np.isfinite(H), H, value)
            H = np.where(np.isfinite(np.swapaxes(H, 1, 2)), H, value)
        # b = +inf is the documented absent row: a valid, feasible problem.
        return H, c, A, b, (True if (arg, kind) == ("b", "posinf") else None)
    else:
        raise ValueError(name)
    return H, c, A, b, True


FEASIBLE_CATEGORIES = [
    "random", "duplicate_rows", "parallel_rows", "zero_rows", "weakly_active", "cond_1e8",
    "scaled", "rank_deficient",
]
CATEGORIES = FEASIBLE_CATEGORIES + ["infeasible", "H_neg_identity", "H_zero", "H_indefinite"] + [
    f"nonfinite_{arg}_{kind}" for arg in "HcAb" for kind in ("nan", "posinf", "neginf")
]


# ------------------------------------------------------------------- independent scaled KKT check


def scaled_kkt_residual(H, c, A, b, z, lam):
    """Scaled KKT residual in [0, 1] of (z, lam), per problem (NumPy, float64, batched).

    Each part is a residual divided by the sum of the magnitudes that make it up, so it is 1
    when everything cancels by chance and ~eps for an exact answer:
    stationarity |Hz + c + A^T lam| / t with t = |H||z| + |c| + |A|^T|lam|; primal (A z - b)_+ / s
    with s = |b| + |A|(|z| + t / diag(H));
    multiplier sign and complementarity through each multiplier's share of the stationarity
    scale, w_i = |lam_i| max_j |A_ij| / t_j: sign max(w_i [lam_i < 0]), complementarity
    min(w_i, |res_i| / s_i) for lam_i > 0. Rows with b = +inf are absent.
    """
    H, c, A, b, z, lam = (np.asarray(x, np.float64) for x in (H, c, A, b, z, lam))
    present = b < np.inf
    A = np.where(present[..., None], A, 0.0)
    b = np.where(present, b, 0.0)
    lam = np.where(present, lam, 0.0)
    Hs = 0.5 * (H + np.swapaxes(H, 1, 2))

    def ratio(num, den):
        return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.where(num > 0, np.inf, 0.0))

    g = np.einsum("bij,bj->bi", Hs, z) + c + np.einsum("bkn,bk->bn", A, lam)
    t = np.einsum("bij,bj->bi", np.abs(Hs), np.abs(z)) + np.abs(c) + np.einsum("bkn,bk->bn", np.abs(A), np.abs(lam))
    zeta = ratio(t, np.abs(np.diagonal(Hs, axis1=1, axis2=2)))
    res = np.einsum("bkn,bn->bk", A, z) - b
    s = np.abs(b) + np.einsum("bkn,bn->bk", np.abs(A), np.abs(z) + zeta)
    primal = ratio(np.maximum(res, 0), s).max(axis=1, initial=0)
    stat = ratio(np.abs(g), t).max(axis=1, initial=0)
    share = np.abs(lam) * ratio(np.abs(A), t[:, None, :]).max(axis=2, initial=0)
    sign = np.where(lam < 0, share, 0).max(axis=1, initial=0)
    comp = np.where(lam > 0, np.minimum(share, ratio(np.abs(res), s)), 0).max(axis=1, initial=0)
    return np.maximum.reduce([primal, stat, sign, comp])


# ---------------------------------------------------------------------------------- the runner


def _solver(name):
    return {"dual": qp.ActiveSetQP(), "enumerate": qp.ActiveSetQP(method="enumerate"),
            "pg": qp.ProjectedGradientQP()}[name]


_JITTED = {}


def _solve(solver_name, H, c, A, b):
    key = (solver_name, H.shape, H.dtype)
    if key not in _JITTED:
        solver = _solver(solver_name)
        _JITTED[key] = jax.jit(jax.vmap(lambda *p: solver.solve(*p)))
    return _JITTED[key](H, c, A, b)


def run_fuzz(per_category, seed=0, solvers=("dual", "enumerate", "pg"), dtypes=(np.float64, np.float32),
             shapes=SHAPES):
    """Solve every category at every shape; return one record per (solver, dtype, shape, category)."""
    rng = np.random.default_rng(seed)
    records = []
    for n, k in shapes:
        problems = {name: _category(name, rng, per_category, n, k) for name in CATEGORIES}
        # One compilation per (solver, shape, dtype): all categories go in one batch.
        names = list(problems)
        H, c, A, b = (np.concatenate([problems[m][i] for m in names]) for i in range(4))
        for solver_name in solvers:
            for dtype in dtypes:
                args = [jnp.asarray(x, dtype) for x in (H, c, A, b)]
                sol = jax.block_until_ready(_solve(solver_name, *args))
                z, lam = np.asarray(sol.z, np.float64), np.asarray(sol.multipliers, np.float64)
                status = np.asarray(sol.status._value)
                finite_out = (
                    np.isfinite(z).all(1) & np.isfinite(lam).all(1) & np.isfinite(np.asarray(sol.violation))
                )
                # The residual of the problem the solver saw (its dtype's rounding of the data).
                Hd, cd, Ad, bd = (np.asarray(x, np.float64) for x in args)
                with np.errstate(all="ignore"):
                    kkt = scaled_kkt_residual(Hd, cd, Ad, bd, z, lam)
                for i, name in enumerate(names):
                    sl = slice(i * per_category, (i + 1) * per_category)
                    records.append({
                        "solver": solver_name, "dtype": np.dtype(dtype).name, "shape": (n, k),
                        "category": name, "feasible": problems[name][4],
                        "counts": {s: int((status[sl] == v).sum()) for s, v in STATUS.items()},
                        "nonfinite_out": int((~finite_out[sl]).sum()),
                        "solved_bad_kkt": int(((status[sl] == STATUS["solved"]) & ~(kkt[sl] <= KKT_LIMIT)).sum()),
                        "max_solved_kkt": float(np.max(np.where(status[sl] == STATUS["solved"], kkt[sl], 0))),
                    })
    return records


def summarise(records):
    """Counts per (solver, dtype, category), summed over the shapes."""
    table = {}
    for r in records:
        key = (r["solver"], r["dtype"], r["category"])
        row = table.setdefault(key, {**{s: 0 for s in STATUS_NAMES}, "nonfinite_out": 0, "solved_bad_kkt": 0,
                                     "max_solved_kkt": 0.0})
        for s in STATUS_NAMES:
            row[s] += r["counts"][s]
        row["nonfinite_out"] += r["nonfinite_out"]
        row["solved_bad_kkt"] += r["solved_bad_kkt"]
        row["max_solved_kkt"] = max(row["max_solved_kkt"], r["max_solved_kkt"])
    return table


def failures(records):
    """Every violation of the acceptance rules, as readable strings."""
    out = []
    for r in records:
        where = f"{r['solver']} {r['dtype']} {r['shape']} {r['category']}"
        if r["nonfinite_out"]:
            out.append(f"{where}: {r['nonfinite_out']} non-finite outputs")
        if r["dtype"] == "float64" and r["solved_bad_kkt"]:
            out.append(f"{where}: {r['solved_bad_kkt']} solved with scaled KKT residual > {KKT_LIMIT:g} "
                       f"(max {r['max_solved_kkt']:.2e})")
        if r["feasible"] is None and r["counts"]["solved"] + r["counts"]["relaxed"] + r["counts"]["inaccurate"]:
            out.append(f"{where}: invalid input reported {r['counts']}")
        if r["feasible"] and r["counts"]["relaxed"] and r["dtype"] == "float64":
            out.append(f"{where}: {r['counts']['relaxed']} feasible problems reported relaxed")
    return out


def _print_table(records):
    table = summarise(records)
    print(f"{'solver':9} {'dtype':7} {'category':22} " + " ".join(f"{s:>13}" for s in STATUS_NAMES)
          + f" {'nonfinite':>9} {'bad-solved':>10} {'max-kkt':>9}")
    for (solver, dtype, cat), row in table.items():
        print(f"{solver:9} {dtype:7} {cat:22} " + " ".join(f"{row[s]:13d}" for s in STATUS_NAMES)
              + f" {row['nonfinite_out']:9d} {row['solved_bad_kkt']:10d} {row['max_solved_kkt']:9.1e}")


# ------------------------------------------------------------------------------------ the tests


def test_fuzz_statuses_fast():
    # The default path (dual method) in both dtypes at one shape, so it compiles twice:
    # 24 categories x 128 = 3,072 problems per dtype.
    records = run_fuzz(per_category=128, seed=1, solvers=("dual",), shapes=[(3, 5)])
    assert sum(sum(r["counts"].values()) for r in records) == 2 * 3072
    assert failures(records) == []


@pytest.mark.slow
def test_fuzz_statuses_1e5():
    # 24 categories x 4 shapes x 1050 = 100,800 problems, each solved by 3 paths in 2 dtypes.
    records = run_fuzz(per_category=1050, seed=2)
    _print_table(records)
    assert failures(records) == []


if __name__ == "__main__":
    jax.config.update("jax_enable_x64", True)
    per = int(sys.argv[1]) if len(sys.argv) > 1 else 100
    chosen = tuple(sys.argv[2].split(",")) if len(sys.argv) > 2 else ("dual", "enumerate", "pg")
    recs = run_fuzz(per, seed=2, solvers=chosen)  # seed 2: the slow test's problems at 1050
    _print_table(recs)
    for f in failures(recs):
        print("FAIL", f)
