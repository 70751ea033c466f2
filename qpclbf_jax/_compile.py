r"""XLA compile options for the library's own jitted entry points, and the `jit` that applies them.

The closed loops here are long `lax.scan`s over steps whose dots are tiny (2×2 to 31×3 per member).
On CPU, jaxlib 0.10's XLA hands such dots to YNNPACK fusions by default
(`xla_cpu_experimental_ynn_fusion_type`): each is then a library call that does not fuse with its
elementwise neighbours, and with several CPU devices the calls also compete for threads. XLA's own
dot emitter is faster on these shapes. Measured on this project's 2-core CPU (2026-12-15):

- QP-ARCLF 121-cell surface, one device of a two-device process, compiles alternating in one
  process: 36.2 → 33.4 ms per simulated second; 1.15–1.26× in the paired rounds of four full runs of
  `bench_arclf_surface.py`; in a process pinned to one core with one device (its "one core" rows,
  about 20 ms per simulated second) 1.09× and 1.12×;
- the same surface over two CPU devices (`shard_map`): 16.1 → 13.4 ms; 1.14–1.37× paired;
- the Chapter 3 foot-leg sweep and the Chapter 4 flexible-joint sweep: no difference beyond the
  machine's noise (Ch.4: 0.397 s vs 0.407 s for 100 members × 2 s), and so is the 10,000-member
  QP-ARCLF Monte Carlo with measurement noise (179.9 s on one device, 179 s with XLA's defaults).

Results agree to round-off, as any change of summation order does: bit for bit on the ARCLF surface
cost, 1e-12 on its trajectories; the Chapter 4 proposed controller, whose high-gain backstepping
amplifies round-off, differs in peak |u| by 3e-4 relative over 2 s (its baseline by 3e-7).

The options are per compiled program (`jax.jit(..., compiler_options=...)`), so setting them changes
nothing for any other JAX code in the process; a jaxlib that does not know an option gets none of
them. `QPCLBF_JAX_XLA_DEFAULTS=1` in the environment turns them off (XLA's defaults everywhere).

A user who writes their own `jax.jit` around library calls gets XLA's defaults unless they pass
`compiler_options=qpclbf_jax.compiler_options()` (or use `qpclbf_jax.jit`); a jit nested inside
another one inherits the outer program's options, as XLA compiles only the outermost.
"""

import functools
import os
from collections.abc import Callable
from typing import Any

import jax

# Only options that leave every result unchanged to round-off belong here (no fast-math).
_CPU_OPTIONS: tuple[tuple[str, Any], ...] = (("xla_cpu_experimental_ynn_fusion_type", ""),)
DISABLE_ENV = "QPCLBF_JAX_XLA_DEFAULTS"


@functools.cache
def _accepted(backend: str, options: tuple[tuple[str, Any], ...]) -> bool:
    # Older or newer jaxlibs may not know an option ("No such compile option"): probe once per backend.
    try:
        operand = jax.device_put(1.0, jax.local_devices(backend=backend)[0])
        jax.jit(lambda x: x + 1.0, compiler_options=dict(options)).lower(operand).compile()
    except Exception:  # noqa: BLE001  (any failure means: do not use the options)
        return False
    return True


def compiler_options(backend: str | None = None) -> dict[str, Any]:
    """The XLA compile options the library uses on `backend` (default: JAX's default backend).

    CPU: `{"xla_cpu_experimental_ynn_fusion_type": ""}` (XLA's own emitter for the closed loops'
    tiny dots; see the module docstring for the measurements). Other backends: `{}`. Also `{}` when
    the installed jaxlib rejects the options or `QPCLBF_JAX_XLA_DEFAULTS=1` is set.

    Use it for your own jit around library calls: `jax.jit(f, compiler_options=compiler_options())`.
    """
    if os.environ.get(DISABLE_ENV, "").strip().lower() in ("1", "true", "yes"):
        return {}
    backend = jax.default_backend() if backend is None else backend
    if backend != "cpu" or not _accepted(backend, _CPU_OPTIONS):
        return {}
    return dict(_CPU_OPTIONS)


def _trace_state_clean() -> bool:
    try:
        from jax._src.core import trace_state_clean
    except ImportError:  # a JAX without it: assume nested, i.e. XLA's defaults (always valid)
        return False
    return trace_state_clean()


class _LazyJit:
    """A jit whose compile options are resolved at its first use, not at import.

    Resolving them at import would start JAX's backends then, before a user's
    `XLA_FLAGS=--xla_force_host_platform_device_count=...` or `jax.config` settings could apply.
    """

    def __init__(self, fun: Callable, jit_fn: Callable, kwargs: dict):
        functools.update_wrapper(self, fun)
        self._fun, self._jit_fn, self._kwargs = fun, jit_fn, kwargs
        self._top_level = self._nested = None

    def _get(self):
        # JAX accepts compile options only on a top-level jit: called under another transformation
        # (an outer jit, vmap or grad), the plain jit is used and the outermost program's options apply.
        if not _trace_state_clean():
            if self._nested is None:
                self._nested = self._jit_fn(self._fun, **self._kwargs)
            return self._nested
        if self._top_level is None:
            self._top_level = self._jit_fn(self._fun, compiler_options=compiler_options() or None, **self._kwargs)
        return self._top_level

    def __call__(self, *args, **kwargs):
        return self._get()(*args, **kwargs)

    def lower(self, *args, **kwargs):
        """`Lowered` of the underlying jit (`.compile()` it to time compile and run apart)."""
        return self._get().lower(*args, **kwargs)

    def __get__(self, instance, owner):
        # Used as a method decorator: bind like a function.
        return self if instance is None else functools.partial(self, instance)


def jit(fun: Callable | None = None, **kwargs) -> Callable:
    """`jax.jit` with the library's `compiler_options()`; all `jax.jit` keywords pass through."""
    if fun is None:
        return functools.partial(jit, **kwargs)
    return _LazyJit(fun, jax.jit, kwargs)


def filter_jit(fun: Callable | None = None, **kwargs) -> Callable:
    """`equinox.filter_jit` with the library's `compiler_options()`."""
    import equinox as eqx

    if fun is None:
        return functools.partial(filter_jit, **kwargs)
    return _LazyJit(fun, eqx.filter_jit, kwargs)
