"""One robot-step row, declared once, and the one step function both transports call.

`ROBOT_STEP_FIELDS` is the table of what a run records about robot j at step k besides its
applied input and plan. The record's arrays, the agent's report and its wire codec, the
telemetry and the Rerun plots are all derived from it: adding a field is one line here plus
the code that computes it. `ClosedLoop.apply` is the step (reports in, the plant advanced, the
rows stored), called by the in-process loop and by the world process alike.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from world.model.errors import min_distance
from world.model.plant import advance_plant, aged_plan
from world.model.scenario import Scenario

# Who produces a field: the optimiser's answer, the agent's step around it, or the world.
SOLVER, AGENT, WORLD = "solver", "agent", "world"


@dataclass(frozen=True)
class StepField:
    """One per-robot-step field: its record array is (K, M, *shape), filled with default.

    shape: per robot, "L" standing for the run's generations; source: SOLVER, AGENT or WORLD
    (the report carries SOLVER and AGENT fields); machine: it measures the machine a run ran
    on, so two runs of one seed differ in it; live: observers receive it per step; low, high:
    the bounds a received value must keep (high as "generations": the run's generations).
    """

    name: str
    dtype: str
    default: float | int | bool
    source: str
    doc: str
    shape: tuple[str, ...] = ()
    machine: bool = False
    live: bool = True
    low: float = 0.0
    high: int | str = 1 << 40
    allow_inf: bool = False
    allow_nan: bool = False

    @property
    def numpy_dtype(self) -> np.dtype:
        return np.dtype(self.dtype)

    @property
    def reported(self) -> bool:
        """The agent's report carries it."""
        return self.source in (SOLVER, AGENT)


NAN = float("nan")

ROBOT_STEP_FIELDS: tuple[StepField, ...] = (
    StepField(
        "repaired",
        "|b1",
        False,
        SOLVER,
        "the final plan met the terminal constraint e_jy(t_k + T) = 0 after repair",
    ),
    StepField(
        "generations", "<i8", 0, SOLVER, "generations run (SQP: its iterations)", high="generations"
    ),
    StepField(
        "terminal_residual",
        "<f8",
        0.0,
        SOLVER,
        "|e_jy(t_k + T)| of the plan against the neighbours' final plans",
    ),
    StepField(
        "opening_residual",
        "<f8",
        0.0,
        SOLVER,
        "the same for the unrepaired opening plan (the shifted previous plan)",
    ),
    StepField("cost", "<f8", 0.0, SOLVER, "the plan's cost J_j (5)", live=False, allow_inf=True),
    StepField(
        "nash_gap",
        "<f8",
        NAN,
        SOLVER,
        "J_j of the plan minus J_j of a best response (100 polish iterations from the plan, "
        "repaired) against the neighbours' final plans: what robot j could still gain alone "
        "(NaN unless mpc.nash_gap)",
        allow_nan=True,
    ),
    StepField(
        "cost_history",
        "<f8",
        NAN,
        SOLVER,
        "global-best cost after each generation (NaN past the last one run)",
        shape=("L",),
    ),
    StepField(
        "compute_s",
        "<f8",
        0.0,
        AGENT,
        "wall time of the robot's optimisation (a refined plan's: from the step's start to the "
        "refinement's end)",
        machine=True,
    ),
    StepField(
        "deadline_met",
        "|b1",
        True,
        AGENT,
        "real time: the report left before the world's tick (always in lockstep)",
    ),
    StepField(
        "stale_bests",
        "<i8",
        0,
        AGENT,
        "neighbour bests used older than a round asked for (lockstep: its own number; real "
        "time: more than --max-lag behind; a refinement's rounds, which never wait, included)",
    ),
    StepField(
        "input_missing",
        "|b1",
        False,
        WORLD,
        "no report in time: the world applied the plan's tail (or a stop)",
    ),
    StepField(
        "refined",
        "|b1",
        False,
        WORLD,
        "real time: the applied plan is the agent's refinement, a final report in by the tick "
        "with more generations than its first",
    ),
    StepField(
        "refinement_late",
        "|b1",
        False,
        WORLD,
        "real time: the agent's refinement came after the tick, so its first report was applied",
        live=False,
    ),
    StepField(
        "input_change_v_mps",
        "<f8",
        0.0,
        WORLD,
        "|v_k - v_(k-1)| of the applied input (0 at step 0): chatter in the speed",
    ),
    StepField(
        "input_change_omega_radps",
        "<f8",
        0.0,
        WORLD,
        "|omega_k - omega_(k-1)| of the applied input (0 at step 0): chatter in the steering",
    ),
    StepField(
        "input_slack_s",
        "<f8",
        NAN,
        WORLD,
        "real time: how long before the deadline (the next tick) the report reached the "
        "world, the first one if it was refined (NaN in lockstep or not in time)",
        machine=True,
        live=False,
    ),
)
# The world's own per-step fields, (K,): the formation's and how each step went on the machine.
WORLD_STEP_FIELDS: tuple[StepField, ...] = (
    StepField(
        "min_distance_m",
        "<f8",
        NAN,
        WORLD,
        "the smallest distance between two robots at t_k (NaN with one robot)",
        live=False,
    ),
    StepField(
        "tick_late_s",
        "<f8",
        0.0,
        WORLD,
        "real time: how late the world published the step's states against its schedule "
        "(0 in lockstep)",
        machine=True,
        live=False,
    ),
    StepField(
        "cpu_stolen",
        "<f8",
        NAN,
        WORLD,
        "the share of the machine's CPU time (all cores, Linux /proc/stat) the hypervisor "
        "took during the step (NaN in-process or off Linux)",
        machine=True,
        live=False,
    ),
    StepField(
        "cpu_idle",
        "<f8",
        NAN,
        WORLD,
        "the share of the machine's CPU time nothing used during the step",
        machine=True,
        live=False,
    ),
)
FIELDS_BY_NAME = {f.name: f for f in ROBOT_STEP_FIELDS}
REPORTED_FIELDS = tuple(f for f in ROBOT_STEP_FIELDS if f.reported)
SOLVER_FIELDS = tuple(f for f in ROBOT_STEP_FIELDS if f.source == SOLVER)
LIVE_FIELDS = tuple(f for f in ROBOT_STEP_FIELDS if f.live)


def field_shape(field: StepField, generations: int) -> tuple[int, ...]:
    """A field's per-robot shape in a run of `generations` generations."""
    return tuple(generations if dim == "L" else int(dim) for dim in field.shape)


def step_rows(steps: int, robots: int, generations: int) -> dict[str, np.ndarray]:
    """Every field's (K, M, ...) array at its default: no step done yet."""
    return {
        f.name: np.full((steps, robots, *field_shape(f, generations)), f.default, f.dtype)
        for f in ROBOT_STEP_FIELDS
    }


def store_row(rows: dict[str, np.ndarray], k: int, j: int, values: Any) -> None:
    """Robot j's values at step k of every reported field `values` has (attributes); a history
    longer than the record's is cut, a shorter one leaves NaN."""
    for f in REPORTED_FIELDS:
        value = getattr(values, f.name)
        if f.shape:
            width = min(len(value), rows[f.name].shape[2])
            rows[f.name][k, j, :width] = value[:width]
        else:
            rows[f.name][k, j] = value


def _row_class(name: str, doc: str, head: list[tuple], fields: tuple[StepField, ...], tail=()):
    """A frozen dataclass with `head` fields, then one per table field, then `tail`; with a
    `tail` (the report's counters), AGENT fields default to the table's default."""
    columns = [
        (f.name, Any, dataclasses.field(default=f.default))
        if tail and f.source == AGENT
        else (f.name, np.ndarray if f.shape else Any)
        for f in fields
    ]
    cls = dataclasses.make_dataclass(name, [*head, *columns, *tail], frozen=True)
    cls.__module__ = __name__
    cls.__doc__ = doc
    return cls


StepReport = _row_class(
    "StepReport",
    """What robot `robot` sends the world for step k: its input (2,), its final plan (N, 2),
    and its value of every reported field of ROBOT_STEP_FIELDS; dropped_messages: bad or stale
    payloads this agent has dropped so far; injected_drops, injected_delays: best messages its
    fault injection dropped or delayed so far; final: False for a realtime agent's report at its
    safe stop when it goes on refining (a later report of the step, in by the tick, replaces
    it).""",
    [("k", int), ("robot", int), ("input", np.ndarray), ("plan", np.ndarray)],
    REPORTED_FIELDS,
    [
        ("dropped_messages", int, dataclasses.field(default=0)),
        ("injected_drops", int, dataclasses.field(default=0)),
        ("injected_delays", int, dataclasses.field(default=0)),
        ("final", bool, dataclasses.field(default=True)),
    ],
)

StepTelemetry = _row_class(
    "StepTelemetry",
    """Control step k of a run as an observer (the Rerun logger, a progress display) sees it:
    t_s: t_k; states: (M, 3) true states at t_k; inputs: (M, 2) applied over [t_k, t_k + dt);
    plans: (M, N, 2); then each live field of ROBOT_STEP_FIELDS, (M, ...).""",
    [
        ("k", int),
        ("t_s", float),
        ("states", np.ndarray),
        ("inputs", np.ndarray),
        ("plans", np.ndarray),
    ],
    LIVE_FIELDS,
)


StepResult = _row_class(
    "StepResult",
    """A batch of B robots' answer for one control step: plan (B, N, 2) the final plan, and
    (B, ...) each SOLVER field of ROBOT_STEP_FIELDS (cost_history: (B, L') per generation run
    or planned; the record keeps its first L).""",
    [("plan", np.ndarray)],
    SOLVER_FIELDS,
)


def report_from_result(result: Any, row: int, *, k: int, robot: int, **agent: Any) -> Any:
    """Row `row` of a batch's solver answer as robot `robot`'s StepReport of step k; `agent`
    gives the AGENT fields and any of the report's counters (defaults otherwise)."""
    solver = {f.name: getattr(result, f.name)[row] for f in SOLVER_FIELDS}
    defaults = {f.name: f.default for f in REPORTED_FIELDS if f.source == AGENT}
    plan = result.plan[row]
    return StepReport(k=k, robot=robot, input=plan[0], plan=plan, **solver, **{**defaults, **agent})


class ClosedLoop:
    """A run so far: true states, applied inputs and plans, and the rows of ROBOT_STEP_FIELDS.

    states: (K + 1, M, 3); inputs: (K, M, 2); plans: (K, M, N, 2); rows: name -> (K, M, ...).
    `apply` is the step. A robot without a report follows the tail of its last plan, then
    stands still (v = omega = 0).
    """

    def __init__(self, scenario: Scenario) -> None:
        steps, robots = scenario.step_count, scenario.robot_count
        horizon = scenario.mpc.horizon_steps
        self.scenario = scenario
        self.states = np.empty((steps + 1, robots, 3))
        self.states[0] = scenario.initial
        self.inputs = np.empty((steps, robots, 2))
        self.plans = np.empty((steps, robots, horizon, 2))
        self.rows = step_rows(steps, robots, scenario.ccpso.generations)
        self.world_rows = {f.name: np.full(steps, f.default, f.dtype) for f in WORLD_STEP_FIELDS}
        self.done = 0  # steps applied
        # Each robot's last plan (N, 2) and the step it was made for: its tail when silent.
        self.last_plan = np.zeros((robots, horizon, 2))
        self.last_step = np.full(robots, -1, dtype=np.int64)

    def apply(self, k: int, reports: Mapping[int, Any]) -> None:
        """Step k: robot j's report (a StepReport) or, without one, its plan's tail; then the
        plant advances by dt."""
        rows = self.rows
        for j in range(self.scenario.robot_count):
            report = reports.get(j)
            if report is None:
                last = int(self.last_step[j])
                age = k - last if last >= 0 else len(self.last_plan[j])
                self.plans[k, j] = aged_plan(self.last_plan[j], age)
                self.inputs[k, j] = self.plans[k, j, 0]
                rows["input_missing"][k, j] = True
                rows["deadline_met"][k, j] = False
                continue
            self.inputs[k, j] = report.input
            self.plans[k, j] = report.plan
            store_row(rows, k, j, report)
            self.last_plan[j] = report.plan
            self.last_step[j] = k
        previous = self.inputs[k - 1] if k > 0 else self.inputs[k]
        change = np.abs(self.inputs[k] - previous)
        rows["input_change_v_mps"][k] = change[:, 0]
        rows["input_change_omega_radps"][k] = change[:, 1]
        self.world_rows["min_distance_m"][k] = min_distance(self.states[k])
        self.states[k + 1] = advance_plant(self.scenario, self.states[k], self.inputs[k])
        self.done = k + 1

    def telemetry(self, k: int) -> Any:
        """Step k's StepTelemetry (views of the loop's arrays)."""
        return StepTelemetry(
            k=k,
            t_s=k * self.scenario.run.dt_s,
            states=self.states[k],
            inputs=self.inputs[k],
            plans=self.plans[k],
            **{f.name: self.rows[f.name][k] for f in LIVE_FIELDS},
        )
