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


def _brute_force_record(stack, regressor, target, threshold):
    """The replacement rule written out directly: rebuild every trial stack (the pre-rank-one form)."""
    regressor = jnp.reshape(regressor, stack.last.shape)
    norm = jnp.linalg.norm(regressor)
    novelty = jnp.sum((regressor - stack.last) ** 2) / jnp.maximum(norm, 1e-9)
    ok = (norm > 1e-9) & (~stack.has_last | (novelty >= threshold))
    full = jnp.all(stack.mask)
    trial = jnp.stack([HistoryStack(stack.regressors.at[j].set(regressor), stack.targets, stack.mask, stack.last,
                                    stack.has_last).sigma_min() for j in range(stack.capacity)])
    best = jnp.argmax(trial)
    slot = jnp.where(full, best, jnp.argmin(stack.mask))
    accepted = ok & (~full | (trial[best] > stack.sigma_min()))
    put = lambda buf, v: jnp.where(accepted, buf.at[slot].set(v), buf)
    return HistoryStack(put(stack.regressors, regressor), put(stack.targets, jnp.reshape(target, (-1,))), put(stack.mask, True),
                        jnp.where(accepted, regressor, stack.last), stack.has_last | accepted), accepted


@pytest.mark.parametrize("q, r", [(1, 2), (2, 3)])
def test_record_matches_brute_force_replacement(q, r, getkey):
    regs = jax.random.normal(getkey(), (80, q, r))
    targets = jax.random.normal(getkey(), (80, q))

    def run(record):
        def body(s, item):
            s, accepted = record(s, item[0], item[1], 0.05)
            return s, accepted
        return jax.lax.scan(body, HistoryStack.empty(4, (q, r)), (regs, targets))

    fast, fast_accepted = jax.jit(lambda: run(lambda s, *a: s.record(*a)))()
    slow, slow_accepted = jax.jit(lambda: run(_brute_force_record))()
    np.testing.assert_array_equal(fast_accepted, slow_accepted)
    assert int(np.sum(fast_accepted)) > 8  # replacements happened
    np.testing.assert_allclose(fast.regressors, slow.regressors, rtol=0, atol=0)
    np.testing.assert_array_equal(fast.mask, slow.mask)


def test_history_term_equals_sum_of_residual_products(getkey):
    stack = HistoryStack.empty(6, (2, 3))
    record = jax.jit(lambda s, phi, y: s.record(phi, y, 0.0)[0])  # one compile, not thousands of eager op dispatches
    for _ in range(4):
        stack = record(stack, jax.random.normal(getkey(), (2, 3)), jax.random.normal(getkey(), (2,)))
    theta = jax.random.normal(getkey(), (3,))
    direct = jnp.einsum("mqr,mq->r", stack.regressors, stack.residuals(theta))
    np.testing.assert_allclose(stack.history_term(theta), direct, rtol=1e-12, atol=1e-14)
    H, b = stack.normal_equations()
    np.testing.assert_allclose(H, stack.information())
    assert int(stack.count) == 4  # empty slots contribute nothing to b
