"""Thesis experiments as scenario files, with runners that write JSON + PNG and claims tables."""

from ._claims import evaluate_claims as evaluate_claims, register_claims as register_claims
from ._reproduce import (
    registered_experiments as registered_experiments,
    reproduce as reproduce,
    scenario_chapter as scenario_chapter,
)
from ._run import Progress as Progress, format_table as format_table, quick_version as quick_version, run_scenario as run_scenario
from ._schema import (
    Scenario as Scenario,
    available_scenarios as available_scenarios,
    load_scenario as load_scenario,
    parse_scenario as parse_scenario,
)
