"""The run record: what a run did, in one .npz file that anyone can recompute e(t) and E_T from."""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from world.errors import error_norm, performance_index, robot_errors
from world.scenario import Scenario, scenario_from_json


@dataclass(frozen=True)
class RunRecord:
    """Arrays of one run, K steps, M robots, horizon N, L generations.

    t: (K + 1,) s; states: (K + 1, M, 3) true [x, y, theta]; inputs: (K, M, 2) applied [v, omega];
    plans: (K, M, N, 2) each step's final plan; reference: (K + 1, 3); error: (K + 1,) e(t);
    error_robot: (K + 1, M, 3) e_j; E_T: () index (18); repaired: (K, M) bool, the plan passed
    the repair; generations: (K, M) generations run; terminal_residual: (K, M) |e_jy(t_k + T)| of
    the plan against the neighbours' final bests; opening_residual: (K, M) the same for the
    opening plan (the shifted previous plan, unrepaired); cost: (K, M) its cost J_j;
    cost_history: (K, M, L) global-best cost after each generation (NaN past the last one run);
    compute_s: (K, M) wall time of each robot's optimisation (a refined plan's: from the start
    of the step to the end of the refinement); deadline_met: (K, M) bool;
    stale_bests: (K, M) neighbour bests used older than a round asked for (its own number in
    lockstep, at most max_lag fewer in realtime; a refinement's rounds, which never wait,
    included);
    input_missing: (K, M) bool, the world applied the plan's tail (or a stop) instead;
    refined: (K, M) bool, the applied plan is a realtime agent's refinement: its final report,
    in by the tick, replaced its first (not final) one with more generations (False in
    lockstep and in older records); refinement_late: (K, M) bool, the agent's final report
    came after the tick, so its first report was applied (False in lockstep and in older
    records);
    dropped_messages: () bad or stale payloads dropped; injected_drops, injected_delays: (M,)
    best messages each robot's fault injection dropped or delayed (scenario [faults]); tick_late_s:
    (K,) how late the world published step k's states against its wall-clock schedule
    (realtime mode; 0 in lockstep); input_slack_s: (K, M) how long before step k's deadline
    (the next tick) robot j's report reached the world (realtime mode; NaN in lockstep and for
    a report that did not come in time; the first report when the agent refined): what the
    agents' margin leaves; cpu_stolen, cpu_idle: (K,) the shares of the machine's CPU time
    (all cores, Linux's /proc/stat) during step k that the hypervisor took from this machine
    and that nothing used (measured by the world process; NaN in-process, off Linux and in
    older records); scenario: the resolved scenario as JSON.
    """

    t: np.ndarray
    states: np.ndarray
    inputs: np.ndarray
    plans: np.ndarray
    reference: np.ndarray
    error: np.ndarray
    error_robot: np.ndarray
    E_T: np.ndarray
    repaired: np.ndarray
    generations: np.ndarray
    terminal_residual: np.ndarray
    opening_residual: np.ndarray
    cost: np.ndarray
    cost_history: np.ndarray
    compute_s: np.ndarray
    deadline_met: np.ndarray
    stale_bests: np.ndarray
    input_missing: np.ndarray
    refined: np.ndarray
    refinement_late: np.ndarray
    dropped_messages: np.ndarray
    injected_drops: np.ndarray
    injected_delays: np.ndarray
    tick_late_s: np.ndarray
    input_slack_s: np.ndarray
    cpu_stolen: np.ndarray
    cpu_idle: np.ndarray
    scenario: str

    def save(self, path: str | Path) -> None:
        """Write atomically: a reader never sees half a record."""
        path = Path(path)
        tmp = path.with_name(path.name + ".partial.npz")
        np.savez_compressed(tmp, **{f.name: getattr(self, f.name) for f in fields(self)})
        tmp.replace(path)

    @classmethod
    def load(cls, path: str | Path) -> RunRecord:
        """Read a run.npz; a file that is not one raises ValueError naming what is wrong."""
        try:
            with np.load(path, allow_pickle=False) as data:
                values = {f.name: data[f.name] for f in fields(cls) if f.name in data}
        except (zipfile.BadZipFile, EOFError) as exc:
            raise ValueError(f"not an .npz archive ({exc})") from None
        missing = sorted({"states", "inputs", "scenario"} - set(values))
        if missing:
            raise ValueError(f"not a run record: no {', '.join(missing)}")
        # Records written before the fault fields existed: no faults, no lateness.
        robots = values["states"].shape[1]
        values.setdefault("injected_drops", np.zeros(robots, dtype=np.int64))
        values.setdefault("injected_delays", np.zeros(robots, dtype=np.int64))
        values.setdefault("tick_late_s", np.zeros(len(values["inputs"])))
        values.setdefault("input_slack_s", np.full(values["inputs"].shape[:2], np.nan))
        values.setdefault("cpu_stolen", np.full(len(values["inputs"]), np.nan))
        values.setdefault("cpu_idle", np.full(len(values["inputs"]), np.nan))
        for name in ("refined", "refinement_late"):
            values.setdefault(name, np.zeros(values["inputs"].shape[:2], dtype=bool))
        values["scenario"] = str(values["scenario"])
        try:
            return cls(**values)
        except TypeError:
            absent = sorted(f.name for f in fields(cls) if f.name not in values)
            raise ValueError(f"not a run record: no {', '.join(absent)}") from None

    def resolved_scenario(self) -> Scenario:
        return scenario_from_json(self.scenario)


# Fields that measure the machine a run ran on, not the run: they differ between two runs of
# the same scenario and seed, whose other fields are bit-identical.
MACHINE_FIELDS = frozenset({"compute_s", "tick_late_s", "input_slack_s", "cpu_stolen", "cpu_idle"})


@dataclass(frozen=True)
class Evaluation:
    """reference: (K + 1, 3); error_robot: (K + 1, M, 3); error: (K + 1,); E_T: float."""

    reference: np.ndarray
    error_robot: np.ndarray
    error: np.ndarray
    E_T: float


def evaluate_states(scenario: Scenario, states: np.ndarray) -> Evaluation:
    """e_j, e(t) and E_T of true states (K + 1, M, 3), with the pattern in force at each t."""
    t = np.arange(len(states)) * scenario.run.dt_s
    reference = scenario.reference.sample(t)
    nbr_index, nbr_weight = scenario.neighbor_table()
    errors = robot_errors(
        states, scenario.offsets_at(t), reference, nbr_index, nbr_weight, scenario.mu
    )
    error = error_norm(errors, np.asarray(scenario.mpc.q))
    return Evaluation(reference, errors, error, performance_index(error, scenario.run.dt_s))


def per_step_arrays(steps: int, robots: int, generations: int) -> dict[str, np.ndarray]:
    """The record's (K, M, ...) per-step arrays at their defaults: no step done yet, every
    deadline met, nothing stale or missing; the loops fill them step by step."""
    return {
        "repaired": np.zeros((steps, robots), dtype=bool),
        "generations": np.zeros((steps, robots), dtype=np.int64),
        "terminal_residual": np.zeros((steps, robots)),
        "opening_residual": np.zeros((steps, robots)),
        "cost": np.zeros((steps, robots)),
        "cost_history": np.full((steps, robots, generations), np.nan),
        "compute_s": np.zeros((steps, robots)),
        "deadline_met": np.ones((steps, robots), dtype=bool),
        "stale_bests": np.zeros((steps, robots), dtype=np.int64),
        "input_missing": np.zeros((steps, robots), dtype=bool),
        "refined": np.zeros((steps, robots), dtype=bool),
        "refinement_late": np.zeros((steps, robots), dtype=bool),
    }


def build_record(
    scenario: Scenario,
    states: np.ndarray,
    inputs: np.ndarray,
    plans: np.ndarray,
    per_step: dict[str, np.ndarray],
    dropped_messages: int = 0,
    *,
    injected_drops: np.ndarray | None = None,
    injected_delays: np.ndarray | None = None,
    tick_late_s: np.ndarray | None = None,
    input_slack_s: np.ndarray | None = None,
    cpu_stolen: np.ndarray | None = None,
    cpu_idle: np.ndarray | None = None,
) -> RunRecord:
    """Assemble a record; per_step holds the (K, M, ...) arrays named in RunRecord."""
    evaluation = evaluate_states(scenario, states)
    steps, robots = inputs.shape[:2]
    fields = set(per_step_arrays(0, 0, 0))
    if set(per_step) != fields:
        raise KeyError(f"per_step must hold exactly {sorted(fields)}, got {sorted(per_step)}")
    return RunRecord(
        t=np.arange(steps + 1) * scenario.run.dt_s,
        states=states,
        inputs=inputs,
        plans=plans,
        reference=evaluation.reference,
        error=evaluation.error,
        error_robot=evaluation.error_robot,
        E_T=np.array(evaluation.E_T),
        dropped_messages=np.array(dropped_messages),
        injected_drops=_or_full(injected_drops, robots, np.int64),
        injected_delays=_or_full(injected_delays, robots, np.int64),
        tick_late_s=_or_full(tick_late_s, steps, np.float64),
        input_slack_s=_or_full(input_slack_s, (steps, robots), np.float64, np.nan),
        cpu_stolen=_or_full(cpu_stolen, steps, np.float64, np.nan),
        cpu_idle=_or_full(cpu_idle, steps, np.float64, np.nan),
        scenario=scenario.to_json(),
        **per_step,
    )


def _or_full(
    values: np.ndarray | None, shape: int | tuple[int, ...], dtype: type, fill: float = 0
) -> np.ndarray:
    """values as dtype, or, when there are none, `shape` filled with `fill`."""
    if values is None:
        return np.full(shape, fill, dtype=dtype)
    return np.asarray(values, dtype=dtype)


def record_summary(record: RunRecord) -> dict[str, float]:
    """Headline numbers of a run (json-friendly)."""
    return json.loads(
        json.dumps(
            {
                "E_T": float(record.E_T),
                "final_error": float(record.error[-1]),
                "max_error": float(record.error.max()),
                "repaired_fraction": float(record.repaired.mean()),
            }
        )
    )
