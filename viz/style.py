"""Colours and sizes shared by every view, so robot j looks the same in the world and the plots."""

from __future__ import annotations

# Tableau-10 without its grey: distinct on the viewer's dark background and for most colour-blind
# readers; robot j takes entry j mod 9.
ROBOT_RGB: tuple[tuple[int, int, int], ...] = (
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (188, 189, 34),
    (23, 190, 207),
)
REFERENCE_RGB = (250, 250, 250)
CENTRE_RGB = (250, 250, 250)
GRAPH_RGBA = (160, 160, 160, 150)
LEADER_LINK_RGBA = (255, 215, 0, 170)
ERROR_RGB = (250, 250, 250)

ROBOT_RADIUS_M = 0.06
DESIRED_HALF_SIZE_M = 0.05
HEADING_LENGTH_M = 0.22
REFERENCE_RADIUS_M = 0.07
CENTRE_RADIUS_M = 0.04
PATH_RADIUS_M = 0.012
TRAIL_RADIUS_M = 0.012
PLAN_RADIUS_M = 0.018
GRAPH_RADIUS_M = 0.008


def robot_rgb(j: int) -> tuple[int, int, int]:
    """The colour of robot j in every view."""
    return ROBOT_RGB[j % len(ROBOT_RGB)]


def robot_colors(count: int) -> list[tuple[int, int, int]]:
    return [robot_rgb(j) for j in range(count)]


def lighter(rgb: tuple[int, int, int], amount: float = 0.45) -> tuple[int, int, int]:
    """Blend towards white: the same hue, for secondary marks such as predicted plans."""
    return tuple(round(c + (255 - c) * amount) for c in rgb)  # type: ignore[return-value]
