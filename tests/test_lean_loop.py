"""The closed loop as lean as a hand-written one: unrolled small products and reductions, per-component state."""

import math

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest

from qpclbf_jax._linalg import any_last, dot, matmul, matvec, max_last, min_last, quadratic_form
from qpclbf_jax.plants import InvertedPendulum
from qpclbf_jax.sim import simulate

from .helpers import make_qp_clbf, make_qp_clf


@pytest.mark.parametrize("n", [0, 1, 2, 3, 6, 7])
def test_small_products_match_jnp(n):
    rng = np.random.default_rng(n)
    a, b = rng.normal(size=n), rng.normal(size=n)
    A, P = rng.normal(size=(3, n)), rng.normal(size=(n, n))
    np.testing.assert_allclose(dot(a, b), a @ b, rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(matvec(A, b), A @ b, rtol=1e-14, atol=1e-15)
    M = rng.normal(size=(n, 4))
    np.testing.assert_allclose(matmul(A, M), A @ M, rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(matmul(M.T, A.T), M.T @ A.T, rtol=1e-14, atol=1e-15)  # a transposed operand
    np.testing.assert_allclose(quadratic_form(P, a), a @ P @ a, rtol=1e-13, atol=1e-15)
    # Under vmap over the vector (the closed loop's case: one state per member, shared gains).
    X = rng.normal(size=(5, n))
    batched = jax.vmap(lambda x: quadratic_form(P, x))(X)
    np.testing.assert_allclose(batched, np.einsum("bi,ij,bj->b", X, P, X), rtol=1e-13, atol=1e-15)
    if n:
        grad = jax.grad(lambda x: quadratic_form(jnp.asarray(P), x))(jnp.asarray(a))
        np.testing.assert_allclose(grad, (P + P.T) @ a, rtol=1e-13)


@pytest.mark.parametrize("n", [0, 1, 3, 7])
def test_small_reductions_match_jnp_with_nan(n):
    rng = np.random.default_rng(10 + n)
    x = rng.normal(size=(4, n))
    if n:
        x[1, n // 2] = np.nan
    np.testing.assert_array_equal(max_last(x, 0.0), np.max(x, axis=-1, initial=0.0))
    np.testing.assert_array_equal(min_last(x, np.inf), np.min(x, axis=-1, initial=np.inf))
    np.testing.assert_array_equal(any_last(x > 0.5), np.any(x > 0.5, axis=-1))


def test_small_products_name_the_bad_shape():
    with pytest.raises(ValueError, match="quadratic_form: `P`"):
        quadratic_form(jnp.eye(2), jnp.ones(3))
    with pytest.raises(ValueError, match="matvec: `A`"):
        matvec(jnp.ones((2, 3)), jnp.ones(2))
    with pytest.raises(ValueError, match="matmul: `A`"):
        matmul(jnp.ones((2, 3)), jnp.ones((2, 3)))
    with pytest.raises(ValueError, match="dot: `a`"):
        dot(jnp.ones(2), jnp.ones(3))


def _batched_primitives(fn, args, batch):
    """Primitives inside the time loop of `fn` (its scans' bodies) with an operand of `batch` members.

    Gain-only work (eigenvalues of P, ...) has no batch axis: XLA hoists it out of the loop.
    """
    found = set()

    def visit(jaxpr, in_loop):
        for eqn in jaxpr.eqns:
            if in_loop and any(batch in getattr(v.aval, "shape", ()) for v in eqn.invars):
                # The pendulum's drift keeps XLA's dot on purpose (measured faster; see `InvertedPendulum.drift`).
                if not (eqn.primitive.name == "dot_general" and "pendulum_drift_dot" in str(eqn.source_info.name_stack)):
                    found.add(eqn.primitive.name)
            for sub in jax.extend.core.jaxprs_in_params(eqn.params):
                visit(sub, in_loop or eqn.primitive.name == "scan")

    visit(jax.make_jaxpr(fn)(*args).jaxpr, False)
    return found


@pytest.mark.parametrize("make", [make_qp_clf, make_qp_clbf])
def test_vmapped_closed_loop_step_has_no_dot_and_no_reduction(make):
    # Under vmap a dot (theta @ Phi, xi @ P @ xi) or a reduction (a max over outputs, a finiteness test over a
    # stacked vector) is a kernel of its own inside every step: it fuses with nothing, and XLA's CPU reduce
    # kernel recomputes what is fused into it once per reduced element. The step of the Chapter 2 loop is
    # elementwise code only, as a hand-written loop is.
    controller = make(robust_gain=1.2)

    def cell(dth, db):
        plant = InvertedPendulum().perturbed(dth, db)
        return simulate(plant, controller, jnp.zeros(2), t_final=0.01, dt=1e-3, save_every=10).metrics.rmse[0]

    members = 7  # a size no other axis has
    grid = jnp.linspace(-0.5, 0.5, members)
    found = _batched_primitives(jax.vmap(cell), (grid, grid), members)
    assert "sin" in found  # the walk does see the step
    costly = {p for p in found if p == "dot_general" or p.startswith("reduce_") or p.startswith("arg")}
    assert not costly, f"the vmapped step holds {sorted(costly)}"


def test_divergence_with_the_bound_off_still_freezes_a_non_finite_state():
    # With divergence_bound = inf the test is finiteness alone: |x| <= inf holds for x = inf.
    plant = InvertedPendulum(theta=jnp.array([1.0, 1.0]))
    traj = simulate(plant, make_qp_clf(u_max=0.1), jnp.array([0.0, 2.0]), t_final=5.0, dt=1e-3,
                    divergence_bound=math.inf)
    assert bool(traj.diverged)
    assert bool(jnp.all(jnp.isfinite(traj.xs))) and bool(jnp.all(jnp.isfinite(traj.final_x)))
