"""Matplotlib figures of a campaign (the paper's Figs. 3-5), written as PNG files."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from world.model.convergence import THRESHOLD
from world.model.record import RunRecord

# Errors are plotted on a log axis; e(t) of an exactly formed run would be 0.
_LOG_FLOOR = 1e-5
_DPI = 110


def trajectory_figure(
    panels: Sequence[tuple[str, RunRecord]], path: Path, *, sample_every_s: float = 20.0
) -> None:
    """Fig. 3: robot paths with positions sampled every sample_every_s, one panel per run."""
    fig = Figure(figsize=(5.2 * len(panels), 5.4), dpi=_DPI, layout="constrained")
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    for ax, (title, record) in zip(axes, panels, strict=True):
        _trajectories(ax, record, sample_every_s)
        ax.set_title(title)
    axes[0].legend(loc="upper left", fontsize=8)
    fig.savefig(path)


def _trajectories(ax: Axes, record: RunRecord, sample_every_s: float) -> None:
    t = record.t
    states = record.states  # (K + 1, M, 3)
    dt = t[1] - t[0]
    every = max(1, round(sample_every_s / dt))
    sampled = np.arange(0, len(t), every)
    ax.plot(
        record.reference[:, 0],
        record.reference[:, 1],
        color="0.75",
        lw=4,
        zorder=0,
        label="reference",
    )
    ax.scatter(
        record.reference[sampled, 0],
        record.reference[sampled, 1],
        marker="s",
        s=90,
        facecolors="none",
        edgecolors="0.55",
        zorder=5,
        label=f"reference (every {sample_every_s:g} s)",
    )
    colours = [f"C{j}" for j in range(states.shape[1])]
    for j, colour in enumerate(colours):
        ax.plot(states[:, j, 0], states[:, j, 1], color=colour, lw=0.9, label=f"robot {j + 1}")
    ax.scatter(
        states[sampled, :, 0].ravel(),
        states[sampled, :, 1].ravel(),
        color="k",
        s=12,
        zorder=3,
        label=f"robots every {sample_every_s:g} s",
    )
    centre = states[sampled, :, :2].mean(axis=1)
    ax.scatter(
        centre[:, 0],
        centre[:, 1],
        marker="s",
        s=22,
        color="k",
        zorder=4,
        label="formation centre",
    )
    for k, point in zip(sampled, centre, strict=True):
        ax.annotate(
            f"{t[k]:g} s",
            point,
            textcoords="offset points",
            xytext=(8, -10),
            fontsize=7,
            color="0.3",
        )
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)


def error_band_figure(
    panels: Sequence[tuple[str, np.ndarray, np.ndarray]],
    path: Path,
    *,
    windows: np.ndarray | None = None,
    switch_times_s: Sequence[float] = (),
) -> None:
    """Fig. 4: mean and max of e(t) over runs, one panel per case.

    panels: (title, t_s (T,), errors (R, T)) per case; windows: (W, 2) judged windows, shaded.
    """
    fig = Figure(figsize=(6.2 * len(panels), 4.2), dpi=_DPI, layout="constrained")
    axes = fig.subplots(1, len(panels), squeeze=False, sharey=True)[0]
    for ax, (title, t, errors) in zip(axes, panels, strict=True):
        ax.plot(t, _floor(errors.max(axis=0)), color="C3", lw=1.0, label="max over runs")
        ax.plot(t, _floor(errors.mean(axis=0)), color="C0", lw=1.4, label="mean over runs")
        _decorate_error_axes(ax, windows, switch_times_s)
        ax.set_title(f"{title} (n = {len(errors)} runs)")
    axes[0].set_ylabel("e(t)")
    axes[0].legend(loc="upper right", fontsize=8)
    fig.savefig(path)


def error_comparison_figure(
    series: Sequence[tuple[str, np.ndarray, np.ndarray]],
    path: Path,
    *,
    title: str,
    windows: np.ndarray | None = None,
    switch_times_s: Sequence[float] = (),
    zooms_s: Sequence[tuple[float, float]] = (),
    show_max: bool = True,
) -> None:
    """Fig. 5 and the design-choice figure: mean e(t) (solid) and max (dashed) per case.

    series: (label, t_s (T,), errors (R, T)) per case, drawn on one log axis; zooms_s: time
    spans (start_s, end_s) drawn again below, each in a panel of its own; show_max False
    draws the means only (for many cases).
    """
    height = 4.6 + (2.6 if zooms_s else 0.0)
    fig = Figure(figsize=(8.0, height), dpi=_DPI, layout="constrained")
    if zooms_s:
        grid = fig.add_gridspec(2, len(zooms_s), height_ratios=(1.6, 1.0))
        ax = fig.add_subplot(grid[0, :])
        zoom_axes = [fig.add_subplot(grid[1, i]) for i in range(len(zooms_s))]
    else:
        ax = fig.subplots()
        zoom_axes = []
    for target in [ax, *zoom_axes]:
        _draw_series(target, series, show_max)
        _decorate_error_axes(target, windows, switch_times_s)
        target.set_ylabel("e(t)")
    for target, (start, end) in zip(zoom_axes, zooms_s, strict=True):
        target.set_xlim(start, end)
        target.set_title(f"zoom: {start:g}-{end:g} s", fontsize=9)
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8, ncol=2 if len(series) > 3 else 1)
    fig.savefig(path)


def _draw_series(
    ax: Axes, series: Sequence[tuple[str, np.ndarray, np.ndarray]], show_max: bool
) -> None:
    for i, (label, t, errors) in enumerate(series):
        colour = f"C{i}"
        if np.all(errors == errors[0]):  # a deterministic optimiser: every seed gives this run
            ax.plot(
                t,
                _floor(errors[0]),
                color=colour,
                lw=1.4,
                label=f"{label} (n = {len(errors)}, identical)",
            )
            continue
        if not show_max:
            ax.plot(
                t,
                _floor(errors.mean(axis=0)),
                color=colour,
                lw=1.2,
                label=f"{label} (n = {len(errors)})",
            )
            continue
        ax.plot(t, _floor(errors.mean(axis=0)), color=colour, lw=1.4, label=f"{label}: mean")
        ax.plot(
            t,
            _floor(errors.max(axis=0)),
            color=colour,
            lw=0.8,
            ls="--",
            label=f"{label}: max (n = {len(errors)})",
        )


def _decorate_error_axes(
    ax: Axes, windows: np.ndarray | None, switch_times_s: Sequence[float]
) -> None:
    ax.set_yscale("log")
    ax.set_xlabel("t (s)")
    ax.axhline(THRESHOLD, color="k", lw=0.8, ls=":", label=f"criterion e = {THRESHOLD:g}")
    if windows is not None:
        for i, (start, end) in enumerate(windows):
            ax.axvspan(
                start, end, color="C2", alpha=0.12, label="judged windows" if i == 0 else None
            )
    for i, switch in enumerate(switch_times_s):
        ax.axvline(
            switch, color="0.4", lw=0.8, ls="-.", label="formation switch" if i == 0 else None
        )
    ax.grid(True, which="major", alpha=0.3)


def _floor(values: np.ndarray) -> np.ndarray:
    return np.maximum(values, _LOG_FLOOR)
