"""The static part of a recording, logged once before the steps: frames, the reference path,
every entity's style (colours, sizes, labels, draw order), the series' names, the convergence
chart's axes and the text panel."""

from __future__ import annotations

import rerun as rr

from viz import recording as rec
from viz import style
from viz.scene import reference_path
from world.model.scenario import Scenario


def log_static(stream: rr.RecordingStream, scenario: Scenario) -> None:
    """Everything of the run that does not change with time, as static components."""
    # Rerun's 2-D views draw y downwards (image convention, rerun issue #1387); the world
    # frame has y up, so the screen sees it through a mirror.
    for mirrored in (rec.WORLD, rec.CONVERGENCE, rec.FORMATION_SCREEN):
        stream.log(mirrored, rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
    path = rr.LineStrips2D(
        [reference_path(scenario)],
        radii=style.PATH_RADIUS_M,
        colors=[(*style.REFERENCE_RGB, 110)],
        draw_order=1.0,
    )
    stream.log(rec.REFERENCE_PATH, path, static=True)
    styles = {**world_styles(scenario.robot_count), **series_styles(scenario.robot_count)}
    for entity, archetype in styles.items():
        stream.log(entity, archetype, static=True)  # type: ignore[arg-type]
    _log_chart_axes(stream, scenario.ccpso.generations)
    about = rr.TextDocument(about_markdown(scenario), media_type="text/markdown")
    stream.log(rec.ABOUT, about, static=True)


def world_styles(count: int) -> dict[str, object]:
    """The world view's and the convergence chart's styles, for `count` robots."""
    colors = style.robot_colors(count)
    fields = rr.LineStrips2D.from_fields
    return {
        rec.ROBOT_POSE: rr.Points2D.from_fields(
            radii=style.ROBOT_RADIUS_M,
            colors=colors,
            labels=[str(j) for j in range(count)],
            draw_order=30.0,
        ),
        rec.ROBOT_HEADING: rr.Arrows2D.from_fields(radii=0.014, colors=colors, draw_order=29.0),
        rec.ROBOT_DESIRED: rr.Boxes2D.from_fields(
            half_sizes=[[style.DESIRED_HALF_SIZE_M] * 2] * count,
            colors=colors,
            radii=0.01,
            draw_order=20.0,
        ),
        rec.ROBOT_TO_DESIRED: fields(radii=0.006, colors=colors, draw_order=15.0),
        rec.ROBOT_PLAN: fields(
            radii=style.PLAN_RADIUS_M, colors=[style.lighter(c) for c in colors], draw_order=10.0
        ),
        rec.ROBOT_TRAIL: fields(radii=style.TRAIL_RADIUS_M, colors=colors, draw_order=8.0),
        rec.FORMATION_CENTRE: rr.Points2D.from_fields(
            radii=style.CENTRE_RADIUS_M, colors=[style.CENTRE_RGB], draw_order=25.0
        ),
        rec.GRAPH_EDGES: fields(
            radii=style.GRAPH_RADIUS_M, colors=[style.GRAPH_RGBA], draw_order=5.0
        ),
        rec.LEADER_LINKS: fields(
            radii=style.GRAPH_RADIUS_M, colors=[style.LEADER_LINK_RGBA], draw_order=5.0
        ),
        rec.REFERENCE_POINT: rr.Points2D.from_fields(
            radii=style.REFERENCE_RADIUS_M, colors=[style.REFERENCE_RGB], draw_order=26.0
        ),
        rec.REFERENCE_HEADING: rr.Arrows2D.from_fields(
            radii=0.012, colors=[style.REFERENCE_RGB], draw_order=26.0
        ),
        rec.CONVERGENCE_CURVES: fields(radii=0.012, colors=colors),
    }


def series_styles(count: int) -> dict[str, object]:
    """The time series' colours and names: the errors, then one series per robot of each
    FieldPlot."""
    colors = style.robot_colors(count)
    names = [f"robot {j}" for j in range(count)]
    styles: dict[str, object] = {
        rec.ERROR_FORMATION: rr.SeriesLines(colors=[style.ERROR_RGB], names=["e(t)"], widths=[2.0]),
        rec.ERROR_ROBOT: rr.SeriesLines(colors=colors, names=names),
        rec.MIN_DISTANCE: rr.SeriesLines(
            colors=[style.ERROR_RGB], names=["min distance between robots (m)"]
        ),
    }
    for plot in rec.FIELD_PLOTS:
        legend = [f"{name}{plot.legend}" for name in names]
        styles[plot.path] = (
            rr.SeriesPoints(
                colors=colors, names=legend, markers=["cross"] * count, marker_sizes=[3.0] * count
            )
            if plot.points
            else rr.SeriesLines(colors=colors, names=legend)
        )
    return styles


def _log_chart_axes(stream: rr.RecordingStream, generations: int) -> None:
    width, top = rec.CHART_WIDTH, rec.CHART_TOP
    grid = [[[0.0, y], [width, y]] for y in (0.0, 0.5, 1.0)]
    frame = [[0.0, 0.0], [0.0, top], [width, top], [width, 0.0]]
    stream.log(
        rec.CONVERGENCE_AXES,
        rr.LineStrips2D([*grid, frame], radii=0.004, colors=[style.GRAPH_RGBA]),
        static=True,
    )
    # The viewer draws a label below its point: the points sit a little above the lines.
    ticks = [
        ([-0.15, 0.07], "0"),
        ([-0.15, 0.57], "0.5"),
        ([-0.15, 1.07], "1"),
        ([0.3, -0.04], "generation 1"),
        ([width, -0.04], f"{generations}"),
    ]
    labels = rr.Points2D(
        [p for p, _ in ticks],
        radii=0.001,
        labels=[t for _, t in ticks],
        colors=[style.GRAPH_RGBA],
        show_labels=True,
    )
    stream.log(rec.CONVERGENCE_TICKS, labels, static=True)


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
