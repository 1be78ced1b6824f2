"""Log a run's steps to a Rerun recording stream: one StepTelemetry per step, after the static
scene (viz/static_scene.py).

Everything sits on simulation time: the duration timeline `sim_time` (t_k in seconds) and the
sequence timeline `step` (k). Wall-clock `log_time` is switched off. FIELD_PLOTS says how each
live field of world/model/steps.py's ROBOT_STEP_FIELDS is plotted.
"""

from __future__ import annotations

import enum
import time
from dataclasses import dataclass

import numpy as np
import rerun as rr

from viz import style
from viz.scene import StepScene, graph_edges, step_scene
from world.model.errors import min_distance
from world.model.plant import advance_plant
from world.model.scenario import Scenario
from world.model.steps import StepTelemetry

APPLICATION_ID = "ccmpc"
TIMELINE_S = "sim_time"
TIMELINE_STEP = "step"
FILE_FLUSH_TICK_S = 1.0
# Rows are buffered and sent as columns (one send_columns call per entity) at most this long
# after they are logged: a viewer sees a step within it; a file, whose batcher flushes once a
# second anyway, is sent once a second; a fast replay sends few calls.
SEND_INTERVAL_S = 0.25
FILE_SEND_INTERVAL_S = 1.0

# Entity paths: the world view lives under WORLD, time series under PLOTS.
WORLD = "world"
REFERENCE_PATH = "world/reference/path"
REFERENCE_POINT = "world/reference/point"
REFERENCE_HEADING = "world/reference/heading"
GRAPH_EDGES = "world/graph/edges"
LEADER_LINKS = "world/graph/leader_links"
FORMATION_CENTRE = "world/formation/centre"
# world_from_formation: a frame that moves with the formation centre, for the close-up view;
# its child mirrors y again, because a view looking from inside the world needs y up too.
FORMATION_FRAME = "world/formation/frame"
FORMATION_SCREEN = "world/formation/frame/screen"
ROBOT_POSE = "world/robots/pose"
ROBOT_HEADING = "world/robots/heading"
ROBOT_DESIRED = "world/robots/desired"
ROBOT_TO_DESIRED = "world/robots/to_desired"
ROBOT_PLAN = "world/robots/plan"
ROBOT_TRAIL = "world/robots/trail"
PLOTS = "plots"
ERROR_FORMATION = "plots/error/formation"
ERROR_ROBOT = "plots/error/robot"
RESIDUAL_BEFORE = "plots/residual/before_repair"
RESIDUAL_AFTER = "plots/residual/after_repair"
GENERATIONS = "plots/solver/generations"
DEADLINE_MISSES = "plots/solver/deadline_misses"
INPUTS_MISSING = "plots/solver/inputs_missing"
STALE_BESTS = "plots/solver/stale_bests"
REFINED = "plots/solver/refined"
UNREPAIRED = "plots/solver/unrepaired"
COMPUTE_S = "plots/solver/compute_s"
BEST_COST = "plots/solver/best_cost"
NASH_GAP = "plots/solver/nash_gap"
INPUT_CHANGE_V = "plots/inputs/change_v"
INPUT_CHANGE_OMEGA = "plots/inputs/change_omega"
MIN_DISTANCE = "plots/formation/min_distance"
CONVERGENCE = "convergence"
CONVERGENCE_AXES = "convergence/axes"
CONVERGENCE_TICKS = "convergence/ticks"
CONVERGENCE_CURVES = "convergence/curves"
ABOUT = "about"

# The convergence chart is drawn in its own 2-D space: x in [0, CHART_WIDTH] spans generations
# 1..L, y is the best cost relative to generation 1, clipped to [0, CHART_TOP].
CHART_WIDTH = 3.6
CHART_TOP = 1.2


class PlotKind(enum.Enum):
    """How a field's (M, ...) value at step k becomes its (M,) series values."""

    VALUE = "the value"
    TOTAL_TRUE = "steps 0..k at which it was True"
    TOTAL_FALSE = "steps 0..k at which it was False"
    LAST_FINITE = "the last finite entry of a history (NaN if none)"


@dataclass(frozen=True)
class FieldPlot:
    """A live field of ROBOT_STEP_FIELDS drawn as one series per robot at entity `path`.

    tab: its tab's title among the solver plots, or None where a view of a parent entity shows
    it; points: markers instead of lines; legend: appended to "robot j" in the series' names.
    """

    field: str
    path: str
    kind: PlotKind
    tab: str | None = None
    points: bool = False
    legend: str = ""


# Every live field is plotted here or named in DRAWN_ELSEWHERE; tests/test_viz.py checks it.
# fmt: off
FIELD_PLOTS: tuple[FieldPlot, ...] = (
    FieldPlot("opening_residual", RESIDUAL_BEFORE, PlotKind.VALUE, legend=" before"),
    FieldPlot("terminal_residual", RESIDUAL_AFTER, PlotKind.VALUE, points=True, legend=" after"),
    FieldPlot("generations", GENERATIONS, PlotKind.VALUE, "Generations completed"),
    FieldPlot("cost_history", BEST_COST, PlotKind.LAST_FINITE, "Best cost J_j"),
    FieldPlot("deadline_met", DEADLINE_MISSES, PlotKind.TOTAL_FALSE, "Deadline misses (total)"),
    FieldPlot("input_missing", INPUTS_MISSING, PlotKind.TOTAL_TRUE, "Inputs missing (total)"),
    FieldPlot("stale_bests", STALE_BESTS, PlotKind.VALUE, "Stale neighbour bests used (per step)"),
    FieldPlot("refined", REFINED, PlotKind.TOTAL_TRUE, "Refined plans applied (total)"),
    FieldPlot("repaired", UNREPAIRED, PlotKind.TOTAL_FALSE, "Plans not repaired (total)"),
    FieldPlot("compute_s", COMPUTE_S, PlotKind.VALUE, "Optimisation wall time (s)"),
    FieldPlot("input_change_v_mps", INPUT_CHANGE_V, PlotKind.VALUE, "Input change |dv| (m/s)"),
    FieldPlot("input_change_omega_radps", INPUT_CHANGE_OMEGA, PlotKind.VALUE, "Input change |dw| (rad/s)"),  # noqa: E501
    FieldPlot("nash_gap", NASH_GAP, PlotKind.VALUE, "Nash gap (mpc.nash_gap)"),
)
# fmt: on
# Live fields drawn by code of their own (besides or instead of a series): field -> entity.
DRAWN_ELSEWHERE: dict[str, str] = {"cost_history": CONVERGENCE_CURVES}


def new_stream(recording_id: str, *, file: bool = False) -> rr.RecordingStream:
    """A recording stream on simulation time only; several streams may share one recording id.

    file: batch for a file (a flush a second: fewer, larger chunks, which the viewer loads
    faster; a SIGKILL loses at most the last second).
    """
    batcher = rr.ChunkBatcherConfig(flush_tick=FILE_FLUSH_TICK_S) if file else None
    stream = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id, batcher_config=batcher)
    stream.set_log_time_enabled(False)
    stream.set_log_tick_enabled(False)
    return stream


class RunLogger:
    """Writes one run's steps to one recording stream; the stream's sinks are the caller's business.

    Log the static scene first (viz.static_scene.log_static), then call log_step for each step
    in order (steps may be missing). After the last step the logger adds the true states at t_K,
    from the plant and the last inputs. Each step logs geometry and values only: their styles are
    static components. (A static component shadows a temporal one of the same entity, so no
    component is logged both ways.)
    """

    def __init__(self, stream: rr.RecordingStream, scenario: Scenario) -> None:
        self.stream = stream
        self.scenario = scenario
        self.count = scenario.robot_count
        self._edges = graph_edges(scenario)
        self._leaders = np.array(scenario.leaders, dtype=np.intp)
        self._previous_xy_m: np.ndarray | None = None
        # Running totals per robot of the fields plotted as counts of steps.
        self._totals = {
            p.path: np.zeros(self.count)
            for p in FIELD_PLOTS
            if p.kind in (PlotKind.TOTAL_TRUE, PlotKind.TOTAL_FALSE)
        }
        self._rows: dict[str, _Rows] = {}
        self._sent_at = time.monotonic()
        self.send_interval_s = SEND_INTERVAL_S

    # ---------------------------------------------------------------------------------------
    def log_step(self, telemetry: StepTelemetry) -> None:
        """Step k at t_k: the world view, the time series and the generation-by-generation costs."""
        scene = step_scene(self.scenario, telemetry)
        k, t_s = scene.k, scene.t_s
        self._log_world(k, t_s, scene.states, scene.reference)
        self._log_targets(scene)
        self._add(ERROR_FORMATION, rr.Scalars, k, t_s, scalars=[scene.error])
        self._add(ERROR_ROBOT, rr.Scalars, k, t_s, scalars=scene.error_robot_q)
        self._add(MIN_DISTANCE, rr.Scalars, k, t_s, scalars=[min_distance(scene.states)])
        for plot in FIELD_PLOTS:
            values = self._series(plot, np.asarray(getattr(telemetry, plot.field)))
            self._add(plot.path, rr.Scalars, k, t_s, scalars=values)
        curves = convergence_curves(np.asarray(telemetry.cost_history, dtype=float))
        self._add(CONVERGENCE_CURVES, rr.LineStrips2D, k, t_s, strips=curves)
        last = self.scenario.step_count - 1
        if k == last:
            after = advance_plant(self.scenario, scene.states, np.asarray(telemetry.inputs))
            self.log_final_states(last + 1, (last + 1) * self.scenario.run.dt_s, after)
        if time.monotonic() - self._sent_at >= self.send_interval_s:
            self.flush()

    def _series(self, plot: FieldPlot, value: np.ndarray) -> np.ndarray:
        """(M,) the values of `plot`'s series at this step, from the field's (M, ...) value."""
        if plot.kind is PlotKind.LAST_FINITE:
            return last_finite(value.astype(float))
        if plot.kind is PlotKind.VALUE:
            return value.astype(float)
        total = self._totals[plot.path]
        total += value.astype(bool) == (plot.kind is PlotKind.TOTAL_TRUE)
        return total.copy()

    def _log_targets(self, scene: StepScene) -> None:
        """Desired points, the links to them, the plans, the graph and the leaders' links."""
        k, t_s, add = scene.k, scene.t_s, self._add
        xy, desired = scene.states[:, :2], scene.desired_xy_m
        add(ROBOT_DESIRED, rr.Boxes2D, k, t_s, centers=desired)
        add(ROBOT_TO_DESIRED, rr.LineStrips2D, k, t_s, strips=list(np.stack([xy, desired], 1)))
        add(ROBOT_PLAN, rr.LineStrips2D, k, t_s, strips=list(scene.predicted[..., :2]))
        if len(self._edges):
            add(GRAPH_EDGES, rr.LineStrips2D, k, t_s, strips=list(xy[self._edges]))
        ref_xy = np.broadcast_to(scene.reference[:2], (len(self._leaders), 2))
        links = list(np.stack([xy[self._leaders], ref_xy], axis=1))
        add(LEADER_LINKS, rr.LineStrips2D, k, t_s, strips=links)

    def flush(self) -> None:
        """Send the buffered rows: one send_columns call per entity."""
        for rows in self._rows.values():
            rows.send(self.stream)
        self._rows.clear()
        self._sent_at = time.monotonic()

    def _add(self, path: str, archetype: type, k: int, t_s: float, **fields: object) -> None:
        rows = self._rows.get(path)
        if rows is None:
            rows = self._rows[path] = _Rows(path, archetype)
        rows.add(k, t_s, fields)

    def log_final_states(self, k: int, t_s: float, states: np.ndarray) -> None:
        """The true states at t_K, after the last control step: pose, heading and trail only."""
        reference = self.scenario.reference.sample(np.array([t_s]))[0]
        self._log_world(k, t_s, np.asarray(states, dtype=float), reference)
        self.flush()

    # ---------------------------------------------------------------------------------------
    def _log_world(self, k: int, t_s: float, states: np.ndarray, reference: np.ndarray) -> None:
        add = self._add
        xy = states[:, :2]
        heading = np.stack([np.cos(states[:, 2]), np.sin(states[:, 2])], axis=-1)
        add(ROBOT_POSE, rr.Points2D, k, t_s, positions=xy)
        add(
            ROBOT_HEADING, rr.Arrows2D, k, t_s, origins=xy, vectors=style.HEADING_LENGTH_M * heading
        )
        if self._previous_xy_m is not None:
            # One segment per robot per step; the views show them over a time range.
            add(
                ROBOT_TRAIL,
                rr.LineStrips2D,
                k,
                t_s,
                strips=list(np.stack([self._previous_xy_m, xy], axis=1)),
            )
        self._previous_xy_m = xy.copy()
        centre = xy.mean(axis=0)
        add(FORMATION_FRAME, rr.Transform3D, k, t_s, translation=[[*centre, 0.0]])
        add(FORMATION_CENTRE, rr.Points2D, k, t_s, positions=[centre])
        ref_heading = style.HEADING_LENGTH_M * np.array(
            [np.cos(reference[2]), np.sin(reference[2])]
        )
        add(REFERENCE_POINT, rr.Points2D, k, t_s, positions=[reference[:2]])
        add(REFERENCE_HEADING, rr.Arrows2D, k, t_s, origins=[reference[:2]], vectors=[ref_heading])


class _Rows:
    """Rows of one entity not sent yet; every field of a row is a batch of the same length."""

    def __init__(self, path: str, archetype: type) -> None:
        self.path = path
        self.archetype = archetype
        self.steps: list[int] = []
        self.times_s: list[float] = []
        self.lengths: list[int] = []
        self.fields: dict[str, list[object]] = {}

    def add(self, k: int, t_s: float, fields: dict[str, object]) -> None:
        self.steps.append(k)
        self.times_s.append(t_s)
        for name, batch in fields.items():
            self.fields.setdefault(name, []).append(batch)
        self.lengths.append(len(next(iter(fields.values()))))  # type: ignore[arg-type]

    def send(self, stream: rr.RecordingStream) -> None:
        columns: dict[str, object] = {}
        for name, batches in self.fields.items():
            if name == "strips":  # ragged: a list of (P, 2) polylines per row
                columns[name] = [strip for batch in batches for strip in batch]  # type: ignore[attr-defined]
            else:
                columns[name] = np.concatenate([np.asarray(b, dtype=float) for b in batches])
        stream.send_columns(
            self.path,
            indexes=[
                rr.TimeColumn(TIMELINE_STEP, sequence=self.steps),
                rr.TimeColumn(TIMELINE_S, duration=self.times_s),
            ],
            columns=self.archetype.columns(**columns).partition(self.lengths),  # type: ignore[attr-defined]
        )


def last_finite(history: np.ndarray) -> np.ndarray:
    """(M, L) cost per generation, NaN past the last run -> (M,) the last cost (NaN if none)."""
    finite = np.isfinite(history)
    last = np.where(finite.any(axis=1), finite.shape[1] - 1 - np.argmax(finite[:, ::-1], axis=1), 0)
    out = history[np.arange(len(history)), last]
    return np.where(finite.any(axis=1), out, np.nan)


def convergence_curves(history: np.ndarray) -> list[np.ndarray]:
    """Chart polylines, one per robot: (l, J(l) / J(1)) over the generations run, clipped.

    history: (M, L) best cost after each generation, NaN past the last one run.
    """
    width = history.shape[1]
    x = CHART_WIDTH * np.arange(width) / max(1, width - 1)
    curves = []
    for costs in history:
        run = np.isfinite(costs)
        first = costs[run][0] if run.any() else 1.0
        ratio = costs[run] / first if first > 0 else np.zeros(run.sum())
        curves.append(np.stack([x[run], np.clip(ratio, 0.0, CHART_TOP)], axis=-1))
    return curves
