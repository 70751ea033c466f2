"""The library's compile options and the jit that applies them (qpclbf_jax._compile)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import qpclbf_jax
from qpclbf_jax import _compile
from qpclbf_jax.certificates import rapid_exponential_clf
from qpclbf_jax.controllers import QPARCLF
from qpclbf_jax.plants import InvertedPendulum
from qpclbf_jax.sim import SinusoidReference, simulate


def _batched_tiny_dots(a, b):
    # The closed loops' pattern: many members, each with 2x2 matrix-vector products (one matrix shared, as a
    # gain-dependent P is across a vmapped sweep; one per member).
    return jnp.sum(jnp.tanh(b @ a[0] + jnp.einsum("bij,bj->bi", a, b)) ** 2)


@pytest.fixture
def operands():
    key_a, key_b = jax.random.split(jax.random.PRNGKey(3))
    return jax.random.normal(key_a, (64, 2, 2)), jax.random.normal(key_b, (64, 2))


def test_cpu_options_are_known_to_this_jaxlib():
    options = qpclbf_jax.compiler_options()
    assert isinstance(options, dict)
    if jax.default_backend() == "cpu":
        assert options == {"xla_cpu_experimental_ynn_fusion_type": ""}
    # Whatever they are, a top-level jit accepts them.
    jax.jit(lambda x: x * 2.0, compiler_options=options or None).lower(1.0).compile()


def test_options_off_by_environment(monkeypatch):
    monkeypatch.setenv(_compile.DISABLE_ENV, "1")
    assert qpclbf_jax.compiler_options() == {}


def test_an_option_the_jaxlib_rejects_gives_none(monkeypatch):
    monkeypatch.setattr(_compile, "_CPU_OPTIONS", (("xla_cpu_option_that_does_not_exist_qpclbf", True),))
    assert _compile.compiler_options("cpu") == {}


def test_other_backends_get_none():
    assert _compile.compiler_options("gpu") == {}


def test_jit_matches_jax_jit_at_top_level_and_nested(operands):
    a, b = operands
    expected = jax.jit(_batched_tiny_dots)(a, b)
    ours = qpclbf_jax.jit(_batched_tiny_dots)
    np.testing.assert_allclose(ours(a, b), expected, rtol=1e-14)
    # Nested under jit, vmap and grad, JAX rejects compile options on an inner jit: ours falls back to plain.
    np.testing.assert_allclose(jax.jit(lambda a, b: ours(a, b))(a, b), expected, rtol=1e-14)
    np.testing.assert_allclose(jax.vmap(ours)(a[None], b[None])[0], expected, rtol=1e-14)
    np.testing.assert_allclose(jax.grad(ours)(a, b), jax.grad(_batched_tiny_dots)(a, b), rtol=1e-12)
    np.testing.assert_allclose(ours.lower(a, b).compile()(a, b), expected, rtol=1e-14)


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="CPU options")
def test_top_level_jit_compiles_with_the_options(operands):
    a, b = operands
    default_hlo = jax.jit(_batched_tiny_dots).lower(a, b).compile().as_text()
    ours_hlo = qpclbf_jax.jit(_batched_tiny_dots).lower(a, b).compile().as_text()
    if "ynn_fusion" not in default_hlo:
        pytest.skip("this jaxlib makes no YNNPACK fusion here by default")
    assert "ynn_fusion" not in ours_hlo


def test_filter_jit_decorates_methods():
    class Scaled:
        factor = 3.0

        @qpclbf_jax.filter_jit
        def apply(self, x):
            return self.factor * x

    np.testing.assert_allclose(Scaled().apply(jnp.arange(3.0)), [0.0, 3.0, 6.0])


def test_simulate_same_trajectory_with_and_without_options(monkeypatch):
    # simulate's own jit applies the options at top level; XLA's defaults must give the same run to round-off.
    controller = QPARCLF(reference=SinusoidReference(0.5, 1.0), model=InvertedPendulum(), clf=rapid_exponential_clf(jnp.eye(2), 2.0),
                         robust_gain=1.2, slack_weight=100.0, u_max=3.0, eta_a=1.0, eta_b=1.0, theta0=jnp.array([1.0, -1.0]))
    plant = InvertedPendulum().perturbed(0.3, -0.2)

    def run():
        return simulate(plant, controller, jnp.zeros(2), t_final=1.0, dt=1e-3, save_every=10)

    with_options = run()
    monkeypatch.setenv(_compile.DISABLE_ENV, "1")
    # A fresh jit object: the module-level one resolved its options at its first call.
    monkeypatch.setattr(qpclbf_jax.sim._simulate, "_simulate", _compile.filter_jit(qpclbf_jax.sim._simulate._simulate._fun))
    defaults = run()
    np.testing.assert_allclose(with_options.xs, defaults.xs, rtol=0, atol=1e-12)
    np.testing.assert_allclose(with_options.metrics.rmse, defaults.metrics.rmse, rtol=1e-12)
