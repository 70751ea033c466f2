"""Grid search over gains (the baseline tuning is compared with) and projected-gradient worst-case search."""

import itertools
from collections.abc import Callable, Mapping

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._compile import jit
from ..sweep import grid_sweep


class GridSearchResult(eqx.Module):
    """Result of `grid_search`.

    Attributes:
        axes: Gain name → the grid values.
        costs: The cost at every grid point (grid shape, one axis per gain, in order).
        gains: The best grid point, name → float.
        cost: Its cost.
        num_evaluations: Grid points evaluated (each one objective evaluation).
    """

    axes: dict[str, np.ndarray]
    costs: np.ndarray
    gains: dict[str, float]
    cost: float
    num_evaluations: int


def grid_search(objective: Callable[[dict[str, Array]], Float[Array, ""]], axes: Mapping[str, Float[Array, " g"]], *,
                batch_size: int | None = None) -> GridSearchResult:
    """Evaluate `objective` on the Cartesian product of `axes` (one vmapped call) and keep the minimum.

    Args:
        objective: Gains (name → scalar) to a scalar cost.
        axes: Gain name → 1-D values.
        batch_size: Optional `jax.lax.map` batch size, for bounded memory.

    Raises:
        ValueError: For an empty or non-1-D axis (from `grid_sweep`).
    """
    grid = grid_sweep(lambda **point: objective(point), axes, batch_size=batch_size)
    costs = np.asarray(grid.outputs)
    masked = np.where(np.isfinite(costs), costs, np.inf)
    index = np.unravel_index(int(np.argmin(masked)), costs.shape)
    gains = {name: float(np.asarray(v)[i]) for name, v, i in zip(grid.axes, grid.values, index, strict=True)}
    axes_out = {k: np.asarray(v) for k, v in zip(grid.axes, grid.values, strict=True)}
    return GridSearchResult(axes=axes_out, costs=costs, gains=gains, cost=float(costs[index]), num_evaluations=int(costs.size))


class WorstCaseResult(eqx.Module):
    """Result of `worst_case_search`.

    Attributes:
        params: The worst point found in the box, name → float.
        cost: Its cost.
        history: One dict per iteration: `iteration`, `costs` and `points` (one per start) and `best`.
        num_evaluations: Cost evaluations (every start at every iteration, plus the starts themselves).
    """

    params: dict[str, float]
    cost: float
    history: list[dict]
    num_evaluations: int


def _validate_box(box):
    if not box:
        raise ValueError("worst_case_search: `box` must name at least one parameter, got none.")
    for name, bounds in box.items():
        if len(bounds) != 2 or not float(bounds[1]) > float(bounds[0]):
            raise ValueError(f"worst_case_search: box[{name!r}] must be (lower, upper) with upper > lower, got {bounds!r}.")


def worst_case_search(
    cost: Callable[[dict[str, Array]], Float[Array, ""]],
    box: Mapping[str, tuple[float, float]],
    *,
    starts: Float[Array, "s d"] | str | None = None,
    num_random_starts: int = 2,
    key: Array | None = None,
    iterations: int = 8,
    step_size: float = 0.5,
) -> WorstCaseResult:
    r"""Projected gradient ascent over a box of uncertain parameters: find where a cost is worst.

    From each start $p_0$ (vmapped together), with $w = \mathrm{upper} - \mathrm{lower}$ and the
    gradient scaled to the box, $s = w \odot \nabla J$:
    $p' = \Pi_{\mathrm{box}}\big(p + \alpha\, w \odot s/\|s\|_\infty\big)$. A step that raises $J$ is taken; one
    that does not is refused and that start's $\alpha$ halved (monotone ascent). The projection
    $\Pi$ onto the box is the clip, so corners, where such costs often peak, are reached exactly.

    Args:
        cost: Uncertain parameters (name → scalar) to the cost to maximise; differentiable.
        box: Name → `(lower, upper)`.
        starts: Explicit starting points `(s, d)`, columns in `box` order; or `"corners"`: the centre
            and the $2^d$ vertices of the box (for costs with cliffs, e.g. a divergence region in a
            corner, that a local ascent from the centre cannot see). Default: the centre plus
            `num_random_starts` uniform points drawn with `key`.
        num_random_starts: Random starts added to the centre when `starts` is not given.
        key: PRNG key of the random starts (default `PRNGKey(0)`).
        iterations: Ascent iterations (each evaluates $J$ and $\nabla J$ at every start).
        step_size: Initial $\alpha$, as a fraction of the box width.

    Returns:
        A `WorstCaseResult`; `num_evaluations` = starts × (iterations + 1).

    Raises:
        ValueError: For an empty box, a bound pair with upper <= lower, or `starts` of the wrong shape.
    """
    _validate_box(box)
    names = tuple(box)
    lower = jnp.asarray([float(box[n][0]) for n in names])
    upper = jnp.asarray([float(box[n][1]) for n in names])
    width = upper - lower
    if isinstance(starts, str):
        if starts != "corners":
            raise ValueError(f"worst_case_search: `starts` must be an array, None or 'corners', got {starts!r}.")
        vertices = np.array(list(itertools.product(*[(float(box[n][0]), float(box[n][1])) for n in names])))
        starts = jnp.concatenate([(0.5 * (lower + upper))[None], jnp.asarray(vertices, lower.dtype)])
    elif starts is None:
        key = jax.random.PRNGKey(0) if key is None else key
        random = lower[None] + width[None] * jax.random.uniform(key, (num_random_starts, len(names)), dtype=lower.dtype)
        starts = jnp.concatenate([(0.5 * (lower + upper))[None], random])
    starts = jnp.asarray(starts, lower.dtype)
    if starts.ndim != 2 or starts.shape[1] != len(names):
        raise ValueError(f"worst_case_search: `starts` must have shape (s, {len(names)}), got {starts.shape}.")

    @jit
    def evaluate(points):
        def one(p):
            return cost({n: p[i] for i, n in enumerate(names)})

        return jax.vmap(jax.value_and_grad(one))(points)

    lower, upper, width = lower[None], upper[None], width[None]  # broadcast against (s, d) explicitly
    points = jnp.clip(starts, lower, upper)
    values, grads = evaluate(points)
    alpha = jnp.full(points.shape[0], step_size, points.dtype)
    history = [{"iteration": 0, "points": np.asarray(points).tolist(), "costs": np.asarray(values).tolist()}]
    best_value, best_point = -np.inf, None
    for it in range(1, iterations + 1):
        scaled = width * grads
        norm = jnp.maximum(jnp.max(jnp.abs(scaled), axis=1, keepdims=True), 1e-300)
        candidates = jnp.clip(points + alpha[:, None] * width * scaled / norm, lower, upper)
        new_values, new_grads = evaluate(candidates)
        better = new_values > values
        points = jnp.where(better[:, None], candidates, points)
        values = jnp.where(better, new_values, values)
        grads = jnp.where(better[:, None], new_grads, grads)
        alpha = jnp.where(better, alpha, 0.5 * alpha)
        history.append({"iteration": it, "points": np.asarray(candidates).tolist(), "costs": np.asarray(new_values).tolist()})
    for record in history:
        for p, v in zip(record["points"], record["costs"], strict=True):
            if np.isfinite(v) and v > best_value:
                best_value, best_point = v, p
        record["best"] = best_value
    params = {n: float(best_point[i]) for i, n in enumerate(names)}
    return WorstCaseResult(params=params, cost=float(best_value), history=history,
                           num_evaluations=int(starts.shape[0] * (iterations + 1)))
