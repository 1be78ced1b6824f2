"""A campaign's cases: the paper's and the ablations, each a set of scenario settings."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from world.model.scenario import Scenario
from world.model.scenario_file import scenario_from_dict


@dataclass(frozen=True)
class Case:
    """A campaign case: what it is and the scenario keys it sets ("table.key": value)."""

    description: str
    settings: dict[str, Any]


_CCPSO = {"mpc.optimizer": "ccpso", "ccpso.repair": True}
CASES: dict[str, Case] = {
    "ccpso": Case("CCPSO-MPC with repair (scenario's CCPSO settings)", _CCPSO),
    "ccpso-norepair": Case(
        "CCPSO-MPC without repair", {"mpc.optimizer": "ccpso", "ccpso.repair": False}
    ),
    "sqp": Case("SQP-MPC (SLSQP, plans exchanged once per step)", {"mpc.optimizer": "sqp"}),
    "ccpso-warm": Case(
        "CCPSO, warm start from the shifted plan", {**_CCPSO, "ccpso.warm_start": True}
    ),
    "ccpso-cold": Case("CCPSO, random initialisation only", {**_CCPSO, "ccpso.warm_start": False}),
    "ccpso-reeval": Case(
        "CCPSO, stale bests re-evaluated", {**_CCPSO, "ccpso.reevaluate_bests": True}
    ),
    "ccpso-noreeval": Case("CCPSO, stale bests kept", {**_CCPSO, "ccpso.reevaluate_bests": False}),
    **{
        f"ccpso-clamp{clamp:g}": Case(
            f"CCPSO, velocity clamp {clamp:g} x box width",
            {**_CCPSO, "ccpso.velocity_clamp": clamp},
        )
        for clamp in (0.1, 0.2, 0.5, 1.0)
    },
}
DEFAULT_CASES = ("ccpso", "ccpso-norepair", "sqp")
# Figures: (without repair, with repair) for Figs. 3 and 4, (proposed, baseline) for Fig. 5.
REPAIR_PAIR = ("ccpso-norepair", "ccpso")
SQP_PAIR = ("ccpso", "sqp")


def case_scenario(base: Scenario, case: str, seed: int) -> Scenario:
    """The base scenario with a case's settings and run.seed = seed."""
    data = base.to_dict()
    for dotted, value in CASES[case].settings.items():
        table, key = dotted.split(".")
        data[table][key] = value
    data["run"]["seed"] = seed
    return scenario_from_dict(data)
