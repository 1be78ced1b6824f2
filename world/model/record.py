"""The run record: what a run did, in one .npz file that anyone can recompute e(t) and E_T from.

Its per-step arrays are those of `world.model.steps`' tables; `docs/reference/record.md` is
generated from the same tables (`python -m scripts.docs`).
"""

from __future__ import annotations

import dataclasses
import zipfile
import zlib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from world.model.errors import error_norm, performance_index, robot_errors
from world.model.scenario import Scenario
from world.model.scenario_file import scenario_from_json
from world.model.steps import (
    LIVE_FIELDS,
    ROBOT_STEP_FIELDS,
    WORLD_STEP_FIELDS,
    ClosedLoop,
    StepTelemetry,
)

# The record's own fields (name, shape, meaning), before the tables' per-step arrays.
CORE_FIELDS: tuple[tuple[str, str, str], ...] = (
    ("t", "(K + 1,)", "time of each state, s"),
    ("states", "(K + 1, M, 3)", "true states [x_m, y_m, theta_rad]"),
    ("inputs", "(K, M, 2)", "applied inputs [v_mps, omega_radps] over [t_k, t_k + dt)"),
    ("plans", "(K, M, N, 2)", "each robot's final plan of the step (a silent robot's tail)"),
    ("reference", "(K + 1, 3)", "the reference X_r(t)"),
    ("error", "(K + 1,)", "e(t) (18), with the pattern in force at t"),
    ("error_robot", "(K + 1, M, 3)", "each robot's error e_j (2)"),
    ("E_T", "()", "the index (18): the sum of e(t_k) dt"),
    ("dropped_messages", "()", "bad or stale payloads the processes dropped"),
    ("injected_drops", "(M,)", "best messages each robot's fault injection dropped"),
    ("injected_delays", "(M,)", "best messages each robot's fault injection delayed"),
    (
        "incomplete",
        "()",
        "why the run ended before its last step (a failure or a signal); empty "
        "when it applied every step",
    ),
    ("scenario", "str", "the resolved scenario as JSON"),
)
# Fields that measure the machine a run ran on, not the run: they differ between two runs of
# the same scenario and seed, whose other fields are bit-identical.
MACHINE_FIELDS = frozenset(f.name for f in (*ROBOT_STEP_FIELDS, *WORLD_STEP_FIELDS) if f.machine)


class _RecordMethods:
    def save(self, path: str | Path) -> None:
        """Write atomically: a reader never sees half a record."""
        path = Path(path)
        tmp = path.with_name(path.name + ".partial.npz")
        np.savez_compressed(tmp, **{f.name: getattr(self, f.name) for f in fields(self)})
        tmp.replace(path)

    @classmethod
    def load(cls, path: str | Path) -> RunRecord:
        """Read a run.npz; a file that is not one raises ValueError naming what is wrong."""
        arrays = read_npz(path)
        values = {f.name: arrays[f.name] for f in fields(cls) if f.name in arrays}
        missing = sorted({"states", "inputs", "scenario"} - set(values))
        if missing:
            raise ValueError(f"not a run record: no {', '.join(missing)}")
        _check_shapes(values)
        _fill_later_fields(values)
        values["scenario"] = str(values["scenario"])
        try:
            return cls(**values)
        except TypeError:
            absent = sorted(f.name for f in fields(cls) if f.name not in values)
            raise ValueError(f"not a run record: no {', '.join(absent)}") from None

    def resolved_scenario(self) -> Scenario:
        return scenario_from_json(self.scenario)

    def telemetry(self, k: int) -> Any:
        """Step k of a finished run, as it was reported live (a StepTelemetry)."""
        return StepTelemetry(
            k=k,
            t_s=float(self.t[k]),
            states=self.states[k],
            inputs=self.inputs[k],
            plans=self.plans[k],
            **{f.name: getattr(self, f.name)[k] for f in LIVE_FIELDS},
        )


def _check_shapes(values: dict[str, np.ndarray]) -> None:
    """The arrays a record's readers index agree: (K + 1, M, 3) states, (K, M, 2) inputs and
    the scenario's M robots; ValueError naming the first that does not."""
    states, inputs = values["states"], values["inputs"]
    if states.ndim != 3 or states.shape[2] != 3:
        raise ValueError(f"not a run record: states must be (K + 1, M, 3), got {states.shape}")
    steps, robots = states.shape[0] - 1, states.shape[1]
    if inputs.shape != (steps, robots, 2):
        raise ValueError(
            f"not a run record: inputs must be ({steps}, {robots}, 2) beside states "
            f"{states.shape}, got {inputs.shape}"
        )
    try:
        scenario = scenario_from_json(str(values["scenario"]))
    except ValueError as exc:
        raise ValueError(f"not a run record: its scenario is not valid ({exc})") from None
    if scenario.robot_count != robots:
        raise ValueError(
            f"not a run record: its scenario has {scenario.robot_count} robots, its states {robots}"
        )
    for name in ("plans", *(f.name for f in ROBOT_STEP_FIELDS)):
        if name in values and values[name].shape[:2] != (steps, robots):
            raise ValueError(f"not a run record: {name} has shape {values[name].shape}")


def _fill_later_fields(values: dict[str, np.ndarray]) -> None:
    """Records written before a field existed load it at its default (the run had none)."""
    steps, robots = values["inputs"].shape[:2]
    for name in ("injected_drops", "injected_delays"):
        values.setdefault(name, np.zeros(robots, dtype=np.int64))
    values.setdefault("incomplete", np.array(""))
    for f in ROBOT_STEP_FIELDS:
        if not f.shape:
            values.setdefault(f.name, np.full((steps, robots), f.default, f.dtype))
    for f in WORLD_STEP_FIELDS:
        values.setdefault(f.name, np.full(steps, f.default, f.dtype))


RunRecord = dataclasses.make_dataclass(
    "RunRecord",
    [
        *((name, Any) for name, _, _ in CORE_FIELDS[:-1]),
        *((f.name, np.ndarray) for f in (*ROBOT_STEP_FIELDS, *WORLD_STEP_FIELDS)),
        ("scenario", str),
    ],
    bases=(_RecordMethods,),
    frozen=True,
)
RunRecord.__module__ = __name__
RunRecord.__doc__ = """Arrays of one run, K steps, M robots, horizon N, L generations: the
CORE_FIELDS, then one (K, M, ...) array per field of ROBOT_STEP_FIELDS and one (K,) array per
field of WORLD_STEP_FIELDS (docs/reference/record.md lists them all)."""


def read_npz(path: str | Path) -> dict[str, np.ndarray]:
    """Every array of an .npz archive; ValueError naming what is wrong for a file that is not
    one (missing, a folder, a bare .npy or a pickle, which np.load would also take, damaged)."""
    try:
        with open(path, "rb") as file:
            head = file.read(4)
    except OSError as exc:
        raise ValueError(exc.strerror or str(exc)) from None
    if head != b"PK\x03\x04":  # an .npz is a zip
        raise ValueError("not an .npz archive: a run record is a zip of arrays")
    try:
        with np.load(path, allow_pickle=False) as data:
            return {name: data[name] for name in data.files}
    except (zipfile.BadZipFile, EOFError, zlib.error, ValueError, OSError) as exc:
        raise ValueError(f"a damaged .npz archive ({exc})") from None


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


def record_of(
    loop: ClosedLoop,
    *,
    dropped_messages: int = 0,
    injected_drops: np.ndarray | None = None,
    injected_delays: np.ndarray | None = None,
    incomplete: str = "",
    steps: int | None = None,
) -> RunRecord:
    """The record of the loop's applied steps (all of them after a complete run), or of its
    first `steps`; incomplete: why the run ended early ("" when it did not)."""
    scenario, k = loop.scenario, loop.done if steps is None else steps
    states = loop.states[: k + 1].copy()
    evaluation = evaluate_states(scenario, states)
    robots = scenario.robot_count
    drops = np.zeros(robots, np.int64) if injected_drops is None else injected_drops
    delays = np.zeros(robots, np.int64) if injected_delays is None else injected_delays
    return RunRecord(
        t=np.arange(k + 1) * scenario.run.dt_s,
        states=states,
        inputs=loop.inputs[:k].copy(),
        plans=loop.plans[:k].copy(),
        reference=evaluation.reference,
        error=evaluation.error,
        error_robot=evaluation.error_robot,
        E_T=np.array(evaluation.E_T),
        dropped_messages=np.array(dropped_messages),
        injected_drops=np.asarray(drops, dtype=np.int64).copy(),
        injected_delays=np.asarray(delays, dtype=np.int64).copy(),
        incomplete=np.array(incomplete),
        scenario=scenario.to_json(),
        **{name: values[:k].copy() for name, values in loop.rows.items()},
        **{name: values[:k].copy() for name, values in loop.world_rows.items()},
    )


def field_reference() -> list[tuple[str, str, str]]:
    """(name, shape, meaning) of every record field, for the generated reference page."""
    per_robot = [
        (f.name, f"(K, M{''.join(', ' + str(d) for d in f.shape)})", _describe(f))
        for f in ROBOT_STEP_FIELDS
    ]
    per_step = [(f.name, "(K,)", _describe(f)) for f in WORLD_STEP_FIELDS]
    return [*CORE_FIELDS, *per_robot, *per_step]


def _describe(field: Any) -> str:
    notes = [f"dtype {np.dtype(field.dtype).name}", f"default {field.default}"]
    if field.machine:
        notes.append("measures the machine")
    return f"{field.doc} ({', '.join(notes)})"
