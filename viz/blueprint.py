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
    lower, upper = world_bounds_m(scenario)
    trails = rrb.VisibleTimeRanges(
        timeline=rec.TIMELINE_S,
        start=rrb.TimeRangeBoundary.infinite(),
        end=rrb.TimeRangeBoundary.cursor_relative(seconds=0.0),
    )
    recent = rrb.VisibleTimeRanges(
        timeline=rec.TIMELINE_S,
        start=rrb.TimeRangeBoundary.cursor_relative(seconds=-CLOSE_UP_TRAIL_S),
        end=rrb.TimeRangeBoundary.cursor_relative(seconds=0.0),
    )
    overview = rrb.Spatial2DView(
        origin="/",
        contents=f"{rec.WORLD}/**",
        name="World (m): reference path and trails",
        visual_bounds=_mirrored_bounds(lower, upper),
        overrides={rec.ROBOT_TRAIL: trails},
    )
    reach_m = max(float(np.abs(np.array(p.offsets)).max()) for p in scenario.formation) + 0.8
    close_up = rrb.Spatial2DView(
        origin=rec.FORMATION_SCREEN,
        contents=f"{rec.WORLD}/**",
        name=f"Close-up on the formation (m; last {CLOSE_UP_TRAIL_S:g} s of trails)",
        visual_bounds=_mirrored_bounds(np.array([-reach_m] * 2), np.array([reach_m] * 2)),
        overrides={rec.ROBOT_TRAIL: recent},
    )
    about = rrb.TextDocumentView(origin=rec.ABOUT, name="About this run")
    # The start is (nearly always) the worst moment: fixing the axis at the initial errors shows
    # the fall to zero as the paper's figures do; drag or zoom in the viewer to look closer.
    start = evaluate_states(scenario, np.asarray(scenario.initial)[None])
    q = np.asarray(scenario.mpc.q)
    e0 = float(start.error[0])
    e0_robot = float(np.sqrt(np.sum(start.error_robot[0] ** 2 * q, axis=-1)).max())
    e0_lateral = float(np.abs(start.error_robot[0][:, 1]).max())
    legend = rrb.PlotLegend(corner="RightTop", visible=True)
    # The whole run on the x axis, live or replayed (following the cursor would scroll it away).
    whole_run = rrb.TimeAxis(
        view_range=rrb.TimeRange(
            start=rrb.TimeRangeBoundary.absolute(seconds=0.0),
            end=rrb.TimeRangeBoundary.absolute(seconds=scenario.step_count * scenario.run.dt_s),
        )
    )
    plots = rrb.Vertical(
        rrb.TimeSeriesView(
            origin=rec.ERROR_FORMATION,
            name="Formation error e(t)",
            plot_legend=legend,
            axis_x=whole_run,
            axis_y=rrb.ScalarAxis(range=[0.0, 1.1 * max(e0, 1e-3)]),
        ),
        rrb.TimeSeriesView(
            origin=rec.ERROR_ROBOT,
            name="Per-robot error |e_j|_Q = sqrt(e_j^T Q e_j)",
            plot_legend=legend,
            axis_x=whole_run,
            axis_y=rrb.ScalarAxis(range=[0.0, 1.1 * max(e0_robot, 1e-3)]),
        ),
        rrb.Tabs(
            rrb.TimeSeriesView(
                origin="plots/residual",
                name="Terminal |e_jy(t_k+T)|: lines before repair, x after",
                plot_legend=rrb.PlotLegend(visible=False),
                axis_x=whole_run,
                axis_y=rrb.ScalarAxis(range=[0.0, 1.1 * max(e0_lateral, 0.1)]),
            ),
            *(
                rrb.TimeSeriesView(origin=origin, name=name, axis_x=whole_run)
                for origin, name in (
                    (rec.GENERATIONS, "Generations completed"),
                    (rec.BEST_COST, "Best cost J_j"),
                    (rec.DEADLINE_MISSES, "Deadline misses (total)"),
                    (rec.INPUTS_MISSING, "Inputs missing (total)"),
                    (rec.STALE_BESTS, "Stale neighbour bests used (per step)"),
                    (rec.REFINED, "Refined plans applied (total)"),
                )
            ),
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
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Horizontal(overview, close_up, column_shares=[1.0, 1.0]),
                about,
                row_shares=[6.0, 1.0],
            ),
            plots,
            column_shares=[3.0, 2.0],
        ),
        rrb.TimePanel(timeline=rec.TIMELINE_S, play_state=play_state, state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        auto_views=False,
        auto_layout=False,
    )
