"""The messages of a run (state, best, report, telemetry, scenario) and their validation.

Keys are built in world.runtime.keys, the map and array encoding and the shared checks live
in world.runtime.codec. Decoding is validation: a payload is size-capped before msgpack sees
it, then every field is checked for type, shape, finiteness, bounds, sender (it must match the
key the payload came on) and step/number (stale or ahead of the receiver's window). Anything
wrong raises WireError; receivers count it in a DropCounter and carry on.
"""

from __future__ import annotations

import functools
import math
import struct
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from world.model.scenario import Scenario
from world.model.steps import (
    LIVE_FIELDS,
    REPORTED_FIELDS,
    StepField,
    StepReport,
    field_shape,
)
from world.runtime.codec import (
    DTYPES,
    SCHEMA_VERSION,
    Payload,
    StaleStepError,
    WireError,
    check_finite,
    check_sender,
    open_map,
    pack_array,
    pack_message,
    payload_bytes,
    read_bool,
    read_float,
    read_int,
    read_step,
    refuse_ext,
    unpack_array,
)

WORLD = "world"  # the sender of states, telemetry and the scenario

# Plans and inputs may exceed the box by round-off (an optimiser's bound handling), never more.
BOUND_TOLERANCE = 1e-9
# |x|, |y| beyond this are not a robot on a floor: garbage.
MAX_POSITION_M = 1e6
# Longest cost history a report may carry (the SQP baseline need not run L generations).
MAX_HISTORY = 4096
MAX_SCENARIO_BYTES = 1 << 20
_HEADER_BYTES = 512  # msgpack map keys, scalars and array headers of any message, generously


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
    states go out one by one, the last well after the first with many robots); the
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
    return pack_message(msg)


def decode_state(
    payload: Payload, *, robot: int, limits: Limits, step: int, later: bool = False
) -> StateMessage:
    """The state on robot `robot`'s key, which must be for `step` (0..K; K ends the run), or
    for any step from `step` on if `later` (a robot catching up after a freeze)."""
    msg = open_map(
        payload,
        "state",
        ("k", "sender", "robot", "state"),
        limits.max_bytes("state"),
        optional=("roster", "since_tick_s"),
    )
    check_sender(msg, WORLD)
    if read_int(msg, "robot", 0, limits.robots - 1) != robot:
        raise WireError(f"robot {msg['robot']} on the key of robot {robot}")
    k = read_step(msg, limits.steps, step, ahead=limits.steps if later else 0)
    roster = None
    if "roster" in msg:
        roster = unpack_array(msg["roster"], "roster", "|b1", (limits.robots,))
    state = unpack_array(msg["state"], "state", "<f8", (3,))
    check_finite(state, "state")
    if np.abs(state[:2]).max() > MAX_POSITION_M or abs(state[2]) > MAX_POSITION_M:
        raise WireError(f"state: out of bounds, got {state.tolist()}")
    # Finite and >= -MAX_LEAD_IN_S; no upper cap: a world far behind its schedule is still the
    # world.
    since_tick_s = read_float(msg, "since_tick_s", -MAX_LEAD_IN_S) if "since_tick_s" in msg else 0.0
    return StateMessage(k, robot, state, roster, since_tick_s)


def encode_best(k: int, number: int, robot: int, plan: np.ndarray) -> bytes:
    return pack_message(
        {"kind": "best", "k": k, "l": number, "sender": robot, "plan": pack_array(plan)}
    )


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
    msg = open_map(payload, "best", ("k", "l", "sender", "plan"), limits.max_bytes("best"))
    check_sender(msg, robot)
    k = read_step(msg, limits.steps - 1, step, ahead=ahead)
    number = read_int(msg, "l", 0, limits.generations)
    if number not in numbers:
        when = "stale" if number < numbers.start else "ahead"
        raise WireError(
            f"{when}: exchange number {number}, expected {numbers.start}..{numbers.stop - 1}"
        )
    plan = unpack_array(msg["plan"], "plan", "<f8", (limits.horizon_steps, 2))
    check_plan(plan, limits, "plan")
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
    data = payload if isinstance(payload, bytes) else payload_bytes(payload)
    try:
        msg = msgpack.unpackb(data, raw=False, strict_map_key=True, ext_hook=refuse_ext)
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
    plan = np.frombuffer(bytearray(raw), dtype=DTYPES["<f8"]).reshape(shape)
    return BestMessage(k, number, robot, plan)


class BestWire:
    """encode_best and decode_best for one run's bests, with the bytes that only the step and
    the sender fix built once per step, not in every round.

    encode(k, l, robot, plan) gives encode_best's bytes. decode first matches a payload
    against those bytes (what encode_best writes for that sender and an accepted step), reads
    the number and the plan from their places and checks them as `_canonical_best` does; such
    a best of the step just left is refused as stale as decode_best refuses it (in real time
    neighbours still refining it send many); anything else goes to decode_best, so what is
    accepted, and every refusal's reason, stay decode_best's.
    """

    def __init__(self, limits: Limits) -> None:
        self.limits = limits
        packer = msgpack.Packer(use_bin_type=True)
        self._pack = packer.pack
        layout = limits.plan_layout[0]
        self._data_header = packer.pack(bytes(layout.size))[: -layout.size]
        # The speeds and the turn rates of a plan's bytes, each read without the other.
        n = limits.horizon_steps
        self._speeds, self._turns = struct.Struct("<" + "d8x" * n), struct.Struct("<" + "8xd" * n)
        self._heads: dict[int, bytes] = {}  # step -> the bytes before the number
        self._tails: dict[int, bytes] = {}  # sender -> the bytes between number and data

    def _head(self, k: int) -> bytes:
        head = self._heads.get(k)
        if head is None:
            if len(self._heads) > 4:  # the current step and the next are the ones asked for
                self._heads.clear()
            pack = self._pack
            head = self._heads[k] = b"".join(
                (b"\x86", pack("v"), pack(SCHEMA_VERSION), pack("kind"), pack("best")),
            ) + b"".join((pack("k"), pack(k), pack("l")))
        return head

    def _tail(self, robot: int) -> bytes:
        tail = self._tails.get(robot)
        if tail is None:
            pack, n = self._pack, self.limits.horizon_steps
            tail = self._tails[robot] = b"".join(
                (pack("sender"), pack(robot), pack("plan"), b"\x83", pack("dtype"), pack("<f8"))
            ) + b"".join((pack("shape"), pack([n, 2]), pack("data"), self._data_header))
        return tail

    def encode(self, k: int, number: int, robot: int, plan: np.ndarray) -> bytes:
        """encode_best(k, number, robot, plan), byte for byte."""
        if not (plan.dtype == DTYPES["<f8"] and plan.flags.c_contiguous):
            return encode_best(k, number, robot, plan)
        return b"".join((self._head(k), self._pack(number), self._tail(robot), plan.tobytes()))

    def decode(
        self, payload: Payload, *, robot: int, step: int, numbers: range, ahead: int = 0
    ) -> BestMessage:
        """decode_best(payload, ...) with this run's limits; the same result or WireError."""
        limits = self.limits
        best = None
        if len(payload) <= limits.max_bytes("best"):
            data = payload if isinstance(payload, bytes) else payload_bytes(payload)
            best = self._matched(data, robot, step, numbers, ahead)
            if best is None:
                self._refuse_step_before(data, robot, step)
                payload = data
        if best is not None:
            return best
        return decode_best(
            payload, robot=robot, limits=limits, step=step, numbers=numbers, ahead=ahead
        )

    def _refuse_step_before(self, data: bytes, robot: int, step: int) -> None:
        """Raise decode_best's StaleStepError if `data` is encode_best's bytes for `robot` and
        step - 1: decode_best refuses those on their step before it reads the number or the
        plan, so neither needs a look beyond its form."""
        k = step - 1
        if k < 0:
            return
        head = self._head(k)
        if data.startswith(head) and self._number_and_plan(data, len(head), robot) is not None:
            raise StaleStepError(f"stale: step {k}, expected {step}", k)

    def _number_and_plan(self, data: bytes, at: int, robot: int) -> tuple[int, int] | None:
        """(the number, where the plan's bytes start) if `data` from `at` on is what
        encode_best writes after the step for `robot`, with a plan of the run's size; None for
        anything else."""
        if at >= len(data):
            return None
        number = data[at]
        if number < 0x80:  # a positive fixint: msgpack's form for 0..127
            at += 1
        elif number == 0xCC and at + 1 < len(data) and data[at + 1] >= 0x80:  # 128..255
            number = data[at + 1]
            at += 2
        else:
            return None
        tail = self._tail(robot)
        if not (
            data.startswith(tail, at)
            and len(data) == at + len(tail) + self.limits.plan_layout[0].size
        ):
            return None
        return number, at + len(tail)

    def _matched(
        self, data: bytes, robot: int, step: int, numbers: range, ahead: int
    ) -> BestMessage | None:
        """The best if `data` is encode_best's bytes for `robot` and a step in step..step +
        ahead, and its number and plan pass decode_best's checks; None for anything else."""
        limits = self.limits
        k = step
        head = self._head(k)
        while not data.startswith(head):
            k += 1
            if k > min(step + ahead, limits.steps - 1):
                return None
            head = self._head(k)
        found = self._number_and_plan(data, len(head), robot)
        if found is None:
            return None
        number, at = found
        if not (number <= limits.generations and number in numbers):
            return None
        _, speed_box, turn_box = limits.plan_layout
        speeds, turns = self._speeds.unpack_from(data, at), self._turns.unpack_from(data, at)
        if not math.isfinite(sum(speeds) + sum(turns)):  # no NaN or inf: min and max are exact
            return None
        if not (
            speed_box[0] <= min(speeds)
            and max(speeds) <= speed_box[1]
            and turn_box[0] <= min(turns)
            and max(turns) <= turn_box[1]
        ):
            return None
        plan = np.frombuffer(bytearray(data[at:]), dtype=DTYPES["<f8"])
        return BestMessage(k, number, robot, plan.reshape(limits.horizon_steps, 2))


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
    return pack_message(msg)


def decode_report(payload: Payload, *, robot: int, limits: Limits, step: int) -> StepReport:
    """The report on robot `robot`'s input key, which must be for `step`."""
    msg = open_map(payload, "report", _REPORT_KEYS, limits.max_bytes("report"))
    check_sender(msg, robot)
    k = read_step(msg, limits.steps - 1, step)
    applied = unpack_array(msg["input"], "input", "<f8", (2,))
    check_plan(applied, limits, "input")
    plan = unpack_array(msg["plan"], "plan", "<f8", (limits.horizon_steps, 2))
    check_plan(plan, limits, "plan")
    return StepReport(
        k=k,
        robot=robot,
        input=applied,
        plan=plan,
        **{f.name: _unpack_value(f, msg, limits) for f in REPORTED_FIELDS},
        **{name: read_int(msg, name, 0, 1 << 62) for name in _REPORT_COUNTERS},
        final=read_bool(msg, "final"),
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
        return read_bool(msg, name)
    if field.dtype == "<i8":
        high = max(limits.generations, MAX_HISTORY) if field.high == "generations" else field.high
        return read_int(msg, name, int(field.low), int(high))
    return read_float(msg, name, field.low, allow_inf=field.allow_inf, allow_nan=field.allow_nan)


# ---------------------------------------------------------------------------------------------
# Checks of a message's values


_MIN, _MAX = np.minimum.reduce, np.maximum.reduce  # without ndarray.min's Python wrapper


def check_plan(plan: np.ndarray, limits: Limits, name: str) -> None:
    """[v, omega] entries (..., 2) inside [0, V_max] x [-Omega_max, Omega_max]."""
    lower, upper = limits.plan_bounds
    if plan.size == 0:
        return
    pairs = plan.reshape(-1, 2)
    low, high = _MIN(pairs, axis=0), _MAX(pairs, axis=0)  # NaN propagates, and fails below
    if lower[0] <= low[0] and high[0] <= upper[0] and lower[1] <= low[1] and high[1] <= upper[1]:
        return
    check_finite(plan, name)
    if ((plan[..., 0] < lower[0]) | (plan[..., 0] > upper[0])).any():
        raise WireError(f"{name}: speed outside [0, {limits.v_max_mps}]")
    raise WireError(f"{name}: turn rate outside +-{limits.omega_max_radps}")
