"""Gradient-based gain tuning with optax: a pure `(init, step)` pair and a driver with early stopping."""

import json
import math
import sys
import time
from collections.abc import Callable, Mapping
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import optax
from jaxtyping import Array, Float, PyTree

from .._compile import filter_jit
from .._progress import Progress
from ._gains import GainSpace, Positive


class TuningState(eqx.Module):
    """Everything the tuning loop carries, as an explicit PyTree (optax style).

    Attributes:
        params: Unconstrained parameters, gain name → scalar.
        opt_state: The optax transformation's state.
        step: Number of updates applied.
    """

    params: dict[str, Array]
    opt_state: PyTree
    step: Array


class StepInfo(eqx.Module):
    r"""What one step evaluated: the cost and gains *before* the update, and the gradient norm.

    Attributes:
        cost: $J$ at `gains`.
        gains: The constrained gains evaluated.
        grad_norm: $\|\nabla_z J\|_2$ with respect to the unconstrained parameters.
    """

    cost: Float[Array, ""]
    gains: dict[str, Array]
    grad_norm: Float[Array, ""]


def make_tuner(objective: Callable[[dict[str, Array]], Float[Array, ""]], space: GainSpace,
               optimizer: optax.GradientTransformation):
    r"""The pure pair `(init, step)` of gradient tuning: $z \leftarrow z + \mathrm{update}(\nabla_z J(g(z)))$.

    Args:
        objective: Gains (name → scalar) to a scalar cost; must be differentiable (jit-safe).
        space: The `GainSpace` mapping unconstrained parameters $z$ to gains $g(z)$.
        optimizer: Any optax `GradientTransformation`.

    Returns:
        `init(gains) -> TuningState` and a jitted `step(state) -> (state, StepInfo)`.
    """

    def loss(params):
        return objective(space.to_gains(params))

    def init(gains: Mapping[str, float]) -> TuningState:
        params = space.to_params(gains)
        return TuningState(params=params, opt_state=optimizer.init(params), step=jnp.asarray(0))

    @filter_jit
    def step(state: TuningState) -> tuple[TuningState, StepInfo]:
        cost, grads = jax.value_and_grad(loss)(state.params)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        info = StepInfo(cost=cost, gains=space.to_gains(state.params), grad_norm=optax.tree.norm(grads))
        return TuningState(params=params, opt_state=opt_state, step=state.step + 1), info

    return init, step


class TuningResult(eqx.Module):
    """Result of `tune`.

    Attributes:
        gains: The best gains evaluated (lowest cost), name → float.
        cost: Their cost.
        initial_cost: The cost of the initial gains.
        history: One dict per step: `step`, `cost`, `gains`, `grad_norm`, `seconds` (wall time since the start).
        num_evaluations: Objective evaluations (each one closed-loop batch, forward and reverse).
        stop_reason: `"max_steps"`, `"patience"`, `"non-finite cost"` or `"gradient below tolerance"`.
        compile_seconds: Time of the first step (compilation included).
    """

    gains: dict[str, float]
    cost: float
    initial_cost: float
    history: list[dict]
    num_evaluations: int
    stop_reason: str
    compile_seconds: float

    def to_json(self) -> dict:
        """A JSON-able dict."""
        return {"gains": self.gains, "cost": self.cost, "initial_cost": self.initial_cost,
                "num_evaluations": self.num_evaluations, "stop_reason": self.stop_reason,
                "compile_seconds": self.compile_seconds, "history": self.history}


def tune(
    objective: Callable[[dict[str, Array]], Float[Array, ""]],
    initial_gains: Mapping[str, float],
    *,
    space: GainSpace | None = None,
    optimizer: optax.GradientTransformation | None = None,
    max_steps: int = 50,
    patience: int = 10,
    min_delta: float = 1e-4,
    grad_tol: float = 0.0,
    progress: bool = True,
    stream=None,
) -> TuningResult:
    r"""Minimise a closed-loop cost over gains by gradient, with early stopping.

    Each step evaluates $J$ and $\nabla_z J$ once (one batch of closed-loop simulations, forward and
    reverse mode) and applies the optax update to the unconstrained parameters $z$; the gains
    $g(z)$ stay in their ranges by construction (no clipping). The best gains *evaluated* are
    returned. Stops after `max_steps`, or when the best cost has not improved by `min_delta`
    (relative) for `patience` steps, or when $\|\nabla_z J\| \le$ `grad_tol`, or on a non-finite cost.

    Args:
        objective: Gains (name → scalar) to a scalar cost, differentiable.
        initial_gains: Starting gains, name → float.
        space: Ranges of the gains; default: every gain positive, `Positive(scale=initial value)`.
        optimizer: Any optax transformation; default `optax.adam(0.1)` (steps of about 10 % of each gain's scale).
        max_steps: Most objective evaluations.
        patience: Steps without relative improvement `min_delta` before stopping.
        min_delta: Relative improvement that resets the patience counter.
        grad_tol: Stop when the gradient norm is at most this (0: never).
        progress: Print a progress bar to `stream` (stderr by default; a line per step when it is not a terminal).
        stream: Where the progress bar goes.

    Returns:
        A `TuningResult` with the whole history.

    Raises:
        ValueError: For `max_steps < 1`, `patience < 1`, or invalid initial gains.
    """
    if not isinstance(max_steps, int) or max_steps < 1:
        raise ValueError(f"tune: `max_steps` must be an int >= 1, got {max_steps!r}.")
    if not isinstance(patience, int) or patience < 1:
        raise ValueError(f"tune: `patience` must be an int >= 1, got {patience!r}.")
    if space is None:
        space = GainSpace({name: Positive(scale=max(abs(float(v)), 1e-3)) for name, v in initial_gains.items()})
    optimizer = optax.adam(0.1) if optimizer is None else optimizer
    stream = sys.stderr if stream is None else stream
    reporter = Progress(stream=stream)
    bar = reporter.chunks("tune", unit="steps") if progress else None
    init, step = make_tuner(objective, space, optimizer)
    state = init(initial_gains)
    history, best_cost, best_gains, since_best = [], math.inf, None, 0
    stop_reason, compile_seconds = "max_steps", 0.0
    start = time.perf_counter()
    for i in range(max_steps):
        state, info = step(state)
        cost, grad_norm = float(info.cost), float(info.grad_norm)
        gains = {k: float(v) for k, v in info.gains.items()}
        elapsed = time.perf_counter() - start
        if i == 0:
            compile_seconds = elapsed
        history.append({"step": i, "cost": cost, "gains": gains, "grad_norm": grad_norm, "seconds": elapsed})
        if not math.isfinite(cost):
            stop_reason = "non-finite cost"
            break
        if cost < best_cost - min_delta * abs(best_cost) or best_gains is None:
            best_cost, best_gains, since_best = cost, gains, 0
        else:
            since_best += 1
        if bar is not None:
            bar(i + 1, max_steps, f"  J={cost:.5g}  best={best_cost:.5g}  |∇|={grad_norm:.2e}")
        if grad_tol > 0 and grad_norm <= grad_tol:
            stop_reason = "gradient below tolerance"
            break
        if since_best >= patience:
            stop_reason = "patience"
            break
    reporter.end_bar()  # stopped early: end the bar's line
    if best_gains is None:  # the very first cost was not finite
        best_gains, best_cost = history[0]["gains"], history[0]["cost"]
    return TuningResult(gains=best_gains, cost=best_cost, initial_cost=history[0]["cost"], history=history,
                        num_evaluations=len(history), stop_reason=stop_reason, compile_seconds=compile_seconds)


def save_history(result: TuningResult, path: str | Path, extra: dict | None = None) -> Path:
    """Write the result and its history as JSON (non-finite numbers as null)."""

    def clean(v):
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        if isinstance(v, float) and not math.isfinite(v):
            return None
        return v

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(clean({**result.to_json(), **(extra or {})}), indent=1))
    return path


def plot_history(result: TuningResult, path: str | Path, *, title: str = "gradient tuning",
                 grid_best: float | None = None) -> Path:
    """Plot cost, gains and gradient norm against the step (PNG); `grid_best` draws the grid search's best cost."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    steps = [h["step"] for h in result.history]
    fig, axs = plt.subplots(1, 3, figsize=(13, 3.6))
    axs[0].plot(steps, [h["cost"] for h in result.history], "o-", ms=3, label="gradient tuning")
    if grid_best is not None:
        axs[0].axhline(grid_best, color="k", ls="--", lw=1, label="best grid point")
    axs[0].set_ylabel("cost J")
    axs[0].legend(fontsize=8)
    for name in result.history[0]["gains"]:
        axs[1].plot(steps, [h["gains"][name] for h in result.history], "o-", ms=3, label=name)
    axs[1].set_ylabel("gains")
    axs[1].legend(fontsize=8)
    axs[2].semilogy(steps, [max(h["grad_norm"], 1e-300) for h in result.history], "o-", ms=3)
    axs[2].set_ylabel("‖∇_z J‖")
    for ax in axs:
        ax.set_xlabel("step")
    fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
