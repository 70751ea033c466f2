"""The closed loop: one `simulate` for every plant and controller of the library."""

import functools
import math

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, PyTree

from .._compile import filter_jit
from .._interfaces import AbstractController, AbstractPlant, Diagnostics
from .._linalg import any_last
from .._validation import check_controller_gains, guard_traced_gains
from ..qp import QPStatus
from ._metrics import Metrics, MetricsAccumulator
from ._signals import AbstractDisturbance, NoDisturbance
from ._solvers import RK4


class Trajectory(eqx.Module):
    r"""Result of `simulate`.

    Saved arrays have a leading time axis of length `num_steps // save_every` (sample instants
    $t_0, t_{s}, t_{2s}, \ldots$, states *before* the control of that sample is applied).

    Attributes:
        ts: Saved sample times.
        xs: Plant states at the saved samples.
        us: Controls applied from the saved samples on.
        diagnostics: `Diagnostics` stacked over the saved samples.
        controller_states: The continuous controller states (e.g. adaptive weights) at the saved samples.
        discrete_states: The discrete controller states after each saved sample (history stacks, ...).
        final_x: Plant state at `t_final`.
        final_controller_state: `(continuous, discrete)` at `t_final`.
        metrics: `Metrics` accumulated at every control sample (not only the saved ones).
        diverged: True when the run was frozen because the state left the divergence bound.
    """

    ts: Float[Array, " s"]
    xs: Float[Array, "s n"]
    us: Float[Array, "s m"]
    diagnostics: Diagnostics
    controller_states: PyTree
    discrete_states: PyTree
    final_x: Float[Array, " n"]
    final_controller_state: tuple[PyTree, PyTree]
    metrics: Metrics
    diverged: Bool[Array, ""]


class _ClosedLoopField(eqx.Module):
    """Vector field of (plant state, continuous controller state) with the control held."""

    plant: AbstractPlant
    controller: AbstractController
    disturbance: AbstractDisturbance
    continuous_control: bool = eqx.field(static=True, default=False)

    def __call__(self, t, y, args):
        x_parts, continuous = y
        x = _join_state(x_parts)
        u, discrete, noise, held = args
        # The controller's continuous states (filters, adaptive laws) see the measured state too, with the
        # noise of the sample held over the period: one draw per sample, not one per solver stage.
        x_meas = x if noise is None else x + noise
        if self.continuous_control:
            # Continuous-time feedback: the control law is re-evaluated at every solver stage.
            u = self.controller.sample(t, x_meas, continuous, discrete)[0]
        # A stochastic disturbance is the draw of the period's sample, held (`AbstractDisturbance`); a deterministic
        # one is evaluated at the stage time.
        dx = self.plant.vector_field(t, x, u, self.disturbance.at_stage(t, held))
        dcont = self.controller.rate(t, x_meas, u, continuous, discrete)
        return _split_state(dx, isinstance(x_parts, tuple)), dcont


# The plant state is carried through the loop and the solver stages as one scalar per component up to
# this size. Under vmap a state `x` of shape (n,) is an (batch, n) buffer: every solver stage then
# writes a fresh interleaved buffer (a concatenate of its components) that the next stage reads back
# component by component. One (batch,) array per component, as a hand-written loop carries, makes each
# stage's update elementwise, so it fuses with the vector field around it. The values are the same
# (every operation on a component is the same elementwise operation); beyond a few dozen components the
# unrolled per-component code would only grow the program.
SPLIT_STATE_MAX = 16


def _split_state(x, split: bool):
    return tuple(x[i] for i in range(x.shape[0])) if split else x


def _join_state(parts):
    # The plant and the controller see x as one vector; its slices x[i] then read the parts directly.
    return jnp.stack(parts) if isinstance(parts, tuple) else parts


def _within_bound(x_parts, bound: float):
    r"""True when every component is finite and $|x_i| \le$ `bound`, from one comparison per component.

    `|x_i| <= bound` is False for NaN and, with a finite bound, for $\pm\infty$ too, so no separate
    finiteness test is needed; an infinite bound (the test off) keeps only the finiteness test.
    """
    parts = x_parts if isinstance(x_parts, tuple) else (x_parts,)
    ok = (jnp.isfinite(p) if math.isinf(bound) else jnp.abs(p) <= bound for p in parts)
    return functools.reduce(jnp.logical_and, (_all(o) for o in ok))


def _all(flags):
    # Unrolled for the few entries of a component or a controller state (`qpclbf_jax._linalg`).
    return ~any_last(~jnp.ravel(flags)) if jnp.ndim(flags) else flags


def _is_concrete(value) -> bool:
    return not isinstance(value, jax.core.Tracer)


def _validate_window(metrics_window, t0, dt, num_steps):
    """The window must hold at least one control sample t_k = t0 + k dt, k = 0..num_steps-1 (else every metric is empty)."""
    try:
        start, end = (float(w) for w in metrics_window)
    except (TypeError, ValueError):
        message = f"simulate: `metrics_window` must be a pair (t_start, t_end) of numbers, got {metrics_window!r}."
        raise ValueError(message) from None
    last = t0 + (num_steps - 1) * dt
    allowed = f"a pair t_start <= t_end that holds at least one control sample of [t0, t0 + (N-1) dt] = [{t0:g}, {last:g}]"
    if math.isnan(start) or math.isnan(end) or not start <= end:
        raise ValueError(f"simulate: `metrics_window` must be {allowed}, got {metrics_window!r}.")
    first = max(0, math.ceil((start - t0) / dt - 1e-9))
    if first > num_steps - 1 or t0 + first * dt > end + 1e-12:
        raise ValueError(f"simulate: `metrics_window` must be {allowed}, got {metrics_window!r}.")
    return start, end


def _positive_or_default(name, value, default):
    value = default if value is None else value
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
        raise ValueError(f"simulate: `{name}` must be a number > 0 (math.inf turns the test off) or None "
                         f"(the plant's default, {default:g}), got {value!r}.")
    return float(value)


def _validate(plant, controller, x0, t_final, dt, substeps, save_every, divergence_bound):
    if not isinstance(plant, AbstractPlant):
        raise ValueError(f"simulate: `plant` must be an AbstractPlant, got {type(plant).__name__}.")
    if not isinstance(controller, AbstractController):
        raise ValueError(f"simulate: `controller` must be an AbstractController, got {type(controller).__name__}.")
    if jnp.shape(x0) != (plant.state_dim,):
        raise ValueError(f"simulate: `x0` must have shape ({plant.state_dim},) for {type(plant).__name__}, got {jnp.shape(x0)}.")
    for name, value in (("t_final", t_final), ("dt", dt)):
        if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
            raise ValueError(f"simulate: `{name}` must be a positive Python float (it fixes the number of steps), got {value!r}.")
    steps = t_final / dt
    if abs(steps - round(steps)) > 1e-6 * max(1.0, steps):
        raise ValueError(f"simulate: `t_final`/`dt` must be an integer number of control periods, got {steps}.")
    num_steps = int(round(steps))
    if not isinstance(substeps, int) or substeps < 1:
        raise ValueError(f"simulate: `substeps` must be an int >= 1, got {substeps!r}.")
    if not isinstance(save_every, int) or save_every < 1 or num_steps % save_every != 0:
        raise ValueError(f"simulate: `save_every` must be a positive int dividing the {num_steps} control steps, got {save_every!r}.")
    if not divergence_bound > 0:
        raise ValueError(f"simulate: `divergence_bound` must be > 0, got {divergence_bound!r}.")
    return num_steps


def simulate(
    plant: AbstractPlant,
    controller: AbstractController,
    x0: Float[Array, " n"],
    *,
    t_final: float,
    dt: float,
    disturbance: AbstractDisturbance | None = None,
    measurement_noise: AbstractDisturbance | None = None,
    solver: diffrax.AbstractSolver | None = None,
    substeps: int = 1,
    save_every: int = 1,
    metrics_window: tuple[float, float] = (0.0, math.inf),
    divergence_bound: float = 1e6,
    lost_bound: float | None = None,
    lost_barrier_tolerance: float | None = None,
    t0: float = 0.0,
    checkpoint: bool | str = False,
    control: str = "zoh",
    unroll: int = 1,
) -> Trajectory:
    r"""Simulate a sampled-data closed loop.

    At each sample $t_k = t_0 + k\,\Delta t$ the controller reads the (possibly noisy) state,
    updates its discrete states and returns $u_k$, held on $[t_k, t_{k+1})$ (zero-order hold).
    The plant and the controller's continuous states are then integrated jointly over the
    interval by `substeps` fixed steps of the diffrax `solver` (default `diffrax.RK4()`), with
    a deterministic disturbance $d(t)$ evaluated at the solver's stage times and a stochastic one
    (`held_per_sample`, e.g. `GaussianNoise`) drawn once per sample and held over the stages.

    The loop is a `jax.lax.scan` (no Python loop over time, static shapes), so `simulate` is
    safe under `jax.jit`, `jax.vmap` and `jax.grad`. Metrics are accumulated at every sample.

    Args:
        plant: The true plant.
        controller: Any `AbstractController`.
        x0: Initial plant state.
        t_final: Horizon in s (a Python float; the number of steps is static).
        dt: Control period in s.
        disturbance: $d(t)$ entering the plant; none by default. A deterministic one is evaluated at the solver's
            stage times; a stochastic one (`held_per_sample`: `GaussianNoise`, `BrownianDisturbance`) is evaluated
            once per control sample, at $t_k$, and held over $[t_k, t_{k+1})$ (the last RK4 stage at $t_{k+1}$ would
            otherwise read the next period's draw); the terms of a `SumDisturbance` each keep their own rule.
        measurement_noise: Added to the state the controller reads; none by default. It is evaluated
            once per control sample, at $t_k$, and the value is held over $[t_k, t_{k+1})$: the
            controller's continuous states (filters, adaptive laws) integrate the measurement of
            the sample, $x(t) + n(t_k)$ inside the solver stages. For `GaussianNoise` with
            `period = dt` this is its own hold; a noise that varies within a period is sampled.
        solver: A diffrax solver, used through its `init`/`step` with a fixed step (default `qpclbf_jax.sim.RK4()`; `diffrax.Heun()`, `diffrax.Euler()`, `diffrax.Tsit5()`, ... work too).
        substeps: Solver steps per control period.
        save_every: Save one sample in this many (metrics still use every sample).
        metrics_window: `(t_start, t_end)`: only samples with $t_{start} \le t_k \le t_{end}$ enter the metrics;
            it must hold at least one sample.
        divergence_bound: If $\|x\|_\infty$ exceeds it (or $x$ is not finite) the run is frozen and flagged
            `diverged`; every float metric of a diverged run is NaN.
        lost_bound: The run is flagged `lost` when $\max_k \|e_k\|_\infty$ over the window exceeds it
            (tracking lost). None: the plant's `lost_bound` (e.g. $\pi/2$ rad for the pendulum); `math.inf` turns it off.
        lost_barrier_tolerance: ... or when the barrier is breached by more than this (`barrier_violation`,
            in the barrier's units). None: the plant's `lost_barrier_tolerance`. A diverged run is always lost.
        t0: Initial time.
        checkpoint: Rematerialisation for reverse mode. `False` (default): every step's
            intermediates are stored. `True` or `"block"`: `jax.checkpoint` each saved block, so
            reverse mode stores one carry per block (memory for long horizons; recomputes the
            forward pass once). `"step"`: `jax.checkpoint` each control step, so the tape holds
            only the carry of every step; the step is recomputed inside the backward pass. On CPU
            this is usually the fastest reverse mode too, because a step has many small
            intermediates, each of which would otherwise be written to the tape by its own kernel.

        control: `"zoh"` (default): sampled-data control, held between samples, as the thesis's
            experiments run. `"continuous"`: the control law is re-evaluated at every solver
            stage (the continuous-time feedback the thesis's proofs assume); discrete controller
            states still change only at the samples. The difference between the two is the
            sampling effect, e.g. the $O(\Delta t)$ barrier excursion of a ZCBF under a hold.

        unroll: Steps unrolled per iteration of the inner `lax.scan` (a speed knob: fewer loop
            iterations at the cost of compile time; results are identical).

    Returns:
        A `Trajectory`.

    `x0` is promoted to the plant's floating dtype (a float32 `x0` with a float64 plant, as with x64 on, runs
    in float64; build a float32 plant for a float32 run).

    Raises:
        ValueError: For a wrong `x0` shape, non-positive `t_final`/`dt`, a horizon that is not a
            whole number of periods, a `save_every` that does not divide the number of steps, a
            metrics window without a sample, or a concrete controller gain outside its range (e.g.
            `u_max <= 0`). A traced gain outside its range (under `jax.vmap`/`jit`) stops the run
            through `equinox.error_if` with the same sentence.
    """
    num_steps = _validate(plant, controller, x0, t_final, dt, substeps, save_every, divergence_bound)
    window = _validate_window(metrics_window, float(t0), float(dt), num_steps)
    lost_bound = _positive_or_default("lost_bound", lost_bound, getattr(plant, "lost_bound", math.inf))
    lost_barrier_tolerance = _positive_or_default("lost_barrier_tolerance", lost_barrier_tolerance,
                                                  getattr(plant, "lost_barrier_tolerance", math.inf))
    check_controller_gains(controller)
    x0 = jnp.asarray(x0)
    dtype = jnp.result_type(x0, *(leaf for leaf in jax.tree_util.tree_leaves(plant) if eqx.is_inexact_array(leaf)), float)
    x0 = x0.astype(dtype)
    if checkpoint not in (False, True, "block", "step"):
        raise ValueError(f"simulate: `checkpoint` must be False, True, 'block' or 'step', got {checkpoint!r}.")
    if not isinstance(unroll, int) or unroll < 1:
        raise ValueError(f"simulate: `unroll` must be an int >= 1, got {unroll!r}.")
    if control not in ("zoh", "continuous"):
        raise ValueError(f"simulate: `control` must be 'zoh' or 'continuous', got {control!r}.")
    solver = RK4() if solver is None else solver
    disturbance = NoDisturbance(plant.disturbance_dim) if disturbance is None else disturbance
    return _simulate(
        plant, controller, x0, disturbance, measurement_noise, solver,
        num_steps, float(dt), substeps, save_every, window,
        # The lost bounds are array leaves: changing them does not recompile.
        float(divergence_bound), (jnp.asarray(lost_bound, dtype), jnp.asarray(lost_barrier_tolerance, dtype)),
        float(t0), {False: False, True: "block"}.get(checkpoint, checkpoint), control == "continuous", unroll,
    )


@filter_jit
def _simulate(plant, controller, x0, disturbance, measurement_noise, solver, num_steps, dt, substeps,
              save_every, metrics_window, divergence_bound, lost_bounds, t0, checkpoint, continuous_control, unroll):
    dtype = jnp.result_type(x0, float)
    x0 = guard_traced_gains(controller, x0.astype(dtype))
    term = diffrax.ODETerm(_ClosedLoopField(plant, controller, disturbance, continuous_control))
    t_start, t_end = metrics_window
    h = dt / substeps
    continuous0, discrete0 = controller.init(jnp.asarray(t0, dtype), x0)

    # One dry call fixes the shapes of the per-sample record (computes nothing).
    u_shape, _, diag_shape = eqx.filter_eval_shape(controller.sample, jnp.asarray(t0, dtype), x0, continuous0, discrete0)
    num_outputs = diag_shape.tracking_error.shape[0]
    acc0 = MetricsAccumulator.zeros(num_outputs, u_shape.shape[0], dtype)

    def sample_noise(k):
        # The measurement noise and the held part of the disturbance of sample k (t_k), both held over
        # [t_k, t_{k+1}), solver stages included (see `_ClosedLoopField`).
        t = jnp.asarray(t0 + k * dt, dtype)
        return (None if measurement_noise is None else measurement_noise(t)), disturbance.sample_held(t)

    def step(carry, k):
        x_parts, continuous, discrete, acc, diverged, (noise, held) = carry
        x = _join_state(x_parts)
        t = jnp.asarray(t0 + k * dt, dtype)  # a float32 run stays float32
        x_meas = x if noise is None else x + noise
        u, discrete, diag = controller.sample(t, x_meas, continuous, discrete)
        in_window = (t >= t_start - 1e-12) & (t <= t_end + 1e-12) & ~diverged
        relaxed = diag.qp_status == QPStatus.relaxed._value
        acc = acc.update(diag, u, in_window, relaxed)
        y = (x_parts, continuous)
        for j in range(substeps):  # static, small: unrolled
            ta, tb = t + j * h, t + (j + 1) * h
            state = solver.init(term, ta, tb, y, (u, discrete, noise, held))
            y, _, _, _, _ = solver.step(term, ta, tb, y, (u, discrete, noise, held), state, made_jump=True)
        x_parts_new, continuous_new = y
        # The state's test reads its components (no stacked copy); the controller's continuous states
        # need only be finite.
        ok = _within_bound(x_parts_new, divergence_bound)
        for leaf in jax.tree_util.tree_leaves(continuous_new):
            ok = ok & _all(jnp.isfinite(leaf))
        diverged_new = diverged | ~ok
        # Freeze a diverged member so that a vmapped sweep never propagates inf/NaN.
        keep = lambda new, old: jnp.where(diverged_new, old, new)
        x_parts_new = jax.tree_util.tree_map(keep, x_parts_new, x_parts)
        continuous_new = jax.tree_util.tree_map(keep, continuous_new, continuous)
        record = (t, x, u, diag, continuous, discrete)
        # The next sample's noise (and held disturbance) is drawn here and carried: a carried value is computed once, whereas a draw
        # used where it is drawn is recomputed by XLA inside every fusion that reads it (5 copies of a normal's
        # inverse-erf polynomial per step, measured: 3x the noise-free step).
        return (x_parts_new, continuous_new, discrete, acc, diverged_new, sample_noise(k + 1)), record

    if checkpoint == "step":
        # prevent_cse=False: scan already keeps the remat separate, and the optimisation barrier of the
        # default would stop XLA hoisting gain-only work (eigenvalues of P, Riccati data) out of the loop.
        step = jax.checkpoint(step, prevent_cse=False)

    def block(carry, block_index):
        first = block_index * save_every
        carry, record = step(carry, first)
        if save_every > 1:
            carry, _ = jax.lax.scan(lambda c, k: (step(c, k)[0], None), carry, first + 1 + jnp.arange(save_every - 1),
                                    unroll=min(unroll, save_every - 1))
        return carry, record

    if checkpoint == "block":
        block = jax.checkpoint(block, prevent_cse=False)
    carry0 = (_split_state(x0, plant.state_dim <= SPLIT_STATE_MAX), continuous0, discrete0, acc0, jnp.asarray(False),
              sample_noise(0))
    num_blocks = num_steps // save_every
    (x_final, cont_final, disc_final, acc, diverged, _), records = jax.lax.scan(block, carry0, jnp.arange(num_blocks))
    x_final = _join_state(x_final)
    ts, xs, us, diags, conts, discs = records
    return Trajectory(
        ts=ts, xs=xs, us=us, diagnostics=diags, controller_states=conts, discrete_states=discs,
        final_x=x_final, final_controller_state=(cont_final, disc_final),
        metrics=acc.finalise(dt, diverged, *lost_bounds), diverged=diverged,
    )
