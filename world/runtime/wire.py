"""The wire protocol of a run: its key space, its msgpack messages and their validation.

Every key of a run lives under `<prefix>/<run-id>/`, built by the KeySpace methods below and
nowhere else; the default prefix carries the schema version, so runs of different schemas never
meet. A message is a msgpack map with string keys: the schema version `v`, its `kind`, the step
`k` (and the exchange number `l` for bests), its `sender`, and its fields; arrays travel as
{dtype, shape, data} with the raw little-endian bytes, exact on a round trip.

Decoding is validation: a payload is size-capped before msgpack sees it, then every field is
checked for type, shape, finiteness, bounds, sender (it must match the key the payload came on)
and step/number (stale or ahead of the receiver's window). Anything wrong raises WireError, the
one error type of this module; receivers count it in a DropCounter and carry on.
"""

from __future__ import annotations

import functools
import logging
import math
import re
import secrets
import struct
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import msgpack
import numpy as np

from world.model.scenario import Scenario, ScenarioError, scenario_from_json
from world.model.steps import (
    LIVE_FIELDS,
    REPORTED_FIELDS,
    StepField,
    StepReport,
    StepTelemetry,
    field_shape,
)

SCHEMA_VERSION = 1
DEFAULT_PREFIX = f"ccmpc/v{SCHEMA_VERSION}"
WORLD = "world"  # the sender of states, telemetry and the scenario

# Plans and inputs may exceed the box by round-off (an optimiser's bound handling), never more.
BOUND_TOLERANCE = 1e-9
# |x|, |y| beyond this are not a robot on a floor: garbage.
MAX_POSITION_M = 1e6
# Longest cost history a report may carry (the SQP baseline need not run L generations).
MAX_HISTORY = 4096
MAX_SCENARIO_BYTES = 1 << 20
_HEADER_BYTES = 512  # msgpack map keys, scalars and array headers of any message, generously


class WireError(ValueError):
    """A key, payload or endpoint that cannot be used; the message says why."""


class StaleStepError(WireError):
    """A message of step k, which the receiver has already left (a late or resumed sender)."""

    def __init__(self, message: str, k: int) -> None:
        super().__init__(message)
        self.k = k


class Payload(Protocol):
    """bytes, or a zenoh.ZBytes (sized, copied out only after the size check)."""

    def __len__(self) -> int: ...


# ---------------------------------------------------------------------------------------------
# Key space

_SEGMENT = re.compile(r"[A-Za-z0-9_.-]{1,64}")


def check_run_id(run_id: str) -> str:
    """A run id is one key segment: letters, digits, '_', '-', '.' (at most 64)."""
    if not isinstance(run_id, str) or not _SEGMENT.fullmatch(run_id):
        raise WireError(f"run id: must be 1-64 letters, digits, '_', '-' or '.', got {run_id!r}")
    return run_id


def check_prefix(prefix: str) -> str:
    """A prefix is one or more '/'-separated segments (no wildcards)."""
    if not isinstance(prefix, str) or not all(_SEGMENT.fullmatch(s) for s in prefix.split("/")):
        raise WireError(
            f"key prefix: must be '/'-separated segments of letters, digits, '_', '-' or '.', "
            f"got {prefix!r}"
        )
    return prefix


def new_run_id() -> str:
    """Unique enough for one machine and one day: time to the second plus 24 random bits."""
    return f"{time.strftime('%Y%m%d-%H%M%S')}-{secrets.token_hex(3)}"


@dataclass(frozen=True)
class KeySpace:
    """Every key expression of one run."""

    run_id: str
    prefix: str = DEFAULT_PREFIX

    def __post_init__(self) -> None:
        check_run_id(self.run_id)
        check_prefix(self.prefix)

    @property
    def root(self) -> str:
        return f"{self.prefix}/{self.run_id}"

    def state(self, robot: int) -> str:
        """World -> robot and its neighbours: the robot's true state at t_k."""
        return f"{self.root}/robot/{robot}/state"

    def best(self, robot: int) -> str:
        """Robot -> its neighbours: its opening plan (l = 0) or global best of generation l."""
        return f"{self.root}/robot/{robot}/best"

    def report(self, robot: int) -> str:
        """Robot -> world: its input for step k and what the record says about the step."""
        return f"{self.root}/robot/{robot}/input"

    def telemetry(self) -> str:
        """World -> observers: one StepTelemetry per step."""
        return f"{self.root}/telemetry"

    def scenario(self) -> str:
        """The world's queryable: the resolved scenario."""
        return f"{self.root}/scenario"

    def alive_world(self) -> str:
        return f"{self.root}/alive/world"

    def alive_robot(self, robot: int) -> str:
        """Declared once the agent subscribes to everything it needs."""
        return f"{self.root}/alive/robot/{robot}"

    def alive_viz(self) -> str:
        """The Rerun logger's token: it holds the telemetry subscription (see viz/)."""
        return f"{self.root}/alive/viz"

    def ready_robot(self, robot: int) -> str:
        """Declared once the agent also sees its neighbours' alive tokens, i.e. they see its
        subscriptions: from then on nothing it publishes to them is lost."""
        return f"{self.root}/ready/robot/{robot}"

    def presence(self) -> str:
        """Every liveliness token of the run."""
        return f"{self.root}/**"

    def parse_presence(self, key: str) -> tuple[str, int | None] | None:
        """("alive", None) for the world, ("viz", None) for the Rerun logger, ("alive" | "ready", j)
        for robot j, None otherwise."""
        head = self.root + "/"
        if not key.startswith(head):
            return None
        parts = key[len(head) :].split("/")
        if parts == ["alive", "world"]:
            return ("alive", None)
        if parts == ["alive", "viz"]:
            return ("viz", None)
        robot = len(parts) == 3 and parts[0] in ("alive", "ready") and parts[1] == "robot"
        if robot and re.fullmatch(r"[0-9]{1,6}", parts[2]):
            return (parts[0], int(parts[2]))
        return None


def telemetry_key(run_id: str, prefix: str = DEFAULT_PREFIX) -> str:
    """The key the world publishes each step's telemetry on."""
    return KeySpace(run_id, prefix).telemetry()


# ---------------------------------------------------------------------------------------------
# What a valid message of a run can hold


@dataclass(frozen=True)
class Limits:
    """Shapes and bounds of one run's messages, from its resolved scenario."""

    robots: int
    horizon_steps: int
    generations: int
    steps: int
    v_max_mps: float
    omega_max_radps: float

    @classmethod
    def of(cls, scenario: Scenario) -> Limits:
        return cls(
            robots=scenario.robot_count,
            horizon_steps=scenario.mpc.horizon_steps,
            generations=scenario.ccpso.generations,
            steps=scenario.step_count,
            v_max_mps=scenario.model.v_max_mps,
            omega_max_radps=scenario.model.omega_max_radps,
        )

    def max_bytes(self, kind: str) -> int:
        """Size cap of a payload of `kind`, checked before decoding."""
        return self._caps[kind]

    @functools.cached_property
    def _caps(self) -> dict[str, int]:
        n, m, h = self.horizon_steps, self.robots, max(self.generations, MAX_HISTORY)
        live = sum(math.prod(field_shape(f, self.generations)) for f in LIVE_FIELDS)
        floats = {
            "state": 3 + m,  # and the roster, (M,) bool
            "best": 2 * n,
            "report": 2 + 2 * n + h,
            "telemetry": m * (3 + 2 + 2 * n + live),
        }
        return {kind: 2 * _HEADER_BYTES + 8 * count for kind, count in floats.items()}

    @functools.cached_property
    def plan_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds (2,) of a [v, omega] entry, with the round-off tolerance."""
        tol = BOUND_TOLERANCE
        lower = np.array([-tol, -self.omega_max_radps - tol])
        upper = np.array([self.v_max_mps + tol, self.omega_max_radps + tol])
        return lower, upper

    @functools.cached_property
    def plan_layout(
        self,
    ) -> tuple[struct.Struct, tuple[float, float], tuple[float, float]]:
        """A plan's bytes as 2N little-endian floats, and the [lo, hi] of its speeds and turn
        rates (plan_bounds as Python floats): what the short path of decode_best checks."""
        lower, upper = self.plan_bounds
        layout = struct.Struct(f"<{2 * self.horizon_steps}d")
        return layout, (float(lower[0]), float(upper[0])), (float(lower[1]), float(upper[1]))


# ---------------------------------------------------------------------------------------------
# Messages


# Real time: the longest lead-in of step 0 (its states go out this long before its tick at
# most; a lead-in is a few control periods).
MAX_LEAD_IN_S = 10.0


@dataclass(frozen=True)
class StateMessage:
    """Robot `robot`'s true state at t_k: state (3,) [x_m, y_m, theta_rad].

    roster: (M,) bool, the robots the world waits for in step k (None: all of them); a robot
    outside it computes nothing for the step, and its neighbours do not wait for its bests.
    since_tick_s: in real time, how long after its tick the world published this state (the
    states go out one by one: with 50 robots the last left 11-43 ms after the first); the
    robot's deadline counts from the tick, not from when its own state happened to arrive.
    Negative for step 0, whose states go out a lead-in before its tick (at most
    MAX_LEAD_IN_S).
    """

    k: int
    robot: int
    state: np.ndarray
    roster: np.ndarray | None = None
    since_tick_s: float = 0.0


@dataclass(frozen=True)
class BestMessage:
    """Robot `robot`'s plan of exchange number l in step k: plan (N, 2) [v_mps, omega_radps]."""

    k: int
    number: int
    robot: int
    plan: np.ndarray


def encode_state(
    k: int,
    robot: int,
    state: np.ndarray,
    roster: np.ndarray | None = None,
    *,
    since_tick_s: float | None = None,
) -> bytes:
    msg: dict[str, Any] = {
        "kind": "state",
        "k": k,
        "sender": WORLD,
        "robot": robot,
        "state": pack_array(state),
    }
    if roster is not None:
        msg["roster"] = pack_array(np.asarray(roster, dtype=bool))
    if since_tick_s is not None:
        msg["since_tick_s"] = float(since_tick_s)
    return _pack(msg)


def decode_state(
    payload: Payload, *, robot: int, limits: Limits, step: int, later: bool = False
) -> StateMessage:
    """The state on robot `robot`'s key, which must be for `step` (0..K; K ends the run), or
    for any step from `step` on if `later` (a robot catching up after a freeze)."""
    msg = _open(
        payload,
        "state",
        ("k", "sender", "robot", "state"),
        limits.max_bytes("state"),
        optional=("roster", "since_tick_s"),
    )
    _sender(msg, WORLD)
    if _int(msg, "robot", 0, limits.robots - 1) != robot:
        raise WireError(f"robot {msg['robot']} on the key of robot {robot}")
    k = _step(msg, limits.steps, step, ahead=limits.steps if later else 0)
    roster = None
    if "roster" in msg:
        roster = unpack_array(msg["roster"], "roster", "|b1", (limits.robots,))
    state = unpack_array(msg["state"], "state", "<f8", (3,))
    _finite(state, "state")
    if np.abs(state[:2]).max() > MAX_POSITION_M or abs(state[2]) > MAX_POSITION_M:
        raise WireError(f"state: out of bounds, got {state.tolist()}")
    # Finite and >= -MAX_LEAD_IN_S; no upper cap: a world far behind its schedule is still the
    # world.
    since_tick_s = _float(msg, "since_tick_s", -MAX_LEAD_IN_S) if "since_tick_s" in msg else 0.0
    return StateMessage(k, robot, state, roster, since_tick_s)


def encode_best(k: int, number: int, robot: int, plan: np.ndarray) -> bytes:
    return _pack({"kind": "best", "k": k, "l": number, "sender": robot, "plan": pack_array(plan)})


def decode_best(
    payload: Payload, *, robot: int, limits: Limits, step: int, numbers: range, ahead: int = 0
) -> BestMessage:
    """A best on robot `robot`'s key, for `step` (or up to `ahead` steps later) and an exchange
    number in `numbers`.

    A best arrives every generation from every neighbour, so the well-formed ones take a short
    path (`_canonical_best`, which touches little code: on a crowded machine an agent's cold
    caches make every line of a round count); anything it does not recognise goes through the
    full checks, which name what is wrong."""
    best = _canonical_best(payload, robot, limits, step, numbers, ahead)
    return best if best is not None else _checked_best(payload, robot, limits, step, numbers, ahead)


def _checked_best(
    payload: Payload, robot: int, limits: Limits, step: int, numbers: range, ahead: int
) -> BestMessage:
    """decode_best's full checks: the best, or a WireError that names what is wrong."""
    msg = _open(payload, "best", ("k", "l", "sender", "plan"), limits.max_bytes("best"))
    _sender(msg, robot)
    k = _step(msg, limits.steps - 1, step, ahead=ahead)
    number = _int(msg, "l", 0, limits.generations)
    if number not in numbers:
        when = "stale" if number < numbers.start else "ahead"
        raise WireError(
            f"{when}: exchange number {number}, expected {numbers.start}..{numbers.stop - 1}"
        )
    plan = unpack_array(msg["plan"], "plan", "<f8", (limits.horizon_steps, 2))
    _check_plan(plan, limits, "plan")
    return BestMessage(k, number, robot, plan)


def _canonical_best(
    payload: Payload, robot: int, limits: Limits, step: int, numbers: range, ahead: int
) -> BestMessage | None:
    """The best in `payload` if it is exactly what encode_best writes and passes every check of
    decode_best; None for anything else (decode_best then finds the reason). Never accepts what
    the full checks refuse: the same caps, types (an int, not a bool or float), key set, shape,
    box and tolerance."""
    if len(payload) > limits.max_bytes("best"):  # before a ZBytes is copied out
        return None
    data = payload if isinstance(payload, bytes) else _to_bytes(payload)
    try:
        msg = msgpack.unpackb(data, raw=False, strict_map_key=True, ext_hook=_refuse_ext)
    except Exception:  # malformed: the full checks say how
        return None
    if type(msg) is not dict or len(msg) != 6:
        return None
    version, k, number, sender, array = (
        msg.get("v"),
        msg.get("k"),
        msg.get("l"),
        msg.get("sender"),
        msg.get("plan"),
    )
    if not (
        type(version) is int
        and version == SCHEMA_VERSION
        and msg.get("kind") == "best"
        and type(sender) is int
        and sender == robot
        and type(k) is int
        and step <= k <= min(step + ahead, limits.steps - 1)
        and type(number) is int
        and 0 <= number <= limits.generations
        and number in numbers
        and type(array) is dict
        and len(array) == 3
        and array.get("dtype") == "<f8"
    ):
        return None
    shape, raw = array.get("shape"), array.get("data")
    layout, speed_box, turn_box = limits.plan_layout
    if not (
        type(shape) is list
        and len(shape) == 2
        and type(shape[0]) is int
        and type(shape[1]) is int
        and shape[0] == limits.horizon_steps
        and shape[1] == 2
        and type(raw) is bytes
        and len(raw) == layout.size
    ):
        return None
    values = layout.unpack(raw)
    if not math.isfinite(sum(values)):  # a finite sum: no NaN or inf, so min and max are exact
        return None
    speeds, turns = values[0::2], values[1::2]
    if not (
        speed_box[0] <= min(speeds)
        and max(speeds) <= speed_box[1]
        and turn_box[0] <= min(turns)
        and max(turns) <= turn_box[1]
    ):
        return None
    plan = np.frombuffer(bytearray(raw), dtype=_DTYPES["<f8"]).reshape(shape)
    return BestMessage(k, number, robot, plan)


# A report's fields besides the table's: the protocol's and the agent's running counters.
_REPORT_HEAD = ("k", "sender", "input", "plan")
_REPORT_COUNTERS = ("dropped_messages", "injected_drops", "injected_delays")
_REPORT_KEYS = (*_REPORT_HEAD, *(f.name for f in REPORTED_FIELDS), *_REPORT_COUNTERS, "final")


def encode_report(report: StepReport) -> bytes:
    msg: dict[str, Any] = {
        "kind": "report",
        "k": report.k,
        "sender": report.robot,
        "input": pack_array(report.input),
        "plan": pack_array(report.plan),
    }
    for f in REPORTED_FIELDS:
        msg[f.name] = _pack_value(f, getattr(report, f.name))
    for name in _REPORT_COUNTERS:
        msg[name] = int(getattr(report, name))
    msg["final"] = bool(report.final)
    return _pack(msg)


def decode_report(payload: Payload, *, robot: int, limits: Limits, step: int) -> StepReport:
    """The report on robot `robot`'s input key, which must be for `step`."""
    msg = _open(payload, "report", _REPORT_KEYS, limits.max_bytes("report"))
    _sender(msg, robot)
    k = _step(msg, limits.steps - 1, step)
    applied = unpack_array(msg["input"], "input", "<f8", (2,))
    _check_plan(applied, limits, "input")
    plan = unpack_array(msg["plan"], "plan", "<f8", (limits.horizon_steps, 2))
    _check_plan(plan, limits, "plan")
    return StepReport(
        k=k,
        robot=robot,
        input=applied,
        plan=plan,
        **{f.name: _unpack_value(f, msg, limits) for f in REPORTED_FIELDS},
        **{name: _int(msg, name, 0, 1 << 62) for name in _REPORT_COUNTERS},
        final=_bool(msg, "final"),
    )


def _pack_value(field: StepField, value: Any) -> Any:
    """A report's value of a table field: a msgpack scalar, or an array map when shaped."""
    if field.shape:
        return pack_array(np.asarray(value, dtype=field.dtype))
    return {"|b1": bool, "<i8": int, "<f8": float}[field.dtype](value)


def _unpack_value(field: StepField, msg: dict[str, Any], limits: Limits) -> Any:
    """A report's value of a table field, checked by the field's dtype and bounds; a per
    generation array may have any length up to MAX_HISTORY, NaN past the last generation."""
    name = field.name
    if field.shape:
        values = unpack_array(msg[name], name, field.dtype, (None,), MAX_HISTORY)
        if (values[~np.isnan(values)] < field.low).any():
            raise WireError(
                f"{name}: values must be >= {field.low:g} (or NaN past the last generation)"
            )
        return values
    if field.dtype == "|b1":
        return _bool(msg, name)
    if field.dtype == "<i8":
        high = max(limits.generations, MAX_HISTORY) if field.high == "generations" else field.high
        return _int(msg, name, int(field.low), int(high))
    return _float(msg, name, field.low, allow_inf=field.allow_inf)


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
    return _pack(msg)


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
    msg = _open(payload, "telemetry", ("k", "sender", "t_s", *_TELEMETRY_ARRAYS), cap)
    _sender(msg, WORLD)
    k = _int(msg, "k", 0, limits.steps - 1 if limits is not None else 1 << 40)
    t_s = _float(msg, "t_s", 0.0)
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
    _finite(arrays["states"], "states")
    for f in LIVE_FIELDS:  # floats that have no NaN default must be finite
        if f.dtype == "<f8" and not math.isnan(f.default):
            _finite(arrays[f.name], f.name)
    if limits is not None:
        _check_plan(arrays["inputs"], limits, "inputs")
        _check_plan(arrays["plans"], limits, "plans")
    else:
        _finite(arrays["inputs"], "inputs")
        _finite(arrays["plans"], "plans")
    return StepTelemetry(k=k, t_s=t_s, **arrays)


def encode_scenario(
    scenario: Scenario,
    run_id: str,
    options: dict[str, Any] | None = None,
    *,
    running: bool = False,
) -> bytes:
    """The queryable's reply: the resolved scenario as JSON, the run's options (a map, see
    world.runtime.options.RunOptions) and whether its steps have begun (an agent that joins
    then is a restart: it does not wait for dead neighbours)."""
    msg = {"kind": "scenario", "sender": WORLD, "run_id": run_id, "scenario": scenario.to_json()}
    if options is not None:
        msg["options"] = options
        msg["running"] = bool(running)
    return _pack(msg)


@dataclass(frozen=True)
class ServedRun:
    """What the world's queryable serves: the scenario, the run's options map (None from a
    source that has none, e.g. a logger's pipe) and whether the steps have begun."""

    scenario: Scenario
    options: dict[str, Any] | None
    running: bool


def decode_served_run(payload: Payload, *, run_id: str) -> ServedRun:
    msg = _open(
        payload,
        "scenario",
        ("sender", "run_id", "scenario"),
        MAX_SCENARIO_BYTES,
        optional=("options", "running"),
    )
    _sender(msg, WORLD)
    if msg["run_id"] != run_id:
        raise WireError(f"run_id: expected {run_id!r}, got {msg['run_id']!r}")
    if not isinstance(msg["scenario"], str):
        raise WireError("scenario: must be a JSON string")
    if ("options" in msg) != ("running" in msg):
        raise WireError("scenario: options and running come together")
    try:
        scenario = scenario_from_json(msg["scenario"])
    except (ScenarioError, ValueError) as exc:
        raise WireError(f"scenario: {exc}") from None
    if "options" not in msg:
        return ServedRun(scenario, None, False)
    if type(msg["options"]) is not dict:
        raise WireError("options: must be a map")
    return ServedRun(scenario, msg["options"], _bool(msg, "running"))


def decode_scenario(payload: Payload, *, run_id: str) -> Scenario:
    return decode_served_run(payload, run_id=run_id).scenario


# ---------------------------------------------------------------------------------------------
# Arrays


_DTYPES = {"<f8": np.dtype("<f8"), "<i8": np.dtype("<i8"), "|b1": np.dtype("|b1")}
_ARRAY_KEYS = {"dtype", "shape", "data"}


def pack_array(values: np.ndarray) -> dict[str, Any]:
    """{dtype, shape, data} of a float64, int64 or bool array, little-endian, C order."""
    array = np.asarray(values)
    if not (array.dtype == _DTYPES["<f8"] and array.flags.c_contiguous):  # a plan: no copy
        array = np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<"))
    if array.dtype.str not in _DTYPES:
        raise TypeError(f"no wire encoding for dtype {array.dtype}")  # a bug, not user input
    return {"dtype": array.dtype.str, "shape": list(array.shape), "data": array.tobytes()}


def unpack_array(
    value: Any,
    name: str,
    dtype: str,
    shape: tuple[int | None, ...],
    max_length: int = 0,
) -> np.ndarray:
    """The array in `value`, which must have exactly this dtype and shape (None: any length up
    to max_length). Returns a writable copy in a buffer of its own."""
    if type(value) is not dict or value.keys() != _ARRAY_KEYS:
        raise WireError(f"{name}: must be an array map {{dtype, shape, data}}")
    if value["dtype"] != dtype:
        raise WireError(f"{name}: dtype must be {dtype!r}, got {value['dtype']!r}")
    got = value["shape"]
    if type(got) is not list or len(got) != len(shape):
        raise WireError(f"{name}: shape must be {list(shape)}, got {got!r}")
    for have, want in zip(got, shape, strict=True):
        if type(have) is not int or not (
            have == want if want is not None else 0 <= have <= max_length
        ):
            raise WireError(f"{name}: shape must be {list(shape)}, got {got!r}")
    data = value["data"]
    if type(data) is not bytes:
        raise WireError(f"{name}: data must be bytes")
    dt = _DTYPES[dtype]
    if len(data) != math.prod(got) * dt.itemsize:
        raise WireError(f"{name}: {len(data)} bytes do not fill shape {got}")
    if dtype == "|b1" and data.strip(b"\x00\x01"):
        raise WireError(f"{name}: booleans must be bytes 0 or 1")
    return np.frombuffer(bytearray(data), dtype=dt).reshape(got)  # writable, its own buffer


# ---------------------------------------------------------------------------------------------
# Decoding helpers


_PACKERS = threading.local()  # a msgpack.Packer per thread (one Packer is not thread-safe)


def _pack(fields: dict[str, Any]) -> bytes:
    packer = getattr(_PACKERS, "packer", None)
    if packer is None:
        packer = _PACKERS.packer = msgpack.Packer(use_bin_type=True)
    return packer.pack({"v": SCHEMA_VERSION, **fields})


def _refuse_ext(code: int, data: bytes) -> Any:
    raise WireError(f"msgpack extension type {code} is not part of the schema")


def _open(
    payload: Payload,
    kind: str,
    fields: Sequence[str],
    max_bytes: int,
    *,
    optional: Sequence[str] = (),
) -> dict[str, Any]:
    """The map of a payload of `kind` with exactly `fields` (plus v, kind and any of
    `optional`)."""
    size = len(payload)
    if size > max_bytes:
        raise WireError(f"payload of {size} bytes exceeds the {max_bytes}-byte cap of a {kind}")
    data = payload if isinstance(payload, bytes) else _to_bytes(payload)
    try:
        msg = msgpack.unpackb(data, raw=False, strict_map_key=True, ext_hook=_refuse_ext)
    except WireError:
        raise
    except Exception as exc:  # msgpack raises half a dozen types for malformed input
        raise WireError(f"not msgpack ({type(exc).__name__})") from None
    if not isinstance(msg, dict):
        raise WireError(f"must be a map, got {type(msg).__name__}")
    version = msg.get("v")
    if type(version) is not int or version != SCHEMA_VERSION:
        raise WireError(f"schema version {version!r}, expected {SCHEMA_VERSION}")
    if msg.get("kind") != kind:
        raise WireError(f"kind {msg.get('kind')!r} on a {kind} key")
    expected = {"v", "kind", *fields, *(name for name in optional if name in msg)}
    if msg.keys() != expected:
        missing, extra = sorted(expected - set(msg)), sorted(set(msg) - expected)
        raise WireError(f"{kind}: missing fields {missing}, unknown fields {extra}")
    return msg


def _to_bytes(payload: Any) -> bytes:
    to_bytes: Callable[[], bytes] | None = getattr(payload, "to_bytes", None)
    if to_bytes is not None:
        return to_bytes()
    if isinstance(payload, (bytearray, memoryview)):
        return bytes(payload)
    raise WireError(f"payload must be bytes, got {type(payload).__name__}")


def _sender(msg: dict[str, Any], expected: int | str) -> None:
    sender = msg["sender"]
    if type(sender) is not type(expected) or sender != expected:
        raise WireError(f"sender {sender!r} on the key of {expected!r}")


def _int(msg: dict[str, Any], key: str, lo: int, hi: int) -> int:
    value = msg[key]
    if type(value) is not int:
        raise WireError(f"{key}: must be an integer, got {type(value).__name__}")
    if not lo <= value <= hi:
        raise WireError(f"{key}: must be in [{lo}, {hi}], got {value}")
    return value


def _float(msg: dict[str, Any], key: str, lo: float, *, allow_inf: bool = False) -> float:
    value = msg[key]
    if type(value) is not float:
        raise WireError(f"{key}: must be a float, got {type(value).__name__}")
    if math.isnan(value) or (math.isinf(value) and not allow_inf) or value < lo:
        raise WireError(f"{key}: must be {'' if allow_inf else 'finite and '}>= {lo}, got {value}")
    return value


def _bool(msg: dict[str, Any], key: str) -> bool:
    value = msg[key]
    if type(value) is not bool:
        raise WireError(f"{key}: must be true or false, got {type(value).__name__}")
    return value


def _step(msg: dict[str, Any], last: int, expected: int, *, ahead: int = 0) -> int:
    k = _int(msg, "k", 0, last)
    if k < expected:
        raise StaleStepError(f"stale: step {k}, expected {expected}", k)
    if k > expected + ahead:
        raise WireError(f"ahead: step {k}, expected {expected}")
    return k


def _finite(values: np.ndarray, name: str) -> None:
    if not np.isfinite(values).all():
        raise WireError(f"{name}: must be finite")


_MIN, _MAX = np.minimum.reduce, np.maximum.reduce  # without ndarray.min's Python wrapper


def _check_plan(plan: np.ndarray, limits: Limits, name: str) -> None:
    """[v, omega] entries (..., 2) inside [0, V_max] x [-Omega_max, Omega_max]."""
    lower, upper = limits.plan_bounds
    if plan.size == 0:
        return
    pairs = plan.reshape(-1, 2)
    low, high = _MIN(pairs, axis=0), _MAX(pairs, axis=0)  # NaN propagates, and fails below
    if lower[0] <= low[0] and high[0] <= upper[0] and lower[1] <= low[1] and high[1] <= upper[1]:
        return
    _finite(plan, name)
    if ((plan[..., 0] < lower[0]) | (plan[..., 0] > upper[0])).any():
        raise WireError(f"{name}: speed outside [0, {limits.v_max_mps}]")
    raise WireError(f"{name}: turn rate outside +-{limits.omega_max_radps}")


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


# ---------------------------------------------------------------------------------------------
# Dropping bad payloads


class DropCounter:
    """Payloads one process dropped, counted per source. A bad one is logged once per source; a
    stale one (of a step the receiver has left) is only counted: in realtime every step ends
    with neighbours' messages in flight, and a resumed process sends a few."""

    def __init__(self, logger: logging.Logger) -> None:
        self.logger = logger
        self.total = 0
        self.bad = 0  # of total, those not merely stale
        self.by_source: dict[str, int] = {}
        self._logged: set[str] = set()

    def drop(self, source: str, error: WireError) -> None:
        self.total += 1
        self.by_source[source] = self.by_source.get(source, 0) + 1
        if isinstance(error, StaleStepError):
            return
        self.bad += 1
        if source not in self._logged:
            self._logged.add(source)
            self.logger.warning(
                "dropped a bad payload on %s: %s (further ones from it counted silently)",
                source,
                error,
            )

    def summary(self) -> str:
        parts = ", ".join(f"{source}: {n}" for source, n in sorted(self.by_source.items()))
        return (
            f"dropped {self.bad} bad and {self.total - self.bad} stale payloads ({parts or 'none'})"
        )
