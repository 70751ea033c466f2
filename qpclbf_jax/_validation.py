"""Boundary checks shared by the plants, the controllers, `simulate` and the scenario schema.

Every check raises a `ValueError` that names the field and the allowed values. A value that is a
JAX tracer (inside `jit`/`vmap`/`grad`) cannot be checked in Python; the checks here then either
skip it (shapes are always concrete) or attach an `equinox.error_if` to the value they return, so a
traced invalid value stops the run with the same sentence instead of silently computing nonsense.
"""

import difflib
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np


def is_concrete(value) -> bool:
    """True when `value` holds no tracer (it can be checked in Python)."""
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(value))


def did_you_mean(name: str, choices) -> str:
    """' (did you mean 'x'?)' for the closest of `choices`, or ''."""
    close = difflib.get_close_matches(str(name), [str(c) for c in choices], n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


def uncertainty_message(lower: float, got) -> str:
    """The one sentence for a multiplicative uncertainty outside its range (sweep axes and `perturbed()` alike)."""
    return f"multiplicative uncertainty must lie in ({lower:g}, inf) (the plant's sign must not flip), got {got}"


def check_greater_than(owner: str, name: str, value, lower: float, message):
    """`value > lower` elementwise: a ValueError when concrete, an `eqx.error_if` on the returned value when traced.

    Args:
        owner: Who checks (e.g. ``"InvertedPendulum.perturbed"``), the start of the message.
        name: The argument's name.
        value: The value (a number or an array, possibly traced).
        lower: The exclusive lower bound.
        message: `(lower, got) -> str`, the sentence after the name.

    Returns:
        `value` as an inexact array (with the runtime check attached when traced).
    """
    value = jnp.asarray(value)
    if not jnp.issubdtype(value.dtype, jnp.inexact):
        value = value.astype(float)
    if is_concrete(value):
        low = float(np.min(np.asarray(value))) if value.size else math.inf
        if not low > lower:  # NaN fails too
            raise ValueError(f"{owner}: `{name}`: {message(lower, low)}.")
        return value
    return eqx.error_if(value, ~jnp.all(value > lower), f"{owner}: `{name}`: {message(lower, 'a traced value outside it')}.")


def check_shape(owner: str, name: str, value, shape: tuple, why: str = ""):
    """`jnp.shape(value) == shape`, else a ValueError naming the field, the shape expected and why."""
    if jnp.shape(value) != tuple(shape):
        reason = f" ({why})" if why else ""
        raise ValueError(f"{owner}.{name} must have shape {tuple(shape)}{reason}, got {jnp.shape(value)}.")


def reference_size(reference) -> int:
    """Number of components of `reference.value(t)` (computed from shapes only)."""
    shape = jax.eval_shape(reference.value, jnp.zeros(())).shape
    return int(np.prod(shape)) if shape else 1


def check_reference_size(owner: str, reference, size: int, what: str = "tracked outputs"):
    """The reference has exactly `size` components (a wider one would have its extra entries ignored)."""
    if reference is None or not hasattr(reference, "value"):
        return
    got = reference_size(reference)
    if got != size:
        raise ValueError(f"{owner}.reference must have {size} component(s) (the controller's {what}), got {got}: "
                         "every field of the reference (amplitude, angular_frequency, phase, offset / setpoint) "
                         f"must have length {size}.")


def check_square(owner: str, name: str, matrix, size: int, why: str):
    """`matrix` is `size` × `size`."""
    check_shape(owner, name, matrix, (size, size), why)


# Traced gains: rules by field name, shared by every controller (`simulate` applies them to the controller it runs).
# Each rule: (field name, test, allowed values as words). A controller with both `u_min` and `u_max` (Chapter 3)
# bounds its input to an interval, so its `u_max` is tested against `u_min` instead.
_POSITIVE_FIELDS = ("u_max", "slack_weight", "barrier_gain", "clf_slack_weight", "torque_slack_weight", "bound_slack_weight")
_NONNEGATIVE_FIELDS = ("robust_gain",)


def controller_gain_checks(controller) -> list[tuple[str, jax.Array, str]]:
    """`(field, violated, allowed)` for the gains of `controller` that the rules above cover.

    `violated` is a boolean array (possibly traced). Fields that are not arrays (sub-modules, None) are skipped.
    """
    checks = []

    def value_of(name):
        value = getattr(controller, name, None)
        return value if isinstance(value, (jax.Array, np.ndarray, float, int)) and not isinstance(value, bool) else None

    u_min = value_of("u_min")
    for name in _POSITIVE_FIELDS:
        value = value_of(name)
        if value is None:
            continue
        if name == "u_max" and u_min is not None:
            checks.append((name, ~jnp.all(jnp.asarray(value) > jnp.asarray(u_min)), "values > u_min componentwise"))
        else:
            checks.append((name, ~jnp.all(jnp.asarray(value) > 0), "values > 0"))
    for name in _NONNEGATIVE_FIELDS:
        value = value_of(name)
        if value is not None:
            checks.append((name, ~jnp.all(jnp.asarray(value) >= 0), "values >= 0"))
    return checks


def check_controller_gains(controller, owner: str = "simulate"):
    """Concrete gains outside their range: a ValueError naming the field and the allowed values."""
    for name, violated, allowed in controller_gain_checks(controller):
        if is_concrete(violated) and bool(violated):
            raise ValueError(f"{owner}: {type(controller).__name__}.{name} must hold {allowed}, got {getattr(controller, name)}.")


def guard_traced_gains(controller, value):
    """Attach one `eqx.branched_error_if` for the traced gains of `controller` to `value` (returned).

    Under `jax.vmap` the run stops if any member's gain is invalid (e.g. a traced `u_max <= 0`, which would
    otherwise clip every input to 0), with a message naming the field and the allowed values.
    """
    checks = [(n, v, a) for n, v, a in controller_gain_checks(controller) if not is_concrete(v)]
    if not checks:
        return value
    flags = jnp.stack([v for _, v, _ in checks])
    owner = type(controller).__name__
    messages = [f"simulate: a traced {owner}.{n} is outside its range; it must hold {a}" for n, _, a in checks]
    return eqx.branched_error_if(value, jnp.any(flags), jnp.argmax(flags), messages)


def scale_message(lower: float, got) -> str:
    """The sentence for a parameter scale factor outside its range (`scaled()` and the `scale` sweep axis)."""
    return f"a parameter scale factor must lie in ({lower:g}, inf) (the plant's sign must not flip), got {got}"


def check_controller_sizes(owner: str, *, reference=None, outputs: int | None = None, clf=None, clf_size: int | None = None,
                           theta0=None, theta_size: int | None = None, clf_why: str = "", theta_why: str = ""):
    """Constructor-time size checks of a controller against its model (a ValueError naming the field and the size).

    Args:
        owner: The controller's class name.
        reference: Its reference; must have `outputs` components.
        outputs: Number of tracked outputs.
        clf: Its CLF (anything with a square `P`); must be `clf_size` × `clf_size`.
        clf_size: Size of the error state the CLF is defined on.
        theta0: The initial parameter estimate; must have shape `(theta_size,)`.
        theta_size: Number of unknown parameters of the model.
        clf_why, theta_why: Where the sizes come from (for the message).
    """
    if reference is not None and outputs is not None:
        check_reference_size(owner, reference, outputs)
    if clf is not None and clf_size is not None and hasattr(clf, "P"):
        check_square(owner, "clf.P", clf.P, clf_size, clf_why or f"the CLF of the {clf_size}-dimensional error state")
    if theta0 is not None and theta_size is not None:
        why = theta_why or f"one entry per parameter of the model, r = {theta_size}"
        check_shape(owner, "theta0", theta0, (theta_size,), why)


def regressor_size(model, state_dim: int) -> int:
    """Length of `model.regressor(x)` (from shapes only)."""
    return int(jax.eval_shape(model.regressor, jnp.zeros((state_dim,))).shape[0])
