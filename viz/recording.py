"""Log a run to a Rerun recording stream: static scene once, then one StepTelemetry per step.

Everything sits on simulation time: the duration timeline `sim_time` (t_k in seconds) and the
sequence timeline `step` (k). Wall-clock `log_time` is switched off.
"""

from __future__ import annotations

import numpy as np
import rerun as rr

from viz import style
from viz.scene import graph_edges, reference_path, step_scene
from world.plant import advance_plant
from world.record import RunRecord
from world.scenario import Scenario
from world.telemetry import StepTelemetry, telemetry_from_record

APPLICATION_ID = "ccmpc"
TIMELINE_S = "sim_time"
TIMELINE_STEP = "step"
FILE_FLUSH_TICK_S = 1.0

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
    """

    def __init__(self, stream: rr.RecordingStream, scenario: Scenario) -> None:
        self.stream = stream
        self.scenario = scenario
        self.count = scenario.robot_count
        self._colors = style.robot_colors(self.count)
        self._plan_colors = [style.lighter(c) for c in self._colors]
        self._edges = graph_edges(scenario)
        self._leaders = np.array(scenario.leaders, dtype=np.intp)
        self._previous_xy_m: np.ndarray | None = None
        self._deadline_misses = np.zeros(self.count)
        self._inputs_missing = np.zeros(self.count)

    # ---------------------------------------------------------------------------------------
    def log_static(self) -> None:
        """The reference path, the series' names and colours, and the text panel: once."""
        log = self.stream.log
        names = [f"robot {j}" for j in range(self.count)]
        # Rerun's 2-D views draw y downwards (image convention, rerun issue #1387); the world
        # frame has y up, so the screen sees it through a mirror.
        log(WORLD, rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
        log(CONVERGENCE, rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
        log(FORMATION_SCREEN, rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
        self._log_chart_axes()
        log(
            REFERENCE_PATH,
            rr.LineStrips2D(
                [reference_path(self.scenario)],
                radii=style.PATH_RADIUS_M,
                colors=[(*style.REFERENCE_RGB, 110)],
                labels=["reference path"],
                show_labels=False,
                draw_order=1.0,
            ),
            static=True,
        )
        log(
            ERROR_FORMATION,
            rr.SeriesLines(colors=[style.ERROR_RGB], names=["e(t)"], widths=[2.0]),
            static=True,
        )
        log(ERROR_ROBOT, rr.SeriesLines(colors=self._colors, names=names), static=True)
        log(
            RESIDUAL_BEFORE,
            rr.SeriesLines(colors=self._colors, names=[f"{n} before" for n in names]),
            static=True,
        )
        log(
            RESIDUAL_AFTER,
            rr.SeriesPoints(
                colors=self._colors,
                names=[f"{n} after" for n in names],
                markers=["cross"] * self.count,
                marker_sizes=[3.0] * self.count,
            ),
            static=True,
        )
        log(GENERATIONS, rr.SeriesLines(colors=self._colors, names=names), static=True)
        log(DEADLINE_MISSES, rr.SeriesLines(colors=self._colors, names=names), static=True)
        log(INPUTS_MISSING, rr.SeriesLines(colors=self._colors, names=names), static=True)
        log(BEST_COST, rr.SeriesLines(colors=self._colors, names=names), static=True)
        log(
            ABOUT,
            rr.TextDocument(about_markdown(self.scenario), media_type="text/markdown"),
            static=True,
        )

    # ---------------------------------------------------------------------------------------
    def log_step(self, telemetry: StepTelemetry) -> None:
        """Step k at t_k: the world view, the time series and the generation-by-generation costs."""
        scene = step_scene(self.scenario, telemetry)
        self._set_time(scene.k, scene.t_s)
        self._log_world(scene.states, scene.reference)
        log = self.stream.log
        colors = self._colors
        labels = robot_labels(self.count)
        xy = scene.states[:, :2]
        log(
            ROBOT_DESIRED,
            rr.Boxes2D(
                centers=scene.desired_xy_m,
                half_sizes=[[style.DESIRED_HALF_SIZE_M] * 2] * self.count,
                colors=colors,
                radii=0.01,
                draw_order=20.0,
            ),
        )
        log(
            ROBOT_TO_DESIRED,
            rr.LineStrips2D(
                np.stack([xy, scene.desired_xy_m], axis=1),
                radii=0.006,
                colors=colors,
                draw_order=15.0,
            ),
        )
        log(
            ROBOT_PLAN,
            rr.LineStrips2D(
                scene.predicted[..., :2],
                radii=style.PLAN_RADIUS_M,
                colors=self._plan_colors,
                labels=labels,
                show_labels=False,
                draw_order=10.0,
            ),
        )
        log(
            GRAPH_EDGES,
            rr.LineStrips2D(
                xy[self._edges],
                radii=style.GRAPH_RADIUS_M,
                colors=[style.GRAPH_RGBA],
                draw_order=5.0,
            ),
        )
        ref_xy = scene.reference[:2]
        log(
            LEADER_LINKS,
            rr.LineStrips2D(
                [[xy[j], ref_xy] for j in self._leaders],
                radii=style.GRAPH_RADIUS_M,
                colors=[style.LEADER_LINK_RGBA],
                draw_order=5.0,
            ),
        )
        log(ERROR_FORMATION, rr.Scalars([scene.error]))
        log(ERROR_ROBOT, rr.Scalars(scene.error_robot_q))
        log(RESIDUAL_BEFORE, rr.Scalars(np.asarray(telemetry.opening_residual, dtype=float)))
        log(RESIDUAL_AFTER, rr.Scalars(np.asarray(telemetry.terminal_residual, dtype=float)))
        log(GENERATIONS, rr.Scalars(np.asarray(telemetry.generations, dtype=float)))
        self._deadline_misses += ~np.asarray(telemetry.deadline_met, dtype=bool)
        self._inputs_missing += np.asarray(telemetry.input_missing, dtype=bool)
        log(DEADLINE_MISSES, rr.Scalars(self._deadline_misses))
        log(INPUTS_MISSING, rr.Scalars(self._inputs_missing))
        history = np.asarray(telemetry.cost_history, dtype=float)
        log(BEST_COST, rr.Scalars(last_finite(history)))
        log(
            CONVERGENCE_CURVES,
            rr.LineStrips2D(
                convergence_curves(history),
                radii=0.012,
                colors=colors,
                labels=labels,
                show_labels=False,
            ),
        )
        last = self.scenario.step_count - 1
        if scene.k == last:
            after = advance_plant(self.scenario, scene.states, np.asarray(telemetry.inputs))
            self.log_final_states(last + 1, (last + 1) * self.scenario.run.dt_s, after)

    def _log_chart_axes(self) -> None:
        generations = self.scenario.ccpso.generations
        grid = [[[0.0, y], [CHART_WIDTH, y]] for y in (0.0, 0.5, 1.0)]
        frame = [[0.0, 0.0], [0.0, CHART_TOP], [CHART_WIDTH, CHART_TOP], [CHART_WIDTH, 0.0]]
        self.stream.log(
            CONVERGENCE_AXES,
            rr.LineStrips2D([*grid, frame], radii=0.004, colors=[style.GRAPH_RGBA]),
            static=True,
        )
        ticks = [
            ([-0.15, 0.0], "0"),
            ([-0.15, 0.5], "0.5"),
            ([-0.15, 1.0], "1"),
            ([0.3, -0.12], "generation 1"),
            ([CHART_WIDTH, -0.12], f"{generations}"),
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
        self._set_time(k, t_s)
        reference = self.scenario.reference.sample(np.array([t_s]))[0]
        self._log_world(np.asarray(states, dtype=float), reference)

    # ---------------------------------------------------------------------------------------
    def _set_time(self, k: int, t_s: float) -> None:
        self.stream.set_time(TIMELINE_STEP, sequence=k)
        self.stream.set_time(TIMELINE_S, duration=t_s)

    def _log_world(self, states: np.ndarray, reference: np.ndarray) -> None:
        log = self.stream.log
        xy = states[:, :2]
        heading = np.stack([np.cos(states[:, 2]), np.sin(states[:, 2])], axis=-1)
        log(
            ROBOT_POSE,
            rr.Points2D(
                xy,
                radii=style.ROBOT_RADIUS_M,
                colors=self._colors,
                labels=robot_labels(self.count),
                draw_order=30.0,
            ),
        )
        log(
            ROBOT_HEADING,
            rr.Arrows2D(
                origins=xy,
                vectors=style.HEADING_LENGTH_M * heading,
                radii=0.014,
                colors=self._colors,
                draw_order=29.0,
            ),
        )
        if self._previous_xy_m is not None:
            # One segment per robot per step; the view shows all of them up to the cursor.
            log(
                ROBOT_TRAIL,
                rr.LineStrips2D(
                    np.stack([self._previous_xy_m, xy], axis=1),
                    radii=style.TRAIL_RADIUS_M,
                    colors=self._colors,
                    draw_order=8.0,
                ),
            )
        self._previous_xy_m = xy.copy()
        centre = xy.mean(axis=0)
        log(FORMATION_FRAME, rr.Transform3D(translation=[*centre, 0.0]))
        log(
            FORMATION_CENTRE,
            rr.Points2D(
                [centre],
                radii=style.CENTRE_RADIUS_M,
                colors=[style.CENTRE_RGB],
                draw_order=25.0,
            ),
        )
        ref_heading = np.array([np.cos(reference[2]), np.sin(reference[2])])
        log(
            REFERENCE_POINT,
            rr.Points2D(
                [reference[:2]],
                radii=style.REFERENCE_RADIUS_M,
                colors=[style.REFERENCE_RGB],
                labels=["X_r"],
                show_labels=False,
                draw_order=26.0,
            ),
        )
        log(
            REFERENCE_HEADING,
            rr.Arrows2D(
                origins=[reference[:2]],
                vectors=[style.HEADING_LENGTH_M * ref_heading],
                radii=0.012,
                colors=[style.REFERENCE_RGB],
                draw_order=26.0,
            ),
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


def log_record(stream: rr.RecordingStream, record: RunRecord) -> None:
    """Replay a finished run: the same calls, in the same order, as when it was logged live."""
    scenario = record.resolved_scenario()
    logger = RunLogger(stream, scenario)
    logger.log_static()
    for k in range(len(record.inputs)):
        logger.log_step(telemetry_from_record(record, k))
