"""Tests of the QP layer: exactness vs Clarabel, degenerate/infeasible cases, gradients, KKT."""

import itertools
import subprocess
import sys
import time

import clarabel
import equinox as eqx
import hypothesis.extra.numpy as hnp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import HealthCheck, example, given, settings, strategies as st

import qpclbf_jax.qp as qp

# x64 comes from tests/conftest.py.

SHAPES = [(1, 2), (2, 4), (3, 5), (4, 8)]


@pytest.fixture(autouse=True)
def _strict_promotion():
    # The QP kernels must not rely on implicit dtype promotion or rank broadcasting (STYLE.md §8).
    with jax.numpy_dtype_promotion("strict"), jax.numpy_rank_promotion("raise"):
        yield


# ---------------------------------------------------------------- problem generators & references


def random_problems(rng, batch, n, k, *, cond=1e2, c_scale=3.0):
    """Feasible random QPs: SPD H = R^T R/n + eps I, b = A z0 + s with s >= 0 (exponential)."""
    R = rng.normal(size=(batch, n, n))
    H = np.einsum("bji,bjk->bik", R, R) / n
    H += np.eye(n) * (np.linalg.eigvalsh(H)[:, -1:, None] / cond + 1e-3)
    c = rng.normal(size=(batch, n)) * c_scale
    A = rng.normal(size=(batch, k, n))
    z0 = rng.normal(size=(batch, n))
    b = np.einsum("bkn,bn->bk", A, z0) + rng.exponential(size=(batch, k))
    return H, c, A, b


_CLARABEL = clarabel.DefaultSettings()
_CLARABEL.verbose = False
# 1e-12 sometimes ends in InsufficientProgress on these tiny problems; 1e-10 is the tightest
# setting that always reports Solved. The active-set polish below then makes it exact.
_CLARABEL.tol_gap_abs = _CLARABEL.tol_gap_rel = _CLARABEL.tol_feas = 1e-10


def clarabel_qp(H, c, A, b):
    """Clarabel, then a numpy KKT solve on its active set (kept only when it verifies)."""
    n, k = H.shape[0], A.shape[0]
    solver = clarabel.DefaultSolver(
        sp.csc_matrix(np.triu(H)),
        c,
        sp.csc_matrix(A),
        b,
        [clarabel.NonnegativeConeT(k)],
        _CLARABEL,
    )
    res = solver.solve()
    x, lam = np.array(res.x), np.array(res.z)
    act = lam > 1e-7 * (1 + lam.max())
    K = np.block([[H, A[act].T], [A[act], np.zeros((act.sum(), act.sum()))]])
    try:
        sol = np.linalg.solve(K, np.concatenate([-c, b[act]]))
    except np.linalg.LinAlgError:
        return x, False
    z, lam_act = sol[:n], sol[n:]
    ok = (A @ z - b).max(initial=0) <= 1e-9 * (1 + np.abs(b).max()) and lam_act.min(
        initial=0
    ) >= -1e-9
    return (z, True) if ok else (x, False)


def enumeration_reference(H, c, A, b):
    """Exact, independent NumPy reference: the KKT point over every active set of <= n rows.

    Used where Clarabel's own active-set polish does not verify (then raw Clarabel at tol 1e-10
    is only ~1e-5..1 accurate on these random problems, so it cannot referee a 1e-8 check).
    """
    n, k = H.shape[0], A.shape[0]
    for size in range(min(n, k) + 1):
        for S in itertools.combinations(range(k), size):
            S = list(S)
            K = np.block([[H, A[S].T], [A[S], np.zeros((size, size))]])
            try:
                sol = np.linalg.solve(K, np.concatenate([-c, b[S]]))
            except np.linalg.LinAlgError:
                continue
            z, lam = sol[:n], sol[n:]
            if (A @ z - b).max(initial=0) <= 1e-10 * (1 + np.abs(b).max()) and lam.min(initial=0) >= -1e-10:
                return z
    raise AssertionError("no KKT point found by enumeration")


def elastic_reference(H, c, A, b, w):
    """Exact reference of the documented relaxation min ½zᵀHz + cᵀz + ½w‖s‖² s.t. Az - s ≤ b.

    By enumeration of the violated set S (k ≤ 3 here): z solves (H + w A_SᵀA_S) z = -c + w A_Sᵀ b_S
    and S must be exactly the rows with Az - b > 0. (Clarabel is only ~1e-5 accurate on these
    problems, whose multipliers w·s reach 5e5.)
    """
    k = A.shape[0]
    for S in itertools.product([False, True], repeat=k):
        S = np.array(S)
        z = np.linalg.solve(H + w * A[S].T @ A[S], -c + w * A[S].T @ b[S])
        res = A @ z - b
        if (res[S] >= -1e-12).all() and (res[~S] <= 1e-12).all():
            return z
    raise AssertionError("no consistent violated set")


# Jitted once at module level: every test that reuses a (batch, shape, dtype) reuses the compilation,
# so batch tests all use BATCH problems and always pass a mask.
BATCH = 1000


@jax.jit
def _solve_batch(H, c, A, b, mask):
    return jax.vmap(lambda *p: qp.ActiveSetQP().solve(*p))(H, c, A, b, mask)


def solve_batch(H, c, A, b, mask=None):
    if mask is None:
        mask = np.ones(np.shape(b), bool)
    return _solve_batch(H, c, A, b, mask)


@jax.jit
def solve_batch_pg(H, c, A, b):
    return jax.vmap(lambda *p: qp.ProjectedGradientQP().solve(*p))(H, c, A, b)


solve_one = eqx.filter_jit(qp.solve_qp)


def _status(sol):
    return np.asarray(sol.status._value)


SOLVED = int(qp.QPStatus.solved._value)
RELAXED = int(qp.QPStatus.relaxed._value)
MAX_ITER = int(qp.QPStatus.max_iter._value)


def _check_vs_clarabel(n, k, batch, seed):
    rng = np.random.default_rng(seed)
    H, c, A, b = random_problems(rng, batch, n, k)
    t0 = time.perf_counter()
    sol = jax.block_until_ready(solve_batch(H, c, A, b))
    t_ours = time.perf_counter() - t0
    t0 = time.perf_counter()
    refs = [clarabel_qp(H[i], c[i], A[i], b[i]) for i in range(batch)]
    t_ref = time.perf_counter() - t0
    z_ref = np.stack([r[0] for r in refs])
    polished = np.array([r[1] for r in refs])
    err = np.abs(np.asarray(sol.z) - z_ref).max(axis=1)
    print(
        f"{n}x{k}: {batch} QPs, ours {t_ours:.2f} s (incl. compile), Clarabel loop {t_ref:.2f} s"
    )
    assert (_status(sol) == SOLVED).all()
    assert polished.mean() > 0.995
    assert err[polished].max() <= 1e-8
    # Where Clarabel's polish did not verify, raw Clarabel is not accurate enough to referee:
    # compare with the exact enumeration instead, and check ours is no worse than Clarabel's point.
    z_ours = np.asarray(sol.z)
    for i in np.nonzero(~polished)[0]:
        z_enum = enumeration_reference(H[i], c[i], A[i], b[i])
        assert np.abs(z_ours[i] - z_enum).max() <= 1e-8
        cost = lambda z: 0.5 * z @ H[i] @ z + c[i] @ z
        assert cost(z_ours[i]) <= cost(z_ref[i]) + 1e-9 * (1 + abs(cost(z_ref[i])))
    print(f"{n}x{k}: max |Δz| {err[polished].max():.2e} vs polished Clarabel ({polished.sum()} problems), "
          f"{(~polished).sum()} checked against the exact enumeration")
    assert (np.asarray(sol.violation) == 0).all()


# ------------------------------------------------------------------------------------ exactness


@pytest.mark.parametrize("n,k", SHAPES)
def test_matches_clarabel(n, k):
    _check_vs_clarabel(n, k, BATCH, seed=n * 100 + k)


@pytest.mark.slow
@pytest.mark.parametrize("n,k", SHAPES)
def test_matches_clarabel_10k(n, k):
    _check_vs_clarabel(n, k, 10_000, seed=7 + n * 100 + k)


def test_enumerate_method_agrees_with_dual():
    rng = np.random.default_rng(3)
    H, c, A, b = random_problems(rng, BATCH, 2, 4)
    enum = jax.jit(jax.vmap(lambda *p: qp.ActiveSetQP(method="enumerate").solve(*p)))(
        H, c, A, b
    )
    dual = solve_batch(H, c, A, b)
    assert (_status(enum) == SOLVED).all()
    np.testing.assert_allclose(enum.z, dual.z, atol=1e-10)
    np.testing.assert_allclose(enum.multipliers, dual.multipliers, atol=1e-8)


def test_projected_gradient_vs_active_set():
    rng = np.random.default_rng(4)
    H, c, A, b = random_problems(rng, BATCH, 4, 8)
    pg = solve_batch_pg(H, c, A, b)
    ex = solve_batch(H, c, A, b)
    st_pg = _status(pg)
    solved = st_pg == SOLVED
    assert solved.mean() > 0.97
    assert not (st_pg == RELAXED).any()  # every problem is feasible
    np.testing.assert_allclose(
        np.asarray(pg.z)[solved], np.asarray(ex.z)[solved], atol=1e-10
    )
    assert np.isfinite(np.asarray(pg.z)).all()


def test_projected_gradient_infeasible_relaxes():
    solver = qp.ProjectedGradientQP()
    H, c = np.eye(2), np.array([0.5, -0.2])
    A = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0]])
    b = np.array([-1.0, -1.0, 2.0])  # x <= -1 and x >= 1
    sol = eqx.filter_jit(solver.solve)(H, c, A, b)
    assert int(sol.status._value) == RELAXED
    np.testing.assert_allclose(sol.z, elastic_reference(H, c, A, b, 1e4), atol=1e-10)


# -------------------------------------------------------------------------- degenerate problems


def _pad3(A, b, mask):
    """Pad to 3 rows with masked dummy rows, so all small cases share one compilation."""
    k = A.shape[0]
    mask = np.ones(k, bool) if mask is None else mask
    pad = 3 - k
    return (
        np.vstack([A, np.zeros((pad, A.shape[1]))]),
        np.append(b, np.zeros(pad)),
        np.append(mask, np.zeros(pad, bool)),
    )


def _degenerate_cases():
    """(name, H, c, A, b, mask, expected z) with expected z by hand or from an equivalent QP."""
    H = np.array([[2.0, 0.3], [0.3, 1.0]])
    c = np.array([-4.0, -3.0])
    base_A = np.array([[1.0, 1.0], [1.0, -1.0]])
    base_b = np.array([1.0, 0.5])
    z_base = clarabel_qp(H, c, base_A, base_b)[0]
    cases = [
        (
            "zero row",
            np.vstack([base_A, [0.0, 0.0]]),
            np.append(base_b, 0.0),
            None,
            z_base,
        ),
        (
            "zero row b>0",
            np.vstack([base_A, [0.0, 0.0]]),
            np.append(base_b, 3.0),
            None,
            z_base,
        ),
        (
            "duplicate rows",
            np.vstack([base_A, base_A[:1]]),
            np.append(base_b, base_b[0]),
            None,
            z_base,
        ),
        (
            "parallel rows",
            np.vstack([base_A, 3 * base_A[:1]]),
            np.append(base_b, 3 * base_b[0]),
            None,
            z_base,
        ),
        (
            "parallel looser",
            np.vstack([base_A, 2 * base_A[:1]]),
            np.append(base_b, 5.0),
            None,
            z_base,
        ),
        (
            "all masked",
            base_A,
            base_b,
            np.array([False, False]),
            np.linalg.solve(H, -c),
        ),
        (
            "masked NaN row",
            np.vstack([base_A, [np.nan, 1.0]]),
            np.append(base_b, np.nan),
            np.array([True, True, False]),
            z_base,
        ),
        (
            "b=+inf row",
            np.vstack([base_A, [5.0, 1.0]]),
            np.append(base_b, np.inf),
            None,
            z_base,
        ),
        (
            "three rows through optimum",
            np.vstack([base_A, [2.0, 0.0]]),
            np.append(base_b, 2 * z_base[0]),
            None,
            z_base,
        ),
    ]
    return [(name, H, c, A, b, m, z) for name, A, b, m, z in cases]


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_degenerate_cases(dtype):
    atol = 1e-10 if dtype == np.float64 else 1e-4
    for name, H, c, A, b, mask, z_expected in _degenerate_cases():
        A, b, mask = _pad3(A, b, mask)
        args = [jnp.asarray(x, dtype) for x in (H, c, A, b)]
        sol = solve_one(*args, jnp.asarray(mask))
        assert sol.z.dtype == dtype, name
        assert int(sol.status._value) == SOLVED, name
        assert (
            np.isfinite(np.asarray(sol.z)).all()
            and np.isfinite(np.asarray(sol.multipliers)).all()
        ), name
        np.testing.assert_allclose(sol.z, z_expected, atol=atol, err_msg=name)
        lam = np.asarray(sol.multipliers, np.float64)
        A64 = np.where(np.isfinite(A), A, 0.0)
        assert (lam[~mask] == 0).all(), name
        stationarity = H @ np.asarray(sol.z, np.float64) + c + A64.T @ lam
        assert np.abs(stationarity).max() <= (1e-8 if dtype == np.float64 else 1e-3), (
            name
        )


def _infeasible_cases():
    H = np.array([[2.0, 0.3], [0.3, 1.0]])
    c = np.array([-4.0, -3.0])
    return [
        (
            "opposite half-planes",
            H,
            c,
            np.array([[1.0, 0.0], [-1.0, 0.0]]),
            np.array([-1.0, -1.0]),
        ),
        (
            "zero row b<0",
            H,
            c,
            np.array([[1.0, 1.0], [0.0, 0.0]]),
            np.array([1.0, -0.5]),
        ),
        (
            "triangle",
            H,
            c,
            np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, -1.0]]),
            np.array([-1.0, -1.0, -1.0]),
        ),
        (
            "far apart",
            H,
            c,
            np.array([[1.0, 2.0], [-1.0, -2.0], [1.0, -1.0]]),
            np.array([-50.0, -50.0, 1.0]),
        ),
    ]


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_infeasible_relaxed(dtype):
    w = 1e4
    for name, H, c, A, b in _infeasible_cases():
        A_p, b_p, mask = _pad3(A, b, None)
        args = [jnp.asarray(x, dtype) for x in (H, c, A_p, b_p)]
        sol = solve_one(*args, jnp.asarray(mask))
        assert int(sol.status._value) == RELAXED, name
        assert sol.z.dtype == dtype
        for leaf in (sol.z, sol.multipliers, sol.violation):
            assert np.isfinite(np.asarray(leaf)).all(), name
        assert float(sol.violation) > 0
        ref = elastic_reference(H, c, A, b, w)
        # float32: the relaxed KKT system has condition ~ w·‖A‖²/λ_min(H) (6e4 in "far apart",
        # whose multipliers are 5e5), so only ~1e-1 absolute accuracy can be asked there.
        rtol = 1e-7 if dtype == np.float64 else 1e-1
        np.testing.assert_allclose(sol.z, ref, rtol=rtol, atol=rtol, err_msg=name)
        s = np.maximum(A @ np.asarray(sol.z, np.float64) - b, 0)
        np.testing.assert_allclose(
            np.asarray(sol.multipliers)[: len(b)],
            w * s,
            rtol=max(rtol, 1e-6),
            atol=rtol * w,
        )
        np.testing.assert_allclose(sol.violation, s.max(), rtol=max(rtol, 1e-6))


def test_infeasible_batch_mixed_with_feasible():
    # Under vmap the relaxation loop runs only for the infeasible elements' sake; feasible ones
    # must come out unchanged (exact) and the infeasible one relaxed.
    rng = np.random.default_rng(5)
    H, c, A, b = random_problems(rng, BATCH, 2, 3)
    ref = solve_batch(H, c, A, b)
    A[3] = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0]])
    b[3] = np.array([-1.0, -1.0, 0.0])
    sol = solve_batch(H, c, A, b)
    st_ = _status(sol)
    assert st_[3] == RELAXED and (np.delete(st_, 3) == SOLVED).all()
    np.testing.assert_allclose(
        np.delete(np.asarray(sol.z), 3, 0),
        np.delete(np.asarray(ref.z), 3, 0),
        atol=1e-14,
    )


def test_float32_random_matches_float64():
    rng = np.random.default_rng(6)
    H, c, A, b = random_problems(rng, BATCH, 3, 5, cond=20.0)
    sol32 = solve_batch(*(x.astype(np.float32) for x in (H, c, A, b)))
    sol64 = solve_batch(H, c, A, b)
    assert sol32.z.dtype == jnp.float32 and sol32.multipliers.dtype == jnp.float32
    assert np.isfinite(np.asarray(sol32.z)).all()
    ok = _status(sol32) == SOLVED
    assert ok.mean() > 0.99
    scale = 1 + np.abs(np.asarray(sol64.z)).max(axis=1)
    assert (np.abs(np.asarray(sol32.z) - np.asarray(sol64.z)).max(axis=1) / scale)[
        ok
    ].max() < 1e-3


# ------------------------------------------------------------------------------------ masking


def test_mask_equals_deleting_rows():
    rng = np.random.default_rng(8)
    H, c, A, b = random_problems(rng, BATCH, 3, 5)
    mask = rng.random((BATCH, 5)) < 0.6
    sol = solve_batch(H, c, A, b, mask)
    # Masked rows replaced by a row that can never bind: same solution expected.
    A2 = np.where(mask[..., None], A, 0.0)
    b2 = np.where(mask, b, 1.0)
    ref = solve_batch(H, c, A2, b2)
    np.testing.assert_allclose(sol.z, ref.z, atol=1e-12)
    assert (np.asarray(sol.multipliers)[~mask] == 0).all()


# ----------------------------------------------------------------------------- closed form


def _random_scalar_problems(rng, batch):
    psi0 = rng.normal(size=batch) * 2
    psi1 = rng.normal(size=batch) * 2
    psi1[::7] = 0.0  # the psi1 = 0 branch
    l = np.exp(rng.normal(size=batch))
    lo = -np.abs(rng.normal(size=batch)) * 2
    up = np.abs(rng.normal(size=batch)) * 2
    lo[::5] = rng.normal(size=batch)[::5] * 0.1  # often binding
    up[::5] = lo[::5] + np.abs(rng.normal(size=batch)[::5]) * 0.1
    return psi0, psi1, l, lo, up


def test_closed_form_matches_active_set():
    rng = np.random.default_rng(9)
    psi0, psi1, l, lo, up = _random_scalar_problems(rng, BATCH)
    cf = jax.jit(jax.vmap(qp.solve_scalar_slack_qp))(psi0, psi1, l, lo, up)
    H, c, A, b = jax.vmap(qp.scalar_slack_standard_form)(psi0, psi1, l, lo, up)
    ex = solve_batch(H, c, A, b)
    assert (_status(cf) == SOLVED).all() and (_status(ex) == SOLVED).all()
    np.testing.assert_allclose(cf.z, ex.z, atol=1e-10)
    np.testing.assert_allclose(cf.multipliers, ex.multipliers, atol=1e-10)


def test_closed_form_special_values():
    sol = qp.solve_scalar_slack_qp(
        1.0, 0.0, 10.0, -1.0, 1.0
    )  # psi1 = 0: v = 0, rho = psi0
    np.testing.assert_allclose(sol.z, [0.0, 1.0])
    np.testing.assert_allclose(sol.multipliers, [20.0, 0.0, 0.0])
    sol = qp.solve_scalar_slack_qp(-1.0, 3.0, 10.0, -1.0, 1.0)  # CLF inactive
    np.testing.assert_allclose(sol.z, [0.0, 0.0])
    sol = qp.solve_scalar_slack_qp(
        1.0, 1.0, 1.0, -jnp.inf, jnp.inf
    )  # unbounded interval
    np.testing.assert_allclose(sol.z, [-0.5, 0.5])
    sol32 = qp.solve_scalar_slack_qp(
        *(np.float32(x) for x in (1.0, 1e-13, 1.0, -1.0, 1.0))
    )
    assert sol32.z.dtype == jnp.float32 and np.isfinite(np.asarray(sol32.z)).all()


def test_intersect_intervals_rule():
    lo, up, relaxed = qp.intersect_intervals(-1.0, 1.0, 0.5, 3.0)
    assert (float(lo), float(up), bool(relaxed)) == (0.5, 1.0, False)
    lo, up, relaxed = qp.intersect_intervals(
        -1.0, 1.0, 2.0, 3.0
    )  # soft above hard: upper end
    assert (float(lo), float(up), bool(relaxed)) == (1.0, 1.0, True)
    lo, up, relaxed = qp.intersect_intervals(
        -1.0, 1.0, -5.0, -2.0
    )  # soft below: lower end
    assert (float(lo), float(up), bool(relaxed)) == (-1.0, -1.0, True)
    lo, up, relaxed = qp.intersect_intervals(
        -1.0, 1.0, 0.6, 0.2
    )  # soft rows contradict
    assert bool(relaxed) and float(lo) == float(up) == pytest.approx(0.4)
    lo, up = qp.intersect_bounds(
        jnp.array([-1.0, 0.2, 9.0]),
        jnp.array([3.0, 1.0]),
        jnp.array([True, True, False]),
    )
    assert (float(lo), float(up)) == (0.2, 1.0)


def test_closed_form_relaxed_reports_soft_violation():
    sol = qp.solve_scalar_slack_qp(
        1.0, 2.0, 5.0, 2.0, 3.0, hard_lower=-1.0, hard_upper=1.0
    )
    assert int(sol.status._value) == RELAXED
    assert float(sol.z[0]) == 1.0
    assert float(sol.violation) == pytest.approx(1.0)
    for leaf in jax.tree.leaves(sol):
        assert np.isfinite(np.asarray(leaf)).all()


# ------------------------------------------------------------------------------------ gradients


def _fd_grad(f, x, eps=1e-6):
    x = np.asarray(x, np.float64)
    g = np.zeros_like(x)
    for i in np.ndindex(x.shape):
        e = np.zeros_like(x)
        e[i] = eps
        g[i] = (f(x + e) - f(x - e)) / (2 * eps)
    return g


def _objective_35(H, c, A, b, w, wz, wl):
    sol = qp.ActiveSetQP(relax_weight=w).solve(H, c, A, b)
    return jnp.dot(wz, sol.z) + 0.5 * jnp.dot(wl, sol.multipliers**2)


# One compilation each, shared by every gradient test (all use n = 3, k = 5); values for the
# finite differences come from the primal output of the jvp, to save a compilation.
_grad_35 = jax.jit(jax.grad(_objective_35, argnums=(0, 1, 2, 3, 4)))
_jvp_35 = jax.jit(lambda p, t: jax.jvp(_objective_35, p, t))


def _obj_35(H, c, A, b, w, wz, wl):
    args = (H, c, A, b, w, wz, wl)
    return _jvp_35(args, tuple(np.zeros(np.shape(x)) for x in args))[0]


def _gradient_problem(rng, relaxed):
    n, k = 3, 5
    if relaxed:
        # Robustly infeasible (x, y, z <= -1 and x + y + z >= 1: an open condition on A, b), so
        # finite differences stay on the relaxed branch; the fifth row is loose.
        H = np.array([[2.0, 0.3, 0.0], [0.3, 1.0, 0.1], [0.0, 0.1, 1.5]])
        c = np.array([-1.0, 0.5, 0.2])
        A = np.vstack([np.eye(3), -np.ones((1, 3)), rng.normal(size=(1, n))])
        b = np.array([-1.0, -1.0, -1.0, -1.0, 5.0])
        return H, c, A, b
    # A non-degenerate point: some rows active with multipliers well away from 0.
    for _ in range(100):
        H, c, A, b = (x[0] for x in random_problems(rng, 1, n, k))
        s = _solve_35(H, c, A, b, np.ones(k, bool))
        lam, res = np.asarray(s.multipliers), np.asarray(A @ s.z - b)
        active = lam > 1e-3
        if (
            1 <= active.sum() <= 2
            and (res[~active] < -1e-3).all()
            and (lam[active] > 1e-2).all()
        ):
            return H, c, A, b
    raise AssertionError("no non-degenerate problem drawn")


@pytest.mark.parametrize("relaxed", [False, True])
def test_gradients_match_finite_differences(relaxed):
    rng = np.random.default_rng(10)
    H, c, A, b = _gradient_problem(rng, relaxed)
    n, k = A.shape[1], A.shape[0]
    w = np.array(30.0 if relaxed else 1e4)
    wz, wl = rng.normal(size=n), rng.normal(size=k)
    sol = _solve_35(H, c, A, b, np.ones(k, bool))
    assert int(sol.status._value) == (RELAXED if relaxed else SOLVED)
    args = [H, c, A, b, w]
    grads = _grad_35(*args, wz, wl)
    for i, g in enumerate(grads):

        def fi(x, i=i):
            a = list(args)
            a[i] = x
            return float(_obj_35(*a, wz, wl))

        # Relaxed: lambda = w s ~ 3e2, so round-off needs a larger step (central FD error ~ eps^2).
        g_fd = _fd_grad(fi, args[i], eps=1e-4 if (relaxed or i == 4) else 1e-6)
        if (
            i == 0
        ):  # only the symmetric part of H matters: compare symmetrised gradients
            g, g_fd = 0.5 * (g + g.T), 0.5 * (g_fd + g_fd.T)
        if i == 4 and not relaxed:
            assert float(g) == 0.0  # w does not enter a feasible QP's solution
        np.testing.assert_allclose(g, g_fd, rtol=1e-5, atol=1e-7)
    # forward mode agrees with reverse mode
    tangents = [rng.normal(size=np.shape(x)) for x in args]
    _, jvp = _jvp_35(
        tuple(args) + (wz, wl), tuple(tangents) + (np.zeros(n), np.zeros(k))
    )
    np.testing.assert_allclose(
        jvp, sum(np.sum(g * t) for g, t in zip(grads, tangents, strict=True)), rtol=1e-9
    )


def test_gradients_finite_at_degenerate_points():
    # Zero and duplicate rows: singular subsets must not poison the gradient (where-NaN trap).
    rng = np.random.default_rng(11)
    for _ in range(20):
        H, c, A, b = (x[0] for x in random_problems(rng, 1, 3, 5))
        A[4], b[4] = 0.0, 1.0
        A[3], b[3] = A[2], b[2]
        grads = _grad_35(H, c, A, b, np.array(1e4), np.ones(3), np.ones(5))
        for g in grads:
            assert np.isfinite(np.asarray(g)).all()


@pytest.mark.slow
def test_gradients_finite_under_vmap_and_degeneracy():
    rng = np.random.default_rng(11)
    H, c, A, b = random_problems(rng, 64, 3, 5)
    A[:, 4] = 0.0
    b[:, 4] = 1.0
    A[:, 3] = A[:, 2]
    b[:, 3] = b[:, 2]

    def loss(H, c, A, b):
        sol = jax.vmap(lambda *p: qp.ActiveSetQP().solve(*p))(H, c, A, b)
        return jnp.sum(sol.z**2)

    grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3)))(H, c, A, b)
    for g in grads:
        assert np.isfinite(np.asarray(g)).all()


def test_closed_form_gradients():
    args = (0.8, -1.3, 2.0, -0.1, 0.3)  # non-degenerate, v clipped at the lower bound
    args2 = (0.8, -1.3, 2.0, -1.0, 1.5)  # interior
    for a in (args, args2):

        def f(*x):
            s = qp.solve_scalar_slack_qp(*x)
            return s.z[0] + 0.7 * s.z[1] + 0.1 * jnp.sum(s.multipliers)

        g = jax.grad(f, argnums=(0, 1, 2, 3, 4))(*a)
        for i in range(5):

            def fi(x, i=i, a=a):
                aa = list(a)
                aa[i] = float(x)
                return float(f(*aa))

            np.testing.assert_allclose(
                g[i], _fd_grad(fi, np.array(a[i])), rtol=1e-5, atol=1e-8
            )


# ------------------------------------------------------------------------- property-based (KKT)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_row_exponents_from_the_bits_match_frexp(dtype):
    # EquilibratedRows reads exponents off the bits (jnp.frexp is ~25 operations, copied by XLA into every reader).
    from qpclbf_jax.qp._base import EquilibratedRows, frexp_exponent, round_log2_exponent

    info = np.finfo(dtype)
    rng = np.random.default_rng(3)
    x = np.concatenate([10.0 ** rng.uniform(np.log10(info.tiny), np.log10(info.max), 20000), [0.0, info.tiny, info.max]])
    sqrt2 = np.sqrt(dtype(2))
    x = np.concatenate([x, [np.nextafter(sqrt2, dtype(0)), sqrt2, np.nextafter(sqrt2, dtype(2))]]).astype(dtype)
    m, e = np.frexp(x)
    np.testing.assert_array_equal(np.asarray(jax.jit(frexp_exponent)(jnp.asarray(x))), e)
    normal = x >= info.tiny
    k = np.asarray(jax.jit(round_log2_exponent)(jnp.asarray(x[normal])))
    np.testing.assert_array_equal(k, (e - (m < np.sqrt(dtype(0.5))))[normal])
    # The scales are exact powers of two that bring each row's norm into [2^-1/2, 2^1/2), from 1e-30 to 1e30.
    A = (rng.normal(size=(500, 4, 3)) * 10.0 ** rng.uniform(-30, 30, (500, 4, 1))).astype(dtype)
    b = rng.normal(size=(500, 4)).astype(dtype)
    rows = jax.jit(jax.vmap(lambda A, b: EquilibratedRows(A, b, jnp.ones(4, bool)).f))(A, b)
    f = np.asarray(rows).astype(np.float64)
    np.testing.assert_array_equal(np.frexp(f)[0], 0.5)
    norm = np.linalg.norm(A.astype(np.float64), axis=-1) * f
    assert (norm >= np.sqrt(0.5) * (1 - 1e-6)).all() and (norm < np.sqrt(2) * (1 + 1e-6)).all()


@jax.jit
def _solve_35(H, c, A, b, mask):
    return qp.ActiveSetQP().solve(H, c, A, b, mask)


# Entries in [1e-3, 3] or exactly 0; each row (a_i, b_i) then multiplied by 10^e_i, e_i in [-150, 150], so rows are
# tiny or huge against H (~0.1..30). The rows are equilibrated inside the solve (`EquilibratedRows`), so every such
# problem is well posed and must come back `solved` with the KKT conditions holding, checked on the unit-scale problem
# (z and the multipliers 10^{e_i} lam_i, which is what the conditions are for rows a_i / 10^{e_i}).
_floats = st.one_of(st.just(0.0), st.floats(1e-3, 3.0), st.floats(-3.0, -1e-3))
_PINNED_A = np.full((5, 3), 1.30788072e-130)  # rows hypothesis found when rows were not equilibrated: then `inaccurate`


@settings(
    max_examples=60,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(
    R=hnp.arrays(np.float64, (3, 3), elements=_floats),
    c=hnp.arrays(np.float64, (3,), elements=_floats),
    A=hnp.arrays(np.float64, (5, 3), elements=_floats),
    z0=hnp.arrays(np.float64, (3,), elements=_floats),
    s=hnp.arrays(np.float64, (5,), elements=st.floats(0.0, 3.0)),
    mask=hnp.arrays(np.bool_, (5,)),
    e=hnp.arrays(np.int64, (5,), elements=st.integers(-150, 150)),
)
@example(R=np.zeros((3, 3)), c=np.zeros(3), A=_PINNED_A, z0=-np.ones(3), s=np.zeros(5), mask=np.ones(5, bool),
         e=np.zeros(5, np.int64))
@example(R=np.zeros((3, 3)), c=np.zeros(3), A=np.ones((5, 3)), z0=-np.ones(3), s=np.zeros(5), mask=np.ones(5, bool),
         e=np.full(5, -21))  # rows ~1e-21, the magnitude of the other badly scaled case found before
def test_kkt_conditions_hold(R, c, A, z0, s, mask, e):
    H = R.T @ R + 0.1 * np.eye(3)
    b = A @ z0 + s
    row_scale = 10.0 ** e.astype(float)
    sol = _solve_35(H, c, A * row_scale[:, None], b * row_scale, mask)
    assert int(sol.status._value) == SOLVED, int(sol.status._value)
    z, lam = np.asarray(sol.z), np.asarray(sol.multipliers) * row_scale
    scale = 1 + np.abs(c).max() + np.abs(b).max() + np.abs(A).max() * np.abs(z).max()
    tol = 1e-8 * scale * (1 + np.abs(lam).max())
    res = np.where(mask, A @ z - b, 0.0)
    assert np.abs(H @ z + c + A.T @ lam).max() <= tol  # stationarity
    assert res.max() <= tol  # primal feasibility
    assert lam.min() >= 0 and (lam[~mask] == 0).all()  # dual feasibility
    assert np.abs(lam * res).max() <= tol * (
        1 + np.abs(lam).max()
    )  # complementary slackness


@pytest.mark.parametrize("row_norm", [1.30788072e-130, 1e-21, 1e21, 1e150])
def test_badly_scaled_rows_match_clarabel(row_norm):
    """Rows of norm `row_norm` against an H of order 1: solved, and equal to Clarabel on the rows rescaled to unit norm.

    The first problem is the one hypothesis found (five equal rows): its multiplier may sit on any of the rows, so the
    comparison is of z and of A^T lam, the force the rows exert (unique).
    """
    rng = np.random.default_rng(3)
    cases = [(0.1 * np.eye(3), np.zeros(3), np.ones((5, 3)), -3.0 * np.ones(5))]
    H, c, A, b = random_problems(rng, 1, 3, 5)
    cases.append((H[0], c[0] - 5 * A[0].sum(0), A[0], b[0]))  # c pushes z into the rows: some are active
    for H, c, A_unit, b_unit in cases:
        sigma = row_norm / np.linalg.norm(A_unit, axis=1)
        sol = _solve_35(H, c, A_unit * sigma[:, None], b_unit * sigma, np.ones(5, bool))
        assert int(sol.status._value) == SOLVED, int(sol.status._value)
        z_ref, verified = clarabel_qp(H, c, A_unit, b_unit)
        if not verified:  # Clarabel's active-set polish is singular on equal rows: the exact enumeration instead
            z_ref = enumeration_reference(H, c, A_unit, b_unit)
        lam_unit = np.asarray(sol.multipliers) * sigma
        np.testing.assert_allclose(np.asarray(sol.z), z_ref, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(A_unit.T @ lam_unit, -(H @ z_ref + c), rtol=1e-8, atol=1e-8)
        assert np.abs(lam_unit).max() > 0.05  # rows are active: the multipliers' unscaling is tested


# ----------------------------------------------------------------------- compilation & errors


def test_no_recompilation_when_values_change():
    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def run(solver, H, c, A, b, mask):
        return solver.solve(H, c, A, b, mask)

    rng = np.random.default_rng(12)
    for i in range(3):
        H, c, A, b = (jnp.asarray(x[0]) for x in random_problems(rng, 1, 2, 3))
        mask = jnp.asarray(rng.random(3) < 0.7)
        run(qp.ActiveSetQP(relax_weight=10.0**i), H, c, A, b, mask)


@pytest.mark.parametrize(
    "args,match",
    [
        (
            (np.eye(2)[0], np.zeros(2), np.zeros((1, 2)), np.zeros(1)),
            r"`H` must be a square matrix",
        ),
        (
            (np.zeros((2, 3)), np.zeros(2), np.zeros((1, 2)), np.zeros(1)),
            r"`H` must be a square matrix",
        ),
        (
            (np.eye(2), np.zeros(3), np.zeros((1, 2)), np.zeros(1)),
            r"`c` must have shape \(2,\)",
        ),
        (
            (np.eye(2), np.zeros(2), np.zeros((1, 3)), np.zeros(1)),
            r"`A` must have shape \(k, 2\)",
        ),
        (
            (np.eye(2), np.zeros(2), np.zeros(2), np.zeros(1)),
            r"`A` must have shape \(k, 2\)",
        ),
        (
            (np.eye(2), np.zeros(2), np.zeros((1, 2)), np.zeros(2)),
            r"`b` must have shape \(1,\)",
        ),
    ],
)
def test_shape_errors(args, match):
    with pytest.raises(ValueError, match=match):
        qp.solve_qp(*args)
    with pytest.raises(ValueError, match=match):
        qp.ProjectedGradientQP().solve(*args)


def test_mask_shape_error():
    with pytest.raises(ValueError, match=r"`row_mask` must have shape \(1,\)"):
        qp.solve_qp(
            np.eye(2), np.zeros(2), np.zeros((1, 2)), np.zeros(1), np.ones(3, bool)
        )
    with pytest.raises(ValueError, match="method"):
        qp.ActiveSetQP(method="simplex")


def test_no_rows():
    sol = qp.solve_qp(
        np.eye(2) * 2, np.array([2.0, -4.0]), np.zeros((0, 2)), np.zeros(0)
    )
    np.testing.assert_allclose(sol.z, [-1.0, 2.0])
    assert sol.multipliers.shape == (0,)


def test_exports_have_docstrings():
    for name in qp.__all__:
        obj = getattr(qp, name)
        assert obj.__doc__, name


def test_import_does_not_change_jax_config():
    code = (
        "import jax; before = (jax.config.jax_enable_x64, jax.config.jax_numpy_dtype_promotion);"
        "import qpclbf_jax.qp;"
        "after = (jax.config.jax_enable_x64, jax.config.jax_numpy_dtype_promotion);"
        "assert before == after, (before, after)"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


# ------------------------------------------------------------------ statuses you can trust (#18)

INACCURATE = int(qp.QPStatus.inaccurate._value)
INVALID = int(qp.QPStatus.invalid_input._value)


def _invalid_cases():
    H = np.array([[2.0, 0.3], [0.3, 1.0]])
    c = np.array([-4.0, -3.0])
    A = np.array([[1.0, 1.0], [1.0, -1.0], [0.5, 2.0]])
    b = np.array([1.0, 0.5, 3.0])
    cases = []
    for value in (np.nan, np.inf, -np.inf):
        for arg in range(4):
            args = [x.copy() for x in (H, c, A, b)]
            if arg == 3 and value == np.inf:
                continue  # b = +inf is the documented absent row
            args[arg].flat[1 if arg == 0 else 0] = value
            if arg == 0:
                args[0][1, 0] = value
            cases.append((f"{['H', 'c', 'A', 'b'][arg]}={value}", *args))
    cases.append(("H=-I", -np.eye(2), c, A, b))
    cases.append(("H=0", np.zeros((2, 2)), c, A, b))
    cases.append(("H indefinite", np.array([[1.0, 2.0], [2.0, 1.0]]), c, A, b))
    cases.append(("H singular", np.array([[1.0, 1.0], [1.0, 1.0]]), c, A, b))
    return cases


@pytest.mark.parametrize("solver", [qp.ActiveSetQP(), qp.ActiveSetQP(method="enumerate"), qp.ProjectedGradientQP()],
                         ids=["dual", "enumerate", "pg"])
def test_invalid_inputs_are_reported_with_zeros(solver):
    solve = eqx.filter_jit(solver.solve)
    for name, H, c, A, b in _invalid_cases():
        for dtype in (np.float64, np.float32):
            sol = solve(*(jnp.asarray(x, dtype) for x in (H, c, A, b)))
            assert int(sol.status._value) == INVALID, (name, dtype)
            for leaf in (sol.z, sol.multipliers, sol.violation):
                assert (np.asarray(leaf) == 0).all(), (name, dtype)
    # An absent row (b = +inf) may hold anything in A; a masked row anything at all.
    H, c, A, b = _invalid_cases()[0][1:]
    H, A, b = np.eye(2), A.copy(), b.copy()
    A[2], b[2] = np.nan, np.inf
    sol = solve(H, c, A, b)
    assert int(sol.status._value) == SOLVED
    A[2], b[2] = np.nan, np.nan
    sol = solve(H, c, A, b, np.array([True, True, False]))
    assert int(sol.status._value) == SOLVED


def test_closed_form_invalid_and_overflow():
    cf = jax.jit(qp.solve_scalar_slack_qp)
    for args in [(np.nan, 1.0, 1.0, -1.0, 1.0), (1.0, np.inf, 1.0, -1.0, 1.0), (1.0, 1.0, 0.0, -1.0, 1.0),
                 (1.0, 1.0, -2.0, -1.0, 1.0), (1.0, 1.0, 1.0, np.inf, 2.0), (1.0, 1.0, 1.0, -1.0, -np.inf),
                 (1.0, 1.0, 1.0, np.nan, 1.0)]:
        sol = cf(*args)
        assert int(sol.status._value) == INVALID, args
        assert all((np.asarray(x) == 0).all() for x in (sol.z, sol.multipliers, sol.violation))
    # psi1 = 1e300: psi1**2 overflows, the closed form returns a wrong (finite) point and the
    # KKT check catches it.
    sol = cf(1.0, 1e300, 1.0, -1.0, 1.0)
    assert int(sol.status._value) == INACCURATE
    assert np.isfinite(np.asarray(sol.z)).all()


def test_scaled_kkt_residual_flags_each_condition():
    from qpclbf_jax.qp._kkt import scaled_kkt_residual

    H, c = np.diag([2.0, 4.0]), np.array([-2.0, -4.0])  # unconstrained minimiser (1, 1)
    A, b, mask = np.array([[1.0, 0.0], [0.0, 1.0]]), np.array([0.5, 2.0]), np.ones(2, bool)
    z, lam = np.array([0.5, 1.0]), np.array([1.0, 0.0])  # exact: row 0 active with lambda 1
    res = lambda z, lam: float(scaled_kkt_residual(H, c, A, b, mask, jnp.asarray(z), jnp.asarray(lam)))
    assert res(z, lam) < 1e-15
    assert res(z + [1e-6, 0], lam) > 1e-7  # primal infeasible
    assert res(z, lam + [1e-6, 0]) > 1e-7  # stationarity
    assert res(z, [1.0, -1e-6]) > 1e-7  # sign (and stationarity)
    # Complementarity alone: the same stationary, feasible (z, lam) with row 0 loosened by 0.1.
    assert float(scaled_kkt_residual(H, c, A, np.array([0.6, 2.0]), mask, jnp.asarray(z), jnp.asarray(lam))) > 1e-2
    # Scale-invariant: the same problem with rows x1e8 and variables x1e-8 gives the same residual.
    d, e = np.array([1e-8, 1e5]), np.array([1e8, 1e-3])
    Hs, cs, As, bs = H / np.outer(d, d), c / d, e[:, None] * A / d[None, :], e * b
    assert abs(float(scaled_kkt_residual(Hs, cs, As, bs, mask, jnp.asarray(z * d + [1e-6 * d[0], 0]),
                                         jnp.asarray(lam / e))) - res(z + [1e-6, 0], lam)) < 1e-12


def test_closed_form_scalar_residual_equals_matrix_form():
    # The closed form's status check is `scaled_kkt_residual` written out in scalars (it fuses under vmap):
    # it must equal the matrix form on arbitrary points, not only at solutions (where both are ~0): the
    # closed form's solutions moved by relative amounts from 1e-14 to 10, arbitrary multipliers, absent rows
    # (infinite ends), magnitudes from 1e-8 to 1e8.
    from qpclbf_jax.qp._closed_form import _standard_form_residual, _standard_form_residual_matrix

    rng = np.random.default_rng(7)
    n = 4000
    scale = lambda: 10.0 ** rng.uniform(-8, 8, n)
    psi0, psi1 = (rng.normal(size=n) * scale() for _ in range(2))
    l = scale()
    lo = -np.abs(rng.normal(size=n)) * scale()
    up = lo + np.abs(rng.normal(size=n)) * scale()
    lo[rng.random(n) < 0.2], up[rng.random(n) < 0.2] = -np.inf, np.inf
    sol = jax.jit(jax.vmap(qp.solve_scalar_slack_qp))(psi0, psi1, l, lo, up)
    assert int(np.sum(np.asarray(sol.status._value) == SOLVED)) > 0.9 * n
    move = lambda a: a * (1 + rng.normal(size=a.shape) * 10.0 ** rng.uniform(-14, 1, a.shape))
    z, lam = move(np.asarray(sol.z)), move(np.asarray(sol.multipliers))
    lam[rng.random((n, 3)) < 0.1] *= -1
    psi0[rng.random(n) < 0.05] = np.inf  # an absent CLF row (never from a valid input: exercises the mask)
    scalar = jax.jit(_standard_form_residual)(psi0, psi1, l, lo, up, z[:, 0], z[:, 1], lam[:, 0], lam[:, 1], lam[:, 2])
    matrix = jax.jit(jax.vmap(_standard_form_residual_matrix))(psi0, psi1, l, lo, up, z, lam)
    scalar, matrix = np.asarray(scalar), np.asarray(matrix)
    assert np.all(np.isfinite(scalar))
    # The draw exercises residuals on both sides of the tolerance that grants `solved`.
    assert (matrix > 1e-6).mean() > 0.2 and (matrix < 1e-12).mean() > 0.2
    # Equal to round-off: residuals that are themselves round-off (~1e-16) differ by the order of operations.
    np.testing.assert_allclose(scalar, matrix, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("n,k", [(1, 2), (2, 4), (3, 5), (4, 8)])
def test_entrywise_kkt_residual_equals_the_stacked_form(n, k):
    # `kkt_residual_of_entries` (the closed form's status check, elementwise so it fuses under vmap) must
    # equal `scaled_kkt_residual` on the stacked matrices at KKT points and away from them: points built to satisfy the KKT conditions (a random
    # active set, tight rows with positive multipliers, c from stationarity), 70 % of them moved by relative
    # amounts from 1e-14 to 10 with some multipliers' signs flipped, masked rows, magnitudes 1e-8 to 1e8.
    from qpclbf_jax.qp._kkt import kkt_residual_of_entries, scaled_kkt_residual

    def entrywise(H, c, A, b, mask, z, lam):
        return kkt_residual_of_entries([list(row) for row in H], list(c), [list(row) for row in A],
                                       list(b), list(mask), list(z), list(lam))

    rng = np.random.default_rng(11 + n)
    m = 2000
    scale = lambda *shape: 10.0 ** rng.uniform(-8, 8, shape)
    L = rng.normal(size=(m, n, n))
    H = (L @ np.swapaxes(L, 1, 2) + 0.1 * np.eye(n)) * scale(m, 1, 1)
    A = rng.normal(size=(m, k, n)) * scale(m, k, 1)
    exists = rng.random((m, k)) < 0.8
    active = exists & (rng.random((m, k)) < 0.5)
    z = rng.normal(size=(m, n)) * scale(m, 1)
    lam = np.where(active, np.abs(rng.normal(size=(m, k))) * scale(m, k), 0.0)
    Az = np.einsum("mkn,mn->mk", A, z)
    b = np.where(active, Az, Az + np.abs(rng.normal(size=(m, k))) * np.abs(Az))
    c = -np.einsum("mij,mj->mi", H, z) - np.einsum("mkn,mk->mn", A, lam)
    A, b = np.where(exists[..., None], A, 0), np.where(exists, b, 0)
    moved = rng.random((m, 1)) < 0.7
    move = lambda a: a * (1 + moved * rng.normal(size=a.shape) * 10.0 ** rng.uniform(-14, 1, a.shape))
    z, lam = move(z), move(lam)
    lam[moved & (rng.random((m, k)) < 0.1)] *= -1
    entries = np.asarray(jax.jit(jax.vmap(entrywise))(H, c, A, b, exists, z, lam))
    stacked = np.asarray(jax.jit(jax.vmap(scaled_kkt_residual))(H, c, A, b, exists, z, lam))
    assert np.all(np.isfinite(entries))
    assert (stacked > 1e-6).mean() > 0.2 and (stacked < 1e-12).mean() > 0.2  # both sides of the `solved` tolerance
    np.testing.assert_allclose(entries, stacked, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("method", ["dual", "enumerate"])
def test_weakly_active_row_gives_the_slack_side_derivative(method):
    # At z* = 0 row 1 is active with lambda 1 and row 0 is active with lambda 0 (weakly active);
    # the dual method adds row 0 first (z_u violates it most), so without the documented rule
    # it would differentiate with row 0 in the set. The documented gradient is that of the QP
    # without row 0: dz/db0 = 0, the right derivative (row 0 loosened).
    H, c = np.diag([2.0, 4.0]), np.array([0.0, -1.0])
    A = np.array([[0.5, 2.0], [0.0, 1.0], [1.0, -3.0]])
    b = np.array([0.0, 0.0, 5.0])
    solver = qp.ActiveSetQP(method=method)
    w = jnp.array([1.0, -1.3])

    def f(b):
        return w @ solver.solve(H, c, A, b).z

    # Under vmap, copies nudged to either side of the kink by rounding-level shifts must all
    # give the same, documented derivative.
    shifts = np.array([0.0, 1e-17, -1e-17, 1e-16, -1e-16])
    bs = b[None] + np.outer(shifts, [1.0, 0.0, 0.0])
    sols = jax.jit(jax.vmap(lambda b: solver.solve(H, c, A, b)))(bs)
    assert (_status(sols) == SOLVED).all()
    gb = jax.jit(jax.vmap(jax.grad(f)))(bs)
    np.testing.assert_allclose(np.asarray(gb), np.broadcast_to([0.0, -1.3, 0.0], gb.shape), atol=1e-12)
    # The right derivative by finite differences agrees; the left one (row tightened) is 2.
    fj = jax.jit(f)
    eps = 1e-6
    right = (float(fj(b + [eps, 0, 0])) - float(fj(b))) / eps
    left = (float(fj(b)) - float(fj(b - [eps, 0, 0]))) / eps
    assert abs(right) < 1e-8 and abs(left - 2.0) < 1e-6
