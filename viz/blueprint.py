"""The default layout: the 2-D world view large on the left, the error plots stacked beside it."""

from __future__ import annotations

import numpy as np
import rerun.blueprint as rrb

from viz import recording as rec
from viz.scene import world_bounds_m
from world.model.record import evaluate_states
from world.model.scenario import Scenario

CLOSE_UP_TRAIL_S = 5.0


def _mirrored_bounds(lower: np.ndarray, upper: np.ndarray) -> rrb.VisualBounds2D:
    """Bounds of a y-up box, in the screen frame of a view that looks at it through the mirror."""
    return rrb.VisualBounds2D(
        x_range=[float(lower[0]), float(upper[0])], y_range=[-float(upper[1]), -float(lower[1])]
    )


def default_blueprint(scenario: Scenario, *, play_state: str = "following") -> rrb.Blueprint:
    """World view (trails up to the cursor) | e(t), |e_j|_Q, residuals and solver, convergence.

    play_state: the time panel's start state, "following" (the live edge), "paused" or "playing".
    """
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Horizontal(*_world_views(scenario), column_shares=[1.0, 1.0]),
                rrb.TextDocumentView(origin=rec.ABOUT, name="About this run"),
                row_shares=[6.0, 1.0],
            ),
            _plots(scenario),
            column_shares=[3.0, 2.0],
        ),
        rrb.TimePanel(timeline=rec.TIMELINE_S, play_state=play_state, state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        auto_views=False,
        auto_layout=False,
    )


def _trails_since(start: rrb.TimeRangeBoundary) -> rrb.VisibleTimeRanges:
    """The trail segments from `start` up to the cursor."""
    end = rrb.TimeRangeBoundary.cursor_relative(seconds=0.0)
    return rrb.VisibleTimeRanges(timeline=rec.TIMELINE_S, start=start, end=end)


def _world_views(scenario: Scenario) -> tuple[rrb.Spatial2DView, rrb.Spatial2DView]:
    """The whole world with every trail, and a close-up that follows the formation."""
    lower, upper = world_bounds_m(scenario)
    overview = rrb.Spatial2DView(
        origin="/",
        contents=f"{rec.WORLD}/**",
        name="World (m): reference path and trails",
        visual_bounds=_mirrored_bounds(lower, upper),
        overrides={rec.ROBOT_TRAIL: _trails_since(rrb.TimeRangeBoundary.infinite())},
    )
    reach_m = max(float(np.abs(np.array(p.offsets)).max()) for p in scenario.formation) + 0.8
    recent = _trails_since(rrb.TimeRangeBoundary.cursor_relative(seconds=-CLOSE_UP_TRAIL_S))
    close_up = rrb.Spatial2DView(
        origin=rec.FORMATION_SCREEN,
        contents=f"{rec.WORLD}/**",
        name=f"Close-up on the formation (m; last {CLOSE_UP_TRAIL_S:g} s of trails)",
        visual_bounds=_mirrored_bounds(np.array([-reach_m] * 2), np.array([reach_m] * 2)),
        overrides={rec.ROBOT_TRAIL: recent},
    )
    return overview, close_up


def _plots(scenario: Scenario) -> rrb.Vertical:
    """The errors, a tab per solver plot (FIELD_PLOTS) behind the residuals, the convergence."""
    # The start is (nearly always) the worst moment: fixing the axis at the initial errors shows
    # the fall to zero as the paper's figures do; drag or zoom in the viewer to look closer.
    start = evaluate_states(scenario, np.asarray(scenario.initial)[None])
    q = np.asarray(scenario.mpc.q)
    e0 = 1.1 * max(float(start.error[0]), 1e-3)
    e0_robot = float(np.sqrt(np.sum(start.error_robot[0] ** 2 * q, axis=-1)).max())
    e0_lateral = 1.1 * max(float(np.abs(start.error_robot[0][:, 1]).max()), 0.1)
    # The whole run on the x axis, live or replayed (following the cursor would scroll it away).
    end_s = scenario.step_count * scenario.run.dt_s
    whole_run = rrb.TimeAxis(
        view_range=rrb.TimeRange(
            start=rrb.TimeRangeBoundary.absolute(seconds=0.0),
            end=rrb.TimeRangeBoundary.absolute(seconds=end_s),
        )
    )

    def series(
        origin: str, name: str, top: float | None = None, legend: rrb.PlotLegend | None = None
    ) -> rrb.TimeSeriesView:
        axis_y = rrb.ScalarAxis(range=[0.0, top]) if top is not None else None
        return rrb.TimeSeriesView(
            origin=origin, name=name, plot_legend=legend, axis_x=whole_run, axis_y=axis_y
        )

    legend = rrb.PlotLegend(corner="RightTop", visible=True)
    robot_error = "Per-robot error |e_j|_Q = sqrt(e_j^T Q e_j)"
    residuals = "Terminal |e_jy(t_k+T)|: lines before repair, x after"
    return rrb.Vertical(
        series(rec.ERROR_FORMATION, "Formation error e(t)", e0, legend),
        series(rec.ERROR_ROBOT, robot_error, 1.1 * max(e0_robot, 1e-3), legend),
        rrb.Tabs(
            series("plots/residual", residuals, e0_lateral, rrb.PlotLegend(visible=False)),
            *(series(plot.path, plot.tab) for plot in rec.FIELD_PLOTS if plot.tab is not None),
            series(rec.MIN_DISTANCE, "Smallest distance between two robots (m)", None, legend),
            active_tab=0,
        ),
        rrb.Spatial2DView(
            origin="/",
            contents=f"{rec.CONVERGENCE}/**",
            name="Nash exchange at the cursor's step: J_j(gen) / J_j(gen 1)",
            visual_bounds=_mirrored_bounds(
                np.array([-0.3, -0.3]), np.array([rec.CHART_WIDTH + 0.15, rec.CHART_TOP + 0.05])
            ),
        ),
    )
