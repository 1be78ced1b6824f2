"""Reading Rerun recordings back: `rerun rrd verify`, and every entity through the SDK's reader."""

from __future__ import annotations

import subprocess
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import rerun_cli

# The binary itself: the `rerun` script beside the interpreter runs it as a child, which a kill
# of the script would orphan.
RERUN = Path(rerun_cli.__file__).with_name("rerun")


@dataclass
class Entity:
    static: bool = False
    steps: list[int] = field(default_factory=list)
    times_s: list[float] = field(default_factory=list)
    timelines: set[str] = field(default_factory=set)
    columns: dict[str, list[object]] = field(default_factory=dict)


def read_rrd(path: Path) -> dict[str, Entity]:
    """Every entity of the recording: static or not, its steps and times, its column values."""
    from rerun.chunk import RrdReader

    out: dict[str, Entity] = {}
    for chunk in RrdReader(path).store().stream().to_chunks():
        entity = out.setdefault(chunk.entity_path, Entity())
        entity.static |= chunk.is_static
        entity.timelines |= set(chunk.timeline_names)
        batch = chunk.to_record_batch()
        order = np.argsort(batch.column("step").to_pylist()) if "step" in batch.schema.names else []
        for name in batch.schema.names:
            values = batch.column(name).to_pylist()
            if len(order):
                values = [values[i] for i in order]
            entity.columns.setdefault(name, []).extend(values)
        if "step" in batch.schema.names:
            entity.steps = entity.columns["step"]
            entity.times_s = [t.total_seconds() for t in entity.columns["sim_time"]]
    return out


def verify(path: Path) -> None:
    done = subprocess.run([str(RERUN), "rrd", "verify", str(path)], capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr
