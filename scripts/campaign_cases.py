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
_PAPER = {**_CCPSO, "ccpso.polish_generations": 0}
CASES: dict[str, Case] = {
    "ccpso": Case("CCPSO-MPC with repair and the polish (scenario's CCPSO settings)", _CCPSO),
    "ccpso-paper": Case("CCPSO-MPC with repair, the paper's (no polish)", _PAPER),
    "ccpso-norepair": Case(
        "CCPSO-MPC with the polish, without repair", {**_CCPSO, "ccpso.repair": False}
    ),
    "ccpso-paper-norepair": Case(
        "CCPSO-MPC without repair, the paper's (no polish)", {**_PAPER, "ccpso.repair": False}
    ),
    "sqp": Case("SQP-MPC (SLSQP, plans exchanged once per step)", {"mpc.optimizer": "sqp"}),
    "sqp-2": Case(
        "SQP-MPC, two Jacobi exchanges per step", {"mpc.optimizer": "sqp", "mpc.sqp_exchanges": 2}
    ),
    "central": Case(
        "centralised NMPC, e_jy(t_k + T) = 0 for every robot (CasADi, IPOPT)",
        {"mpc.optimizer": "central"},
    ),
    "exact": Case(
        "exact best responses (IPOPT), two exchanges per step", {"mpc.optimizer": "exact"}
    ),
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
# The references (central, exact) need the optional CasADi extra (pip install -e '.[optimum]').
DEFAULT_CASES = (
    "ccpso",
    "ccpso-paper",
    "ccpso-paper-norepair",
    "ccpso-norepair",
    "sqp",
    "sqp-2",
    "central",
    "exact",
)
# Figs. 3 and 4: the paper's CCPSO without and with repair (both needed), then ours if it ran.
REPAIR_CASES = ("ccpso-paper-norepair", "ccpso-paper", "ccpso")
# Fig. 5 draws CCPSO-MPC against SQP-MPC, with whichever of the others ran beside them.
SQP_PAIR = ("ccpso", "sqp")
FIG5_CASES = ("ccpso", "ccpso-paper", "sqp", "sqp-2", "exact", "central")
# Short names for the figures' legends.
LABELS = {
    "ccpso": "CCPSO-MPC, repair and polish",
    "ccpso-paper": "CCPSO-MPC, the paper's",
    "ccpso-norepair": "CCPSO-MPC without repair",
    "ccpso-paper-norepair": "CCPSO-MPC without repair, the paper's",
    "sqp": "SQP-MPC",
    "sqp-2": "SQP-MPC, 2 exchanges",
    "central": "centralised optimum",
    "exact": "exact best responses, 2 exchanges",
}


def seeded(scenario: Scenario) -> bool:
    """Whether the run depends on run.seed: only CCPSO draws random numbers; SQP and the
    references give the same run for every seed, so a campaign runs them once."""
    return scenario.mpc.optimizer == "ccpso"


def case_scenario(base: Scenario, case: str, seed: int) -> Scenario:
    """The base scenario with a case's settings and run.seed = seed."""
    data = base.to_dict()
    for dotted, value in CASES[case].settings.items():
        table, key = dotted.split(".")
        data[table][key] = value
    data["run"]["seed"] = seed
    return scenario_from_dict(data)
