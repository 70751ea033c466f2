import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from qpclbf_jax.laws import HistoryStack


@jax.jit
def _record_all(stack, regressors, targets, threshold):
    def body(s, item):
        reg, tgt = item
        s_new, accepted = s.record(reg, tgt, threshold)
        return s_new, (accepted, s.sigma_min(), s_new.sigma_min(), jnp.all(s.mask))

    return jax.lax.scan(body, stack, (regressors, targets))


def test_fills_then_reaches_rank_r():
    t = jnp.linspace(0, 3, 300)
    regs = jnp.stack([jnp.sin(t), jnp.cos(2 * t)], -1)[:, None, :]
    stack, (accepted, *_ ) = _record_all(HistoryStack.empty(5, (1, 2)), regs, jnp.zeros((300, 1)), 0.1)
    assert int(stack.count) == 5
    assert int(stack.rank()) == 2
    assert float(stack.sigma_min()) > 0.1


def test_novelty_test_rejects_repeats_and_zero():
    stack = HistoryStack.empty(3, (1, 2))
    stack, ok = stack.record(jnp.array([1.0, 0.0]), jnp.array([1.0]), 0.1)
    assert bool(ok)
    stack, ok = stack.record(jnp.array([1.01, 0.0]), jnp.array([1.0]), 0.1)
    assert not bool(ok)  # too close to the last point stored
    stack, ok = stack.record(jnp.zeros(2), jnp.array([1.0]), 0.1)
    assert not bool(ok)  # ‖φ‖ <= 1e-9 guard
    stack, ok = stack.record(jnp.array([0.0, 1.0]), jnp.array([2.0]), 0.1, enabled=False)
    assert not bool(ok)
    assert int(stack.count) == 1


@pytest.mark.parametrize("q, r", [(1, 2), (1, 4), (3, 3)])
def test_replacement_never_lowers_sigma_min(q, r):
    # 32 random streams in one vmapped call per shape (one compile), instead of one compile per example.
    regs = jax.random.normal(jax.random.PRNGKey(q * 10 + r), (32, 60, q, r))
    run = jax.vmap(lambda rg: _record_all(HistoryStack.empty(5, (q, r)), rg, jnp.zeros((60, q)), 0.05)[1])
    accepted, before, after, was_full = map(np.asarray, run(regs))
    assert was_full.sum() > 100  # replacements are exercised
    assert np.all(after[was_full] >= before[was_full] - 1e-12)
    assert np.all(after[was_full & accepted] > before[was_full & accepted])
    assert (was_full & accepted).sum() > 10


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_replacement_never_lowers_sigma_min_property(seed):
    regs = jax.random.normal(jax.random.PRNGKey(seed), (60, 1, 2))
    _, (accepted, before, after, was_full) = _record_all(HistoryStack.empty(5, (1, 2)), regs, jnp.zeros((60, 1)), 0.05)
    before, after, was_full = map(np.asarray, (before, after, was_full))
    assert np.all(after[was_full] >= before[was_full] - 1e-12)


def test_residuals_use_current_estimate_and_mask():
    stack = HistoryStack.empty(4, (1, 2))
    stack, _ = stack.record(jnp.array([1.0, 2.0]), jnp.array([3.0]), 0.1)
    res = stack.residuals(jnp.array([1.0, 1.0]))
    np.testing.assert_allclose(np.asarray(res[:, 0]), [0.0, 0.0, 0.0, 0.0])
    res = stack.residuals(jnp.array([2.0, 1.0]))
    np.testing.assert_allclose(np.asarray(res[:, 0]), [1.0, 0.0, 0.0, 0.0])


def test_bad_capacity():
    with pytest.raises(ValueError, match="capacity"):
        HistoryStack.empty(0, (1, 2))


@pytest.mark.parametrize("r", [1, 2, 3, 5])
def test_min_eigenvalue_matches_lapack(r):
    from qpclbf_jax.laws._history_stack import min_eigenvalue

    M = jax.random.normal(jax.random.PRNGKey(r), (100, r, r + 1))
    H = M @ jnp.swapaxes(M, -1, -2)
    ours = np.asarray(jax.jit(jax.vmap(min_eigenvalue))(H))
    ref = np.linalg.eigvalsh(np.asarray(H))
    np.testing.assert_allclose(ours, ref[:, 0], atol=1e-12 * np.max(ref))
