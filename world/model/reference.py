"""Reference trajectories X_r(t) = [x_r, y_r, theta_r], with theta_r the heading of the velocity."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class WaypointReference:
    """Piecewise-linear in time through points (t_s, x_m, y_m), held at the last point after.

    The heading of a segment is atan2 of its velocity; a segment that does not move keeps the
    heading of the last one that did (the first moving one's before any has moved).
    """

    points: tuple[tuple[float, float, float], ...]

    def sample(self, t_s: np.ndarray) -> np.ndarray:
        """t_s: (T,) -> (T, 3) [x_m, y_m, theta_rad]."""
        pts = np.asarray(self.points, dtype=float)
        t = np.asarray(t_s, dtype=float)
        x = np.interp(t, pts[:, 0], pts[:, 1])
        y = np.interp(t, pts[:, 0], pts[:, 2])
        headings = _segment_headings(pts)
        # Segment i covers [t_i, t_{i+1}); before the first point or after the last, the nearest.
        seg = np.clip(np.searchsorted(pts[:, 0], t, side="right") - 1, 0, len(headings) - 1)
        return np.stack([x, y, headings[seg]], axis=-1)

    def speed_mps(self, t_s: np.ndarray) -> np.ndarray:
        """t_s: (T,) -> (T,) |dX_r/dt|, zero outside the points."""
        pts = np.asarray(self.points, dtype=float)
        t = np.asarray(t_s, dtype=float)
        vel = np.hypot(np.diff(pts[:, 1]), np.diff(pts[:, 2])) / np.diff(pts[:, 0])
        seg = np.searchsorted(pts[:, 0], t, side="right") - 1
        inside = (seg >= 0) & (seg < len(vel))
        return np.where(inside, vel[np.clip(seg, 0, len(vel) - 1)], 0.0)


def _segment_headings(pts: np.ndarray) -> np.ndarray:
    dx = np.diff(pts[:, 1])
    dy = np.diff(pts[:, 2])
    moving = np.hypot(dx, dy) > 0.0
    heading = np.arctan2(dy, dx)
    if not moving.any():
        return np.zeros_like(heading)
    first = int(np.argmax(moving))
    out = np.empty_like(heading)
    last = heading[first]
    for i in range(len(heading)):
        if moving[i]:
            last = heading[i]
        out[i] = last
    return out


@dataclass(frozen=True)
class CircleReference:
    """x_r = c_x + R cos(phi + omega t), y_r = c_y + R sin(phi + omega t).

    Counter-clockwise for omega > 0.
    """

    center: tuple[float, float]
    radius_m: float
    omega_radps: float
    phase_rad: float

    def sample(self, t_s: np.ndarray) -> np.ndarray:
        """t_s: (T,) -> (T, 3) [x_m, y_m, theta_rad]."""
        angle = self.phase_rad + self.omega_radps * np.asarray(t_s, dtype=float)
        x = self.center[0] + self.radius_m * np.cos(angle)
        y = self.center[1] + self.radius_m * np.sin(angle)
        theta = angle + np.copysign(0.5 * np.pi, self.omega_radps)
        return np.stack([x, y, theta], axis=-1)

    def speed_mps(self, t_s: np.ndarray) -> np.ndarray:
        """t_s: (T,) -> (T,) the constant speed R |omega|."""
        return np.full(np.shape(t_s), self.radius_m * abs(self.omega_radps))


Reference = WaypointReference | CircleReference
