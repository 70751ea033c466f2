"""Boundary validation shared by the certificate builders (STYLE.md §6).

Shape checks always run, because shapes are static even under `jit`/`vmap`. Value checks (symmetry,
definiteness, signs) run only when the argument is concrete; on a tracer they are skipped silently, so
every builder stays jittable, vmappable and differentiable.
"""

import jax
import numpy as np


def is_concrete(x) -> bool:
    """True when `x` holds a value known at trace time (not a JAX tracer)."""
    return not isinstance(x, jax.core.Tracer)


def check_shape(x, shape: tuple, name: str) -> None:
    """Raise `ValueError` naming `name` unless `x.shape == shape`."""
    if tuple(np.shape(x)) != tuple(shape):
        raise ValueError(f"`{name}` must have shape {tuple(shape)}, got {tuple(np.shape(x))}.")


def check_square(x, name: str) -> int:
    """Raise `ValueError` unless `x` is a square matrix; return its size."""
    s = np.shape(x)
    if len(s) != 2 or s[0] != s[1]:
        raise ValueError(f"`{name}` must be a square matrix (shape (n, n)), got shape {tuple(s)}.")
    return s[0]


def check_symmetric(x, name: str, *, definite: bool, rtol: float = 1e-8) -> None:
    """When `x` is concrete, raise `ValueError` unless it is symmetric and PSD (or PD if `definite`)."""
    if not is_concrete(x):
        return
    a = np.asarray(x, dtype=float)
    scale = max(1.0, float(np.max(np.abs(a))) if a.size else 1.0)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"`{name}` must be finite.")
    if np.max(np.abs(a - a.T), initial=0.0) > rtol * scale:
        raise ValueError(f"`{name}` must be symmetric (`{name} == {name}.T`).")
    lam_min = float(np.min(np.linalg.eigvalsh(a)))
    if definite and not lam_min > 0.0:
        raise ValueError(
            f"`{name}` must be symmetric positive definite; its smallest eigenvalue is {lam_min:.3g}."
        )
    if not definite and lam_min < -rtol * scale:
        raise ValueError(
            f"`{name}` must be symmetric positive semidefinite; its smallest eigenvalue is {lam_min:.3g}."
        )


def check_positive(x, name: str) -> None:
    """When `x` is concrete, raise `ValueError` unless every entry is `> 0`."""
    if is_concrete(x) and not np.all(np.asarray(x) > 0):
        raise ValueError(f"`{name}` must be > 0, got {np.asarray(x)}.")


def check_nonnegative(x, name: str) -> None:
    """When `x` is concrete, raise `ValueError` unless every entry is `>= 0`."""
    if is_concrete(x) and not np.all(np.asarray(x) >= 0):
        raise ValueError(f"`{name}` must be >= 0, got {np.asarray(x)}.")
