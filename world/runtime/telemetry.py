"""The telemetry message: each step as observers (the Rerun logger, the launcher) see it.

Its arrays are the loop's states, inputs and plans and the live fields of the robot-step
table (world.model.steps), so a field added there travels here without a line changed.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from world.model.steps import LIVE_FIELDS, StepTelemetry, field_shape
from world.runtime.codec import (
    Payload,
    WireError,
    check_finite,
    check_sender,
    open_map,
    pack_array,
    pack_message,
    read_float,
    read_int,
    unpack_array,
)
from world.runtime.wire import WORLD, Limits, check_plan


def encode_telemetry(telemetry: StepTelemetry) -> bytes:
    """One step's telemetry; arrays keep their dtypes (bool, int64, float64)."""
    msg: dict[str, Any] = {
        "kind": "telemetry",
        "k": int(telemetry.k),
        "sender": WORLD,
        "t_s": float(telemetry.t_s),
    }
    for name, dtype in _TELEMETRY_ARRAYS.items():
        msg[name] = pack_array(np.asarray(getattr(telemetry, name), dtype=dtype))
    return pack_message(msg)


# The telemetry's arrays: the loop's core ones, then the table's live fields.
_TELEMETRY_ARRAYS: dict[str, str] = {
    "states": "<f8",
    "inputs": "<f8",
    "plans": "<f8",
    **{f.name: f.dtype for f in LIVE_FIELDS},
}


def decode_telemetry(
    payload: Payload, *, limits: Limits | None = None, max_bytes: int = 16 << 20
) -> StepTelemetry:
    """A StepTelemetry, its shapes consistent (M robots, horizon N, L generations).

    With limits (from the run's scenario, e.g. fetched from the world's queryable) the shapes
    and bounds are the run's own; without, any consistent M, N, L under max_bytes is accepted.
    """
    cap = limits.max_bytes("telemetry") if limits is not None else max_bytes
    msg = open_map(payload, "telemetry", ("k", "sender", "t_s", *_TELEMETRY_ARRAYS), cap)
    check_sender(msg, WORLD)
    k = read_int(msg, "k", 0, limits.steps - 1 if limits is not None else 1 << 40)
    t_s = read_float(msg, "t_s", 0.0)
    if limits is not None:
        m, n, gens = limits.robots, limits.horizon_steps, limits.generations
    else:
        m, n, gens = _dims(msg)
    shapes: dict[str, tuple[int, ...]] = {
        "states": (m, 3),
        "inputs": (m, 2),
        "plans": (m, n, 2),
        **{f.name: (m, *field_shape(f, gens)) for f in LIVE_FIELDS},
    }
    arrays = {
        name: unpack_array(msg[name], name, dtype, shapes[name])
        for name, dtype in _TELEMETRY_ARRAYS.items()
    }
    check_finite(arrays["states"], "states")
    for f in LIVE_FIELDS:  # floats that have no NaN default must be finite
        if f.dtype == "<f8" and not math.isnan(f.default):
            check_finite(arrays[f.name], f.name)
    if limits is not None:
        check_plan(arrays["inputs"], limits, "inputs")
        check_plan(arrays["plans"], limits, "plans")
    else:
        check_finite(arrays["inputs"], "inputs")
        check_finite(arrays["plans"], "plans")
    return StepTelemetry(k=k, t_s=t_s, **arrays)


def _dims(msg: dict[str, Any]) -> tuple[int, int, int]:
    """M, N, L of a telemetry map, read from its array shapes before they are checked."""
    try:
        m = msg["states"]["shape"][0]
        n = msg["plans"]["shape"][1]
        gens = msg["cost_history"]["shape"][1]
    except (TypeError, KeyError, IndexError):
        raise WireError("telemetry: array shapes missing") from None
    if not all(type(d) is int and d >= 0 for d in (m, n, gens)):
        raise WireError("telemetry: array shapes must be integers")
    return m, n, gens
