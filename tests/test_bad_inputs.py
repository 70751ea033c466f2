"""Bad inputs, table-driven: each is refused before any compute with one line naming the field and the allowed values.

Scenario cases mutate a shipped scenario file and go through `parse_scenario` (what `qpclbf check` runs); API cases
call the library. A fixture replaces the compiled closed loop by a function that fails, so an error raised only
once compute has started fails the test. Traced values (inside `jax.vmap`) cannot be checked in Python: they
stop the run through `equinox.error_if` with the same sentence (the last tests).
"""

import copy
import functools
import re

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tomllib

from qpclbf_jax import simulate
from qpclbf_jax.certificates import rapid_exponential_clf
from qpclbf_jax.controllers import QPARCLF, QPCLF
from qpclbf_jax.experiments import parse_scenario
from qpclbf_jax.experiments._schema import SCENARIO_DIR
from qpclbf_jax.plants import FlexibleJoint, FootLeg, InvertedPendulum, OverheadCrane
from qpclbf_jax.sim import SinusoidReference

from .helpers import make_qp_clf


@functools.cache
def _shipped(name):
    return tomllib.loads((SCENARIO_DIR / f"{name}.toml").read_text())


def _set(table_path, **values):
    """A mutation: update the (nested) table at `table_path` ("simulation", "experiment", "disturbance.0")."""

    def mutate(data):
        table = data
        for part in table_path.split("."):
            table = table[int(part)] if part.isdigit() else table.setdefault(part, {})
        table.update(values)

    return mutate


def _drop(table_path, key):
    def mutate(data):
        table = data
        for part in table_path.split("."):
            table = table[int(part)] if part.isdigit() else table[part]
        del table[key]

    return mutate


def _add_disturbance(**spec):
    return lambda data: data.setdefault("disturbance", []).append(spec)


E22, E23 = "e2.2-baseline-surface", "e2.3-arclbf-push"
C1, C2, C3, C3S = "ch3-c1-foot-leg", "ch3-c2-foot-leg-push", "ch3-c3-crane", "ch3-sweep-foot-leg"
C4, C4S, C5, C5S = "ch4-flexible-joint", "ch4-sweep-flexible-joint", "ch5-case1-mass-damper", "ch5-sweep-case1"

# (id, shipped scenario, mutation, the field the message names, the allowed values it states)
SCENARIO_CASES = [
    # [experiment], per runner
    ("surface-experiment-key", E22, _set("experiment", measurement_noise=False), r"experiment\.measurement_noise",
     r"expected one of.*trajectory_cell"),
    ("single-experiment-key", E23, _set("experiment", also_continuous=True), r"experiment\.also_continuous", r"takes no"),
    ("ch3-misspelt-key", C1, _set("experiment", measurment_noise=False), r"experiment\.measurment_noise",
     r"did you mean 'measurement_noise'.*expected one of"),
    ("ch3-noise-not-bool", C1, _set("experiment", measurement_noise="yes"), r"experiment\.measurement_noise", r"true or false"),
    ("ch3-fall-after-negative", C1, _set("experiment", fall_after=-1.0), r"experiment\.fall_after", r">= 0"),
    ("ch3-noise-seed-float", C1, _set("experiment", noise_seed=1.5), r"experiment\.noise_seed", r"integer"),
    ("ch3-noise-std-negative", C1, _set("experiment", noise_position_std=-1e-4), r"experiment\.noise_position_std", r">= 0"),
    ("ch3-noise-std-string", C1, _set("experiment", noise_velocity_std="1e-3"), r"experiment\.noise_velocity_std", r"number"),
    ("experiment-not-table", C1, lambda d: d.update(experiment=3), r"`experiment`", r"expected a table"),
    ("ch3-sweep-empty-axis", C3S, _set("experiment", uncertainty=[]), r"experiment\.uncertainty", r"non-empty list"),
    ("ch3-sweep-uncertainty-range", C3S, _set("experiment", uncertainty=[0.0, -1.5]), r"experiment\.uncertainty\[1\]",
     r"\(-1(\.0)?, inf\)"),
    ("ch3-sweep-push-string", C3S, _set("experiment", push="big"), r"experiment\.push", r"list of numbers"),
    ("ch3-sweep-push-duration", C3S, _set("experiment", push_duration=0.0), r"experiment\.push_duration", r"> 0"),
    ("ch3-sweep-foreign-key", C3S, _set("experiment", fall_after=0.5), r"experiment\.fall_after", r"expected one of"),
    ("ch4-table-experiment-key", C4, _set("experiment", seeds=3), r"experiment\.seeds", r"takes no"),
    ("ch4-sweep-missing", C4S, _drop("experiment", "parameter_error"), r"experiment\.parameter_error", r"required \(vector"),
    ("ch4-sweep-negative-scale", C4S, _set("experiment", disturbance_scale=[-1.0]), r"experiment\.disturbance_scale\[0\]",
     r">= 0"),
    ("ch4-sweep-non-number", C4S, _set("experiment", parameter_error=["a"]), r"experiment\.parameter_error\[0\]", r"number"),
    ("ch5-sweep-seeds-missing", C5S, _drop("experiment", "seeds"), r"experiment\.seeds", r"required \(int"),
    ("ch5-sweep-seeds-zero", C5S, _set("experiment", seeds=0), r"experiment\.seeds", r"> 0"),
    ("ch5-sweep-seeds-float", C5S, _set("experiment", seeds=2.5), r"experiment\.seeds", r"integer"),
    ("ch5-sweep-tolerance-string", C5S, _set("experiment", tolerance="small"), r"experiment\.tolerance", r"number"),
    ("ch5-sweep-noise-size", C5S, _set("experiment", noise_std=[0.1, 0.1, 0.1]), r"experiment\.noise_std", r"1 or 1 entries"),
    ("ch5-sweep-scale-zero", C5S, _set("experiment", a0_scale=[0.0, 1.0]), r"experiment\.a0_scale\[0\]", r"> 0"),
    ("ch5-sweep-empty-scale", C5S, _set("experiment", b0_scale=[]), r"experiment\.b0_scale", r"non-empty list"),
    ("ch5-case-not-bool", C5, _set("experiment", also_continuous=1), r"experiment\.also_continuous", r"true or false"),
    ("ch5-case-misspelt", C5, _set("experiment", also_continous=True), r"experiment\.also_continous",
     r"did you mean 'also_continuous'"),
    # metrics window, against the horizon
    ("window-after-horizon", E22, _set("simulation", metrics_window=[60.0, 70.0]), r"simulation\.metrics_window",
     r"0 <= start < end <= t_final = 50"),
    ("window-reversed", E22, _set("simulation", metrics_window=[10.0, 5.0]), r"simulation\.metrics_window", r"start < end"),
    ("window-negative", E22, _set("simulation", metrics_window=[-1.0, 5.0]), r"simulation\.metrics_window", r"0 <= start"),
    ("window-past-last-sample", E22, _set("simulation", metrics_window=[49.9995, 50.0]), r"simulation\.metrics_window",
     r"start <= 49\.999"),
    ("window-three-entries", E22, _set("simulation", metrics_window=[0.0, 1.0, 2.0]), r"simulation\.metrics_window",
     r"list of 2 numbers"),
    # lost bounds
    ("lost-bound-negative", E22, _set("simulation", lost_bound=-1.0), r"simulation\.lost_bound", r"number > 0"),
    ("lost-bound-string", E22, _set("simulation", lost_bound="big"), r"simulation\.lost_bound", r"number > 0"),
    ("lost-barrier-zero", E22, _set("simulation", lost_barrier_tolerance=0.0), r"simulation\.lost_barrier_tolerance",
     r"number > 0"),
    ("lost-bound-nan", E22, _set("simulation", lost_bound=float("nan")), r"simulation\.lost_bound", r"number > 0"),
    # disturbances, against the plant and the horizon
    ("push-too-wide", E22, _add_disturbance(type="push", magnitude=[1.0, 2.0, 3.0]), r"disturbance\[0\]\.magnitude",
     r"list of 1 number"),
    ("push-after-horizon", E22, _add_disturbance(type="push", magnitude=[1.0], start=60.0), r"disturbance\[0\]\.start",
     r"\[0, t_final = 50\)"),
    ("push-negative-start", E22, _add_disturbance(type="push", magnitude=[1.0], start=-1.0), r"disturbance\[0\]\.start",
     r">= 0"),
    ("push-zero-duration", E22, _add_disturbance(type="push", magnitude=[1.0], duration=0.0), r"disturbance\[0\]\.duration",
     r"> 0"),
    ("push-missing-magnitude", E22, _add_disturbance(type="push"), r"disturbance\[0\]\.magnitude", r"required"),
    ("sinusoid-disturbance-size", E22, _add_disturbance(type="sinusoid", amplitude=[1.0, 2.0]),
     r"disturbance\[0\]\.amplitude", r"1 or 1 number"),
    ("noise-size", E22, _add_disturbance(type="noise", std=[0.1, 0.1, 0.1]), r"disturbance\[0\]\.std", r"1 or 1 number"),
    ("noise-negative", E22, _add_disturbance(type="noise", std=[-0.1]), r"disturbance\[0\]\.std\[0\]", r">= 0"),
    ("disturbance-type", E22, _add_disturbance(type="gust", magnitude=[1.0]), r"disturbance\[0\]\.type", r"one of"),
    ("foot-leg-push-narrow", C2, _set("disturbance.0", magnitude=[30.0]), r"disturbance\[0\]\.magnitude",
     r"list of 3 number"),
    ("foot-leg-push-late", C2, _set("disturbance.1", start=200.0), r"disturbance\[1\]\.start", r"t_final = 100"),
    ("flexible-joint-noise-size", C4, _set("disturbance.1", std=[0.3, 0.3, 0.3]), r"disturbance\[1\]\.std", r"1 or 2"),
    # reference, against the plant's tracked outputs
    ("reference-amplitude-wide", E22, _set("reference", amplitude=[0.5, 0.5, 0.5]), r"reference\.amplitude",
     r"list of 1 number"),
    ("reference-frequency-wide", E22, _set("reference", angular_frequency=[1.0, 2.0]), r"reference\.angular_frequency",
     r"list of 1 number"),
    ("reference-type", E22, _set("reference", type="square"), r"reference\.type", r"one of \['constant', 'sinusoid'\]"),
    ("reference-misspelt", E22, _set("reference", amplitud=[0.5]), r"reference\.amplitud", r"did you mean 'amplitude'"),
    ("reference-setpoint-wide", E22, lambda d: d.update(reference={"type": "constant", "setpoint": [0.0, 1.0]}),
     r"reference\.setpoint", r"list of 1 number"),
    ("crane-reference-wide", C3, _set("reference", amplitude=[0.8, 0.8]), r"reference\.amplitude", r"list of 1 number"),
    # typos everywhere get a did-you-mean
    ("top-level-typo", E22, lambda d: d.update(simulaton={}), r"`simulaton`", r"did you mean 'simulation'"),
    ("simulation-typo", E22, _set("simulation", t_finl=5.0), r"simulation\.t_finl", r"did you mean 't_final'"),
    ("controller-typo", E22, _set("controller", robust_gian=1.0), r"controller\.robust_gian", r"did you mean 'robust_gain'"),
    # the rest of [simulation] and the sweep
    ("sweep-axis-range", E22, lambda d: d["sweep"]["axes"].update(delta_theta=[-1.5, 0.0]), r"sweep\.axes\.delta_theta",
     r"multiplicative uncertainty must lie in \(-1, inf\)"),
    ("sweep-axis-unknown", E22, lambda d: d["sweep"].update(axes={"delta_c": [0.0]}), r"sweep\.axes\.delta_c",
     r"expected one of \['delta_b', 'delta_theta'\]"),
    ("x0-string", E22, _set("simulation", x0=["a", 0.0]), r"simulation\.x0\[0\]", r"number"),
    ("horizon-not-multiple", E22, _set("simulation", t_final=1.0005, dt=0.001), r"simulation\.t_final", r"whole number"),
    ("solver-unknown", E22, _set("simulation", solver="rk5"), r"simulation\.solver", r"one of \['rk4'"),
    ("control-unknown", E22, _set("simulation", control="hybrid"), r"simulation\.control", r"one of \['zoh', 'continuous'\]"),
    ("divergence-bound-zero", E22, _set("simulation", divergence_bound=0.0), r"simulation\.divergence_bound", r"> 0"),
    ("unroll-zero", E22, _set("simulation", unroll=0), r"simulation\.unroll", r"> 0"),
    ("runner-unknown", E22, _set("scenario", runner="tabel"), r"scenario\.runner", r"one of"),
]


@pytest.fixture
def no_compute(monkeypatch):
    """Replace the compiled closed loop: reaching it means the input was not refused at the boundary."""
    import qpclbf_jax.sim._simulate as sim_module

    def refuse(*args, **kwargs):
        raise AssertionError("compute started before the bad input was refused")

    monkeypatch.setattr(sim_module, "_simulate", refuse)


def _assert_one_line(err, field, allowed):
    message = str(err)
    assert "\n" not in message, message
    assert re.search(field, message), f"field {field!r} not named in: {message}"
    assert re.search(allowed, message), f"allowed values {allowed!r} not stated in: {message}"


@pytest.mark.parametrize("name, mutate, field, allowed", [c[1:] for c in SCENARIO_CASES], ids=[c[0] for c in SCENARIO_CASES])
def test_bad_scenario_is_refused_at_check(name, mutate, field, allowed, no_compute):
    data = copy.deepcopy(_shipped(name))
    mutate(data)
    with pytest.raises(ValueError) as err:
        parse_scenario(data)
    _assert_one_line(err.value, field, allowed)


def _pendulum_clf_kwargs(**overrides):
    kwargs = dict(reference=SinusoidReference(0.5, 1.0), model=InvertedPendulum(), clf=rapid_exponential_clf(jnp.eye(2), 2.0),
                  robust_gain=1.2, slack_weight=100.0, u_max=3.0)
    kwargs.update(overrides)
    return kwargs


@functools.cache
def _clf_3x3():
    # A valid 2x2 RES-CLF with a 3x3 P swapped in (no second Riccati solve to compile).
    return eqx.tree_at(lambda c: c.P, rapid_exponential_clf(jnp.eye(2), 2.0), jnp.eye(3))


def _arclf(**overrides):
    return QPARCLF(**_pendulum_clf_kwargs(**{"eta_a": 1.0, "eta_b": 1.0, "theta0": jnp.zeros(2), **overrides}))


def _run(controller=None, x0=None, **kwargs):
    kwargs = {"t_final": 0.1, "dt": 1e-3, **kwargs}
    return simulate(InvertedPendulum(), controller or make_qp_clf(), jnp.zeros(2) if x0 is None else x0, **kwargs)


UNCERTAINTY = r"multiplicative uncertainty must lie in \(-1, inf\) \(the plant's sign must not flip\)"
SCALE = r"a parameter scale factor must lie in \(0, inf\)"
# (id, call, the field the message names, the allowed values it states)
API_CASES = [
    ("perturbed-delta-theta", lambda: InvertedPendulum().perturbed(-1.5, 0.0), r"delta_theta", UNCERTAINTY),
    ("perturbed-delta-b", lambda: InvertedPendulum().perturbed(0.0, -1.0), r"delta_b", UNCERTAINTY),
    ("perturbed-nan", lambda: InvertedPendulum().perturbed(float("nan"), 0.0), r"delta_theta", UNCERTAINTY),
    ("foot-leg-scaled", lambda: FootLeg().scaled(0.0), r"FootLeg\.scaled: `factor`", SCALE),
    ("crane-scaled", lambda: OverheadCrane().scaled(-1.0), r"OverheadCrane\.scaled: `factor`", SCALE),
    ("flexible-joint-scaled", lambda: FlexibleJoint().scaled(0.0), r"scaled: `factor`", SCALE),
    ("window-outside-horizon", lambda: _run(metrics_window=(20.0, 30.0)), r"metrics_window",
     r"at least one control sample of \[t0, t0 \+ \(N-1\) dt\] = \[0, 0\.099\]"),
    ("window-reversed", lambda: _run(metrics_window=(0.05, 0.01)), r"metrics_window", r"t_start <= t_end"),
    ("window-between-samples", lambda: _run(metrics_window=(0.0101, 0.0102)), r"metrics_window", r"at least one control sample"),
    ("window-not-a-pair", lambda: _run(metrics_window=(0.0,)), r"metrics_window", r"pair \(t_start, t_end\)"),
    ("lost-bound-negative", lambda: _run(lost_bound=-1.0), r"lost_bound", r"number > 0"),
    ("lost-barrier-string", lambda: _run(lost_barrier_tolerance="x"), r"lost_barrier_tolerance", r"number > 0"),
    ("clf-size", lambda: QPCLF(**_pendulum_clf_kwargs(clf=_clf_3x3())), r"QPCLF\.clf\.P",
     r"shape \(2, 2\)"),
    ("reference-size", lambda: QPCLF(**_pendulum_clf_kwargs(reference=SinusoidReference(jnp.array([0.5, 0.5, 0.5]), 1.0))),
     r"QPCLF\.reference", r"1 component"),
    ("arclf-theta0-size", lambda: _arclf(theta0=jnp.zeros(3)), r"QPARCLF\.theta0", r"shape \(2,\)"),
    ("arclf-clf-size", lambda: _arclf(clf=_clf_3x3()), r"QPARCLF\.clf\.P", r"shape \(2, 2\)"),
    ("arclf-reference-size", lambda: _arclf(reference=SinusoidReference(jnp.array([0.5, 0.5]), 1.0)), r"QPARCLF\.reference",
     r"1 component"),
    ("u-max-negative", lambda: make_qp_clf(u_max=-3.0), r"u_max", r"> 0"),
    ("u-max-replaced", lambda: _run(eqx.tree_at(lambda c: c.u_max, make_qp_clf(), jnp.asarray(-3.0))), r"QPCLF\.u_max",
     r"values > 0"),
    ("slack-weight-replaced", lambda: _run(eqx.tree_at(lambda c: c.slack_weight, make_qp_clf(), jnp.asarray(0.0))),
     r"QPCLF\.slack_weight", r"values > 0"),
    ("robust-gain-replaced", lambda: _run(eqx.tree_at(lambda c: c.robust_gain, make_qp_clf(), jnp.asarray(-0.5))),
     r"QPCLF\.robust_gain", r"values >= 0"),
    ("x0-shape", lambda: _run(x0=jnp.zeros(3)), r"x0", r"shape \(2,\)"),
]


@pytest.mark.parametrize("call, field, allowed", [c[1:] for c in API_CASES], ids=[c[0] for c in API_CASES])
def test_bad_api_input_is_refused_before_compute(call, field, allowed, no_compute):
    with pytest.raises(ValueError) as err:
        call()
    _assert_one_line(err.value, field, allowed)


def test_battery_size():
    # The acceptance: >= 80 kinds with the CLI's; this file holds the API and scenario-file ones.
    assert len(SCENARIO_CASES) + len(API_CASES) + 3 >= 60  # + the traced and dtype cases below


def test_sweep_axis_and_perturbed_say_the_same_sentence():
    data = copy.deepcopy(_shipped(E22))
    data["sweep"]["axes"]["delta_theta"] = [-1.5, 0.0]
    with pytest.raises(ValueError) as from_file:
        parse_scenario(data)
    with pytest.raises(ValueError) as from_api:
        InvertedPendulum().perturbed(-1.5, 0.0)
    sentence = lambda e: str(e.value).split(": ", 2)[-1].rsplit(", got", 1)[0]
    assert sentence(from_file) == sentence(from_api)


def test_traced_invalid_u_max_under_vmap_stops_the_run():
    controller = make_qp_clf()
    run = jax.vmap(lambda u_max: _run(eqx.tree_at(lambda c: c.u_max, controller, u_max), t_final=0.01).metrics.rmse)
    np.testing.assert_array_equal(np.isfinite(np.asarray(run(jnp.array([1.0, 3.0])))), True)  # valid gains run
    with pytest.raises(Exception, match=r"traced QPCLF\.u_max is outside its range; it must hold values > 0"):
        jax.block_until_ready(run(jnp.array([1.0, -3.0])))


def test_traced_invalid_uncertainty_under_vmap_stops_the_run():
    with pytest.raises(Exception, match=r"perturbed: `delta_b`: " + UNCERTAINTY):
        jax.block_until_ready(jax.vmap(lambda db: InvertedPendulum().perturbed(0.0, db).b)(jnp.array([0.0, -2.0])))


def test_float32_x0_is_promoted_to_the_plants_dtype():
    # With x64 on, the plant is float64: a float32 x0 runs in float64 (it used to fail inside lax.scan).
    traj = _run(x0=jnp.zeros(2, jnp.float32))
    assert traj.xs.dtype == jnp.float64
    np.testing.assert_allclose(np.asarray(traj.xs), np.asarray(_run().xs), rtol=0, atol=0)
