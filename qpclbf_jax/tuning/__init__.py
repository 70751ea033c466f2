"""Gain tuning by gradient: differentiable closed-loop costs, an optax loop, grid and worst-case search."""

from ._fit import (
    StepInfo as StepInfo,
    TuningResult as TuningResult,
    TuningState as TuningState,
    make_tuner as make_tuner,
    plot_history as plot_history,
    save_history as save_history,
    tune as tune,
)
from ._gains import (
    AbstractBijector as AbstractBijector,
    GainSpace as GainSpace,
    Interval as Interval,
    LogPositive as LogPositive,
    Positive as Positive,
    Real as Real,
)
from ._objectives import (
    COST_TERMS as COST_TERMS,
    ClosedLoopCost as ClosedLoopCost,
    aggregate as aggregate,
    estimation_error as estimation_error,
    smooth_peak as smooth_peak,
    smooth_violation as smooth_violation,
)
from ._presets import (
    PRESETS as PRESETS,
    TuningPreset as TuningPreset,
    available_presets as available_presets,
    format_tuning as format_tuning,
    run_tuning as run_tuning,
)
from ._scenario import (
    batch_objective as batch_objective,
    batch_size as batch_size,
    product_batch as product_batch,
    scenario_cell_cost as scenario_cell_cost,
)
from ._search import (
    GridSearchResult as GridSearchResult,
    WorstCaseResult as WorstCaseResult,
    grid_search as grid_search,
    worst_case_search as worst_case_search,
)
