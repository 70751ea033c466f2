"""Small helpers shared by every subpackage."""

import functools

import jax.numpy as jnp

# Strong (non-weak) float dtype: a Python float and a float64 array then trace the same way,
# so changing a gain value never recompiles (see STYLE.md §3).
as_float = functools.partial(jnp.asarray, dtype=float)


def as_inexact(x):
    """`jnp.asarray`, keeping a floating dtype (float32 stays float32) and making ints floats.

    For function inputs: unlike `as_float` (for Module fields), it never promotes float32 to
    float64, so a float32 run stays float32 end to end.
    """
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.inexact) else x.astype(float)


def small_einsum(subscripts: str, *operands):
    """`jnp.einsum` for the tiny contractions of a closed loop, as broadcast-multiply-sum.

    XLA on CPU lowers every `dot_general` to a separate library call that never fuses; inside a
    vmapped time loop a 2×2 or 5×2 contraction then costs a kernel launch per RK4 stage. The
    same contraction written elementwise fuses with its neighbours; sums over short axes are
    unrolled into slice-adds (`unrolled_sum`) because a reduction ends a fusion on CPU. Same results as
    `jnp.einsum` up to summation order. Explicit output (`"ab,b->a"`) is required; no ellipsis.
    """
    inputs, output = subscripts.replace(" ", "").split("->")
    inputs = inputs.split(",")
    if len(inputs) != len(operands) or "." in subscripts:
        raise ValueError(f"small_einsum: subscripts {subscripts!r} do not match {len(operands)} operands.")
    letters = []
    for term in inputs:
        for letter in term:
            if letter not in letters:
                letters.append(letter)
    product = None
    for term, operand in zip(inputs, operands, strict=True):
        operand = jnp.asarray(operand)
        if operand.ndim != len(term):
            raise ValueError(f"small_einsum: operand of shape {operand.shape} does not match {term!r}.")
        # Move the operand's axes into the order of `letters`, inserting size-1 axes elsewhere.
        order = sorted(range(len(term)), key=lambda i: letters.index(term[i]))
        aligned = jnp.transpose(operand, order)
        present = [term[i] for i in order]
        shape = [aligned.shape[present.index(letter)] if letter in present else 1 for letter in letters]
        aligned = jnp.reshape(aligned, shape)
        product = aligned if product is None else product * aligned
    result = product
    for axis in reversed([i for i, letter in enumerate(letters) if letter not in output]):
        result = unrolled_sum(result, axis)
    kept = [letter for letter in letters if letter in output]
    return jnp.transpose(result, [kept.index(letter) for letter in output])


def unrolled_sum(x, axis: int, max_unroll: int = 16):
    """`jnp.sum(x, axis)`, as a chain of slice-adds when the axis is short (static size).

    A reduce is always the root of an XLA CPU fusion, so a loop body with one tiny sum per
    RK4 stage is several kernels; slices and adds fuse into one.
    """
    size = x.shape[axis]
    if size == 0 or size > max_unroll:
        return jnp.sum(x, axis=axis)
    moved = jnp.moveaxis(x, axis, 0)
    total = moved[0]
    for i in range(1, size):
        total = total + moved[i]
    return total

