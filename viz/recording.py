"""Log a run to a Rerun recording stream: static scene once, then one StepTelemetry per step.

Everything sits on simulation time: the duration timeline `sim_time` (t_k in seconds) and the
sequence timeline `step` (k). Wall-clock `log_time` is switched off.
"""

from __future__ import annotations

import time

import numpy as np
import rerun as rr

from viz import style
from viz.scene import graph_edges, reference_path, step_scene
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
RUNNING_TOTALS = (DEADLINE_MISSES, INPUTS_MISSING, REFINED)
BEST_COST = "plots/solver/best_cost"
CONVERGENCE = "convergence"
CONVERGENCE_AXES = "convergence/axes"
CONVERGENCE_TICKS = "convergence/ticks"
CONVERGENCE_CURVES = "convergence/curves"
ABOUT = "about"

# The convergence chart is drawn in its own 2-D space: x in [0, CHART_WIDTH] spans generations
# 1..L, y is the best cost relative to generation 1, clipped to [0, CHART_TOP].
CHART_WIDTH = 3.6
CHART_TOP = 1.2


def robot_labels(count: int) -> list[str]:
    return [str(j) for j in range(count)]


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
    """Writes one run to one recording stream; the stream's sinks are the caller's business.

    Call log_static once, then log_step for each step in order (steps may be missing). After
    the last step the logger adds the true states at t_K, from the plant and the last inputs.
    Styles (colours, sizes, labels, draw order) are static components, logged once; each step
    logs geometry and values only. (A static component shadows a temporal one of the same
    entity, so no component is logged both ways.)
    """

    def __init__(self, stream: rr.RecordingStream, scenario: Scenario) -> None:
        self.stream = stream
        self.scenario = scenario
        self.count = scenario.robot_count
        self._colors = style.robot_colors(self.count)
        self._edges = graph_edges(scenario)
        self._leaders = np.array(scenario.leaders, dtype=np.intp)
        self._previous_xy_m: np.ndarray | None = None
        # Running totals per robot of the per-step flags counted in the solver plots.
        self._totals = {path: np.zeros(self.count) for path in RUNNING_TOTALS}
        self._rows: dict[str, _Rows] = {}
        self._sent_at = time.monotonic()
        self.send_interval_s = SEND_INTERVAL_S

    # ---------------------------------------------------------------------------------------
    def log_static(self) -> None:
        """Frames, the reference path, every entity's style, the series' names, the text panel."""
        log = self.stream.log
        colors = self._colors
        labels = robot_labels(self.count)
        names = [f"robot {j}" for j in range(self.count)]
        # Rerun's 2-D views draw y downwards (image convention, rerun issue #1387); the world
        # frame has y up, so the screen sees it through a mirror.
        for mirrored in (WORLD, CONVERGENCE, FORMATION_SCREEN):
            log(mirrored, rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
        log(
            REFERENCE_PATH,
            rr.LineStrips2D(
                [reference_path(self.scenario)],
                radii=style.PATH_RADIUS_M,
                colors=[(*style.REFERENCE_RGB, 110)],
                draw_order=1.0,
            ),
            static=True,
        )
        styles: dict[str, object] = {
            ROBOT_POSE: rr.Points2D.from_fields(
                radii=style.ROBOT_RADIUS_M, colors=colors, labels=labels, draw_order=30.0
            ),
            ROBOT_HEADING: rr.Arrows2D.from_fields(radii=0.014, colors=colors, draw_order=29.0),
            ROBOT_DESIRED: rr.Boxes2D.from_fields(
                half_sizes=[[style.DESIRED_HALF_SIZE_M] * 2] * self.count,
                colors=colors,
                radii=0.01,
                draw_order=20.0,
            ),
            ROBOT_TO_DESIRED: rr.LineStrips2D.from_fields(
                radii=0.006, colors=colors, draw_order=15.0
            ),
            ROBOT_PLAN: rr.LineStrips2D.from_fields(
                radii=style.PLAN_RADIUS_M,
                colors=[style.lighter(c) for c in colors],
                draw_order=10.0,
            ),
            ROBOT_TRAIL: rr.LineStrips2D.from_fields(
                radii=style.TRAIL_RADIUS_M, colors=colors, draw_order=8.0
            ),
            FORMATION_CENTRE: rr.Points2D.from_fields(
                radii=style.CENTRE_RADIUS_M, colors=[style.CENTRE_RGB], draw_order=25.0
            ),
            GRAPH_EDGES: rr.LineStrips2D.from_fields(
                radii=style.GRAPH_RADIUS_M, colors=[style.GRAPH_RGBA], draw_order=5.0
            ),
            LEADER_LINKS: rr.LineStrips2D.from_fields(
                radii=style.GRAPH_RADIUS_M, colors=[style.LEADER_LINK_RGBA], draw_order=5.0
            ),
            REFERENCE_POINT: rr.Points2D.from_fields(
                radii=style.REFERENCE_RADIUS_M, colors=[style.REFERENCE_RGB], draw_order=26.0
            ),
            REFERENCE_HEADING: rr.Arrows2D.from_fields(
                radii=0.012, colors=[style.REFERENCE_RGB], draw_order=26.0
            ),
            CONVERGENCE_CURVES: rr.LineStrips2D.from_fields(radii=0.012, colors=colors),
            ERROR_FORMATION: rr.SeriesLines(colors=[style.ERROR_RGB], names=["e(t)"], widths=[2.0]),
            ERROR_ROBOT: rr.SeriesLines(colors=colors, names=names),
            RESIDUAL_BEFORE: rr.SeriesLines(colors=colors, names=[f"{n} before" for n in names]),
            RESIDUAL_AFTER: rr.SeriesPoints(
                colors=colors,
                names=[f"{n} after" for n in names],
                markers=["cross"] * self.count,
                marker_sizes=[3.0] * self.count,
            ),
            GENERATIONS: rr.SeriesLines(colors=colors, names=names),
            DEADLINE_MISSES: rr.SeriesLines(colors=colors, names=names),
            INPUTS_MISSING: rr.SeriesLines(colors=colors, names=names),
            STALE_BESTS: rr.SeriesLines(colors=colors, names=names),
            REFINED: rr.SeriesLines(colors=colors, names=names),
            BEST_COST: rr.SeriesLines(colors=colors, names=names),
        }
        for path, archetype in styles.items():
            log(path, archetype, static=True)  # type: ignore[arg-type]
        self._log_chart_axes()
        log(
            ABOUT,
            rr.TextDocument(about_markdown(self.scenario), media_type="text/markdown"),
            static=True,
        )

    # ---------------------------------------------------------------------------------------
    def log_step(self, telemetry: StepTelemetry) -> None:
        """Step k at t_k: the world view, the time series and the generation-by-generation costs."""
        scene = step_scene(self.scenario, telemetry)
        k, t_s = scene.k, scene.t_s
        add = self._add
        self._log_world(k, t_s, scene.states, scene.reference)
        xy = scene.states[:, :2]
        add(ROBOT_DESIRED, rr.Boxes2D, k, t_s, centers=scene.desired_xy_m)
        add(
            ROBOT_TO_DESIRED,
            rr.LineStrips2D,
            k,
            t_s,
            strips=list(np.stack([xy, scene.desired_xy_m], axis=1)),
        )
        add(ROBOT_PLAN, rr.LineStrips2D, k, t_s, strips=list(scene.predicted[..., :2]))
        if len(self._edges):
            add(GRAPH_EDGES, rr.LineStrips2D, k, t_s, strips=list(xy[self._edges]))
        ref_xy = np.broadcast_to(scene.reference[:2], (len(self._leaders), 2))
        add(
            LEADER_LINKS,
            rr.LineStrips2D,
            k,
            t_s,
            strips=list(np.stack([xy[self._leaders], ref_xy], axis=1)),
        )
        add(ERROR_FORMATION, rr.Scalars, k, t_s, scalars=[scene.error])
        add(ERROR_ROBOT, rr.Scalars, k, t_s, scalars=scene.error_robot_q)
        add(
            RESIDUAL_BEFORE,
            rr.Scalars,
            k,
            t_s,
            scalars=np.asarray(telemetry.opening_residual, dtype=float),
        )
        add(
            RESIDUAL_AFTER,
            rr.Scalars,
            k,
            t_s,
            scalars=np.asarray(telemetry.terminal_residual, dtype=float),
        )
        add(GENERATIONS, rr.Scalars, k, t_s, scalars=np.asarray(telemetry.generations, dtype=float))
        flags = {
            DEADLINE_MISSES: ~np.asarray(telemetry.deadline_met, dtype=bool),
            INPUTS_MISSING: np.asarray(telemetry.input_missing, dtype=bool),
            REFINED: np.asarray(telemetry.refined, dtype=bool),
        }
        for path, flag in flags.items():
            self._totals[path] += flag
            add(path, rr.Scalars, k, t_s, scalars=self._totals[path].copy())
        add(STALE_BESTS, rr.Scalars, k, t_s, scalars=np.asarray(telemetry.stale_bests, dtype=float))
        history = np.asarray(telemetry.cost_history, dtype=float)
        add(BEST_COST, rr.Scalars, k, t_s, scalars=last_finite(history))
        add(CONVERGENCE_CURVES, rr.LineStrips2D, k, t_s, strips=convergence_curves(history))
        last = self.scenario.step_count - 1
        if k == last:
            after = advance_plant(self.scenario, scene.states, np.asarray(telemetry.inputs))
            self.log_final_states(last + 1, (last + 1) * self.scenario.run.dt_s, after)
        if time.monotonic() - self._sent_at >= self.send_interval_s:
            self.flush()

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

    def _log_chart_axes(self) -> None:
        generations = self.scenario.ccpso.generations
        grid = [[[0.0, y], [CHART_WIDTH, y]] for y in (0.0, 0.5, 1.0)]
        frame = [[0.0, 0.0], [0.0, CHART_TOP], [CHART_WIDTH, CHART_TOP], [CHART_WIDTH, 0.0]]
        self.stream.log(
            CONVERGENCE_AXES,
            rr.LineStrips2D([*grid, frame], radii=0.004, colors=[style.GRAPH_RGBA]),
            static=True,
        )
        # The viewer draws a label below its point: the points sit a little above the lines.
        ticks = [
            ([-0.15, 0.07], "0"),
            ([-0.15, 0.57], "0.5"),
            ([-0.15, 1.07], "1"),
            ([0.3, -0.04], "generation 1"),
            ([CHART_WIDTH, -0.04], f"{generations}"),
        ]
        self.stream.log(
            CONVERGENCE_TICKS,
            rr.Points2D(
                [p for p, _ in ticks],
                radii=0.001,
                labels=[t for _, t in ticks],
                colors=[style.GRAPH_RGBA],
                show_labels=True,
            ),
            static=True,
        )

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


def about_markdown(scenario: Scenario) -> str:
    """The legend and the run's settings, for the text panel (ASCII: the viewer's font has no
    glyph for most mathematical symbols, and it aborts on a missing one)."""
    c, mpc = scenario.ccpso, scenario.mpc
    leaders = ", ".join(str(j) for j in scenario.leaders)
    switches = ", ".join(f"{p.start_s:g} s" for p in scenario.formation[1:]) or "none"
    return "\n".join(
        [
            f"**{scenario.robot_count} robots**, {mpc.optimizer}, repair "
            f"{'on' if c.repair else 'off'}, seed {scenario.run.seed}, dt {scenario.run.dt_s:g} s, "
            f"horizon {mpc.horizon_steps} steps, {c.particles} particles x {c.generations} "
            f"generations; pattern switches at {switches}.",
            "",
            "**Dots**: robots (label = index; arrow = heading); **light line**: predicted plan; "
            "**square**: desired point X_jd; **grey**: communication graph; **gold**: leaders "
            f"{leaders} see the reference (white dot, arrow = its heading); small white dot: "
            "formation centre.",
        ]
    )
