"""The wire protocol: keys, exact round trips, and every kind of bad payload rejected by name."""

from __future__ import annotations

import json
import logging
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from helpers import free_port

from world.model.scenario_file import scenario_from_dict
from world.model.steps import StepTelemetry
from world.runtime.codec import SCHEMA_VERSION, DropCounter, StaleStepError, WireError, pack_array
from world.runtime.keys import DEFAULT_PREFIX, KeySpace, check_run_id, new_run_id
from world.runtime.options import RunOptions
from world.runtime.served import decode_scenario, decode_served_run, encode_scenario
from world.runtime.session import (
    check_endpoint,
    check_link_endpoint,
    session_config,
    unix_socket_endpoint,
)
from world.runtime.telemetry import _TELEMETRY_ARRAYS, decode_telemetry, encode_telemetry
from world.runtime.wire import (
    Limits,
    StepReport,
    _canonical_best,
    _checked_best,
    decode_best,
    decode_report,
    decode_state,
    encode_best,
    encode_report,
    encode_state,
)

SCENARIO = scenario_from_dict(
    {
        "run": {"duration_s": 1.0},
        "ccpso": {"particles": 4, "generations": 3},
        "robots": {"initial": [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]]},
    }
)
LIMITS = Limits.of(SCENARIO)  # 3 robots, N = 10, L = 3, K = 5 steps
N = LIMITS.horizon_steps


def plan(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack([rng.uniform(0, 0.5, N), rng.uniform(-1.5, 1.5, N)], axis=-1)


def report(**changes: object) -> StepReport:
    fields: dict[str, object] = {
        "k": 2,
        "robot": 1,
        "input": plan()[0],
        "plan": plan(),
        "repaired": True,
        "terminal_residual": 1e-17,
        "opening_residual": 0.25,
        "generations": 3,
        "cost": 0.125,
        "nash_gap": np.nan,
        "cost_history": np.array([0.5, 0.25, np.nan]),
        "compute_s": 0.001,
    }
    fields.update(changes)
    return StepReport(**fields)  # type: ignore[arg-type]


def raw(**fields: object) -> bytes:
    """A payload built by hand, to break one field at a time."""
    return msgpack.packb(fields, use_bin_type=True)


def state_fields(**changes: object) -> dict[str, object]:
    fields: dict[str, object] = {
        "v": SCHEMA_VERSION,
        "kind": "state",
        "k": 2,
        "sender": "world",
        "robot": 1,
        "state": pack_array(np.array([0.5, -3.0, 1.5])),
    }
    fields.update(changes)
    return fields


def best_fields(**changes: object) -> dict[str, object]:
    fields: dict[str, object] = {
        "v": SCHEMA_VERSION,
        "kind": "best",
        "k": 2,
        "l": 1,
        "sender": 1,
        "plan": pack_array(plan()),
    }
    fields.update(changes)
    return fields


# ---------------------------------------------------------------------------------------------
# Keys


def test_keys_of_a_run_live_under_prefix_and_run_id() -> None:
    keys = KeySpace("run-1")
    root = f"{DEFAULT_PREFIX}/run-1"
    assert f"ccmpc/v{SCHEMA_VERSION}" == DEFAULT_PREFIX
    assert keys.state(3) == f"{root}/robot/3/state"
    assert keys.best(3) == f"{root}/robot/3/best"
    assert keys.report(3) == f"{root}/robot/3/input"
    assert keys.telemetry() == f"{root}/telemetry"
    assert keys.scenario() == f"{root}/scenario"
    assert keys.parse_presence(keys.alive_world()) == ("alive", None)
    assert keys.parse_presence(keys.alive_robot(4)) == ("alive", 4)
    assert keys.parse_presence(keys.ready_robot(0)) == ("ready", 0)
    assert keys.parse_presence(keys.alive_viz()) == ("viz", None)
    assert keys.parse_presence(keys.alive_launcher()) == ("launcher", None)
    assert keys.parse_presence(KeySpace("run-2").alive_world()) is None
    assert keys.parse_presence(f"{root}/alive/robot/x") is None


@pytest.mark.parametrize("run_id", ["", "a/b", "a*", "$x", "a b", "x" * 65, "r?"])
def test_bad_run_ids_are_refused(run_id: str) -> None:
    with pytest.raises(WireError, match="run id"):
        check_run_id(run_id)


def test_new_run_ids_are_valid_and_distinct() -> None:
    ids = {new_run_id() for _ in range(50)}
    assert len(ids) == 50
    for run_id in ids:
        check_run_id(run_id)


# ---------------------------------------------------------------------------------------------
# Round trips


def test_state_round_trip_is_exact() -> None:
    state = np.array([0.1, -1 / 3, np.pi * 7])
    msg = decode_state(encode_state(4, 2, state), robot=2, limits=LIMITS, step=4)
    assert (msg.k, msg.robot) == (4, 2)
    assert msg.state.dtype == np.float64
    assert msg.state.tobytes() == state.tobytes()
    assert msg.since_tick_s == 0.0  # lockstep: no tick
    timed = encode_state(4, 2, state, since_tick_s=0.0375)
    assert decode_state(timed, robot=2, limits=LIMITS, step=4).since_tick_s == 0.0375
    early = encode_state(0, 2, state, since_tick_s=-0.2)  # step 0, a lead-in before its tick
    assert decode_state(early, robot=2, limits=LIMITS, step=0).since_tick_s == -0.2


def test_best_round_trip_is_exact() -> None:
    p = plan(3)
    msg = decode_best(encode_best(1, 2, 0, p), robot=0, limits=LIMITS, step=1, numbers=range(2, 4))
    assert (msg.k, msg.number, msg.robot) == (1, 2, 0)
    assert msg.plan.tobytes() == p.tobytes()


def test_report_round_trip_is_exact_nan_included() -> None:
    sent = report()
    got = decode_report(encode_report(sent), robot=1, limits=LIMITS, step=2)
    assert got.plan.tobytes() == sent.plan.tobytes()
    assert got.input.tobytes() == sent.input.tobytes()
    assert got.cost_history.tobytes() == sent.cost_history.tobytes()  # NaN bits too
    for name in ("k", "robot", "repaired", "terminal_residual", "opening_residual"):
        assert getattr(got, name) == getattr(sent, name)
    assert (got.generations, got.cost, got.compute_s) == (3, 0.125, 0.001)
    assert np.isnan(got.nash_gap)
    assert (got.deadline_met, got.stale_bests, got.dropped_messages) == (True, 0, 0)
    assert got.final is True
    first = decode_report(encode_report(report(final=False)), robot=1, limits=LIMITS, step=2)
    assert first.final is False


def test_telemetry_round_trip_keeps_values_and_dtypes() -> None:
    m, gens = LIMITS.robots, LIMITS.generations
    rng = np.random.default_rng(1)
    sent = StepTelemetry(
        k=3,
        t_s=0.6000000000000001,
        states=rng.normal(size=(m, 3)),
        inputs=np.stack([plan(j)[0] for j in range(m)]),
        plans=np.stack([plan(j) for j in range(m)]),
        repaired=np.array([True, False, True]),
        terminal_residual=rng.uniform(size=m),
        opening_residual=rng.uniform(size=m),
        generations=np.array([3, 3, 2]),
        cost_history=np.where(rng.uniform(size=(m, gens)) < 0.3, np.nan, 1.0),
        deadline_met=np.array([True, True, False]),
        input_missing=np.array([False, False, True]),
        stale_bests=np.array([0, 4, 1]),
        refined=np.array([False, True, True]),
        compute_s=rng.uniform(size=m),
        nash_gap=np.array([np.nan, 0.0, 1e-9]),
        input_change_v_mps=rng.uniform(size=m),
        input_change_omega_radps=rng.uniform(size=m),
    )
    payload = encode_telemetry(sent)
    for got in (decode_telemetry(payload, limits=LIMITS), decode_telemetry(payload)):
        assert (got.k, got.t_s) == (sent.k, sent.t_s)
        for name in _TELEMETRY_ARRAYS:
            want, have = getattr(sent, name), getattr(got, name)
            assert have.dtype == np.asarray(want).dtype or have.dtype == np.int64
            assert have.shape == want.shape
            assert np.array_equal(have, want, equal_nan=True)


def test_scenario_round_trip() -> None:
    got = decode_scenario(encode_scenario(SCENARIO, "r1"), run_id="r1")
    assert got == SCENARIO
    with pytest.raises(WireError, match="run_id"):
        decode_scenario(encode_scenario(SCENARIO, "r1"), run_id="r2")


def test_the_run_options_travel_with_the_scenario_and_are_checked() -> None:
    options = RunOptions(mode="realtime", lead_in_s=0.5, max_lag=2, refine=False)
    served = decode_served_run(
        encode_scenario(SCENARIO, "r1", options.to_wire(), running=True), run_id="r1"
    )
    assert served.scenario == SCENARIO and served.running is True
    assert RunOptions.from_wire(served.options) == options
    assert decode_served_run(encode_scenario(SCENARIO, "r1"), run_id="r1").options is None
    bad = {**options.to_wire(), "margin_s": float("nan")}
    with pytest.raises(WireError, match="--margin"):
        RunOptions.from_wire(bad)
    with pytest.raises(WireError, match="options"):
        RunOptions.from_wire({**options.to_wire(), "extra": 1})
    with pytest.raises(WireError, match="max-lag: only with --mode realtime"):
        RunOptions.from_wire({**RunOptions().to_wire(), "max_lag": 3})


# ---------------------------------------------------------------------------------------------
# Bad payloads: each is refused, for the reason given


BAD_STATES: list[tuple[str, bytes, str]] = [
    ("random bytes", bytes(range(7, 250, 3)), "msgpack|map|schema"),
    ("truncated", encode_state(2, 1, np.zeros(3))[:-5], "not msgpack"),
    ("not a map", msgpack.packb([1, 2, 3]), "must be a map"),
    ("schema version 2", raw(**state_fields(v=2)), "schema version 2"),
    ("version as bool", raw(**state_fields(v=True)), "schema version"),
    ("wrong kind", raw(**state_fields(kind="best")), "kind 'best'"),
    ("missing field", raw(**{k: v for k, v in state_fields().items() if k != "robot"}), "missing"),
    ("extra field", raw(**state_fields(extra=1)), "unknown fields"),
    ("sender a robot", raw(**state_fields(sender=0)), "sender 0"),
    ("another robot", raw(**state_fields(robot=2)), "robot 2 on the key of robot 1"),
    ("stale step", raw(**state_fields(k=1)), "stale: step 1"),
    ("step ahead", raw(**state_fields(k=3)), "ahead: step 3"),
    ("step out of range", raw(**state_fields(k=99)), r"k: must be in \[0, 5\]"),
    ("step as float", raw(**state_fields(k=2.0)), "k: must be an integer"),
    ("step as bool", raw(**state_fields(k=True)), "k: must be an integer"),
    ("wrong shape", raw(**state_fields(state=pack_array(np.zeros(4)))), "shape must be"),
    ("wrong dtype", raw(**state_fields(state=pack_array(np.zeros(3, int)))), "dtype"),
    (
        "short data",
        raw(**state_fields(state={"dtype": "<f8", "shape": [3], "data": bytes(16)})),
        "do not fill",
    ),
    (
        "big-endian",
        raw(**state_fields(state={"dtype": ">f8", "shape": [3], "data": bytes(24)})),
        "dtype",
    ),
    ("NaN", raw(**state_fields(state=pack_array(np.array([0, np.nan, 0])))), "finite"),
    ("inf", raw(**state_fields(state=pack_array(np.array([0, 0, np.inf])))), "finite"),
    ("far away", raw(**state_fields(state=pack_array(np.array([1e9, 0, 0])))), "out of bounds"),
    ("huge array", raw(**state_fields(state=pack_array(np.zeros(100_000)))), "exceeds"),
    ("lead-in too long", raw(**state_fields(since_tick_s=-10.5)), "since_tick_s"),
    ("since tick NaN", raw(**state_fields(since_tick_s=float("nan"))), "since_tick_s"),
    ("since tick inf", raw(**state_fields(since_tick_s=float("inf"))), "since_tick_s"),
    ("since tick as int", raw(**state_fields(since_tick_s=0)), "since_tick_s: must be a float"),
    ("ext type", msgpack.packb({"v": msgpack.ExtType(5, b"x")}), "extension|msgpack"),
]


@pytest.mark.parametrize(("case", "payload", "reason"), BAD_STATES, ids=[c[0] for c in BAD_STATES])
def test_bad_states_are_refused(case: str, payload: bytes, reason: str) -> None:
    with pytest.raises(WireError, match=reason):
        decode_state(payload, robot=1, limits=LIMITS, step=2)


def test_a_good_state_passes_the_same_checks() -> None:
    decode_state(raw(**state_fields()), robot=1, limits=LIMITS, step=2)


BAD_BESTS: list[tuple[str, bytes, str]] = [
    ("another robot's id", raw(**best_fields(sender=2)), "sender 2 on the key of 1"),
    ("sender as string", raw(**best_fields(sender="1")), "sender '1'"),
    ("stale number", raw(**best_fields(l=0)), "stale: exchange number 0"),
    ("number ahead", raw(**best_fields(l=3)), "ahead: exchange number 3"),
    ("number beyond L", raw(**best_fields(l=4)), r"l: must be in \[0, 3\]"),
    ("stale step", raw(**best_fields(k=0)), "stale: step 0"),
    ("wrong shape", raw(**best_fields(plan=pack_array(np.zeros((N + 1, 2))))), "shape"),
    ("transposed", raw(**best_fields(plan=pack_array(np.zeros((2, N))))), "shape"),
    ("speed too high", raw(**best_fields(plan=pack_array(plan() + np.array([1.0, 0.0])))), "speed"),
    ("reversing", raw(**best_fields(plan=pack_array(plan() - np.array([1.0, 0.0])))), "speed"),
    ("turn too fast", raw(**best_fields(plan=pack_array(plan() * [1, 10]))), "turn rate"),
    ("NaN", raw(**best_fields(plan=pack_array(plan() * np.nan))), "finite"),
    ("huge", raw(**best_fields(plan=pack_array(np.zeros((50_000, 2))))), "exceeds"),
]


@pytest.mark.parametrize(("case", "payload", "reason"), BAD_BESTS, ids=[c[0] for c in BAD_BESTS])
def test_bad_bests_are_refused(case: str, payload: bytes, reason: str) -> None:
    with pytest.raises(WireError, match=reason):
        decode_best(payload, robot=1, limits=LIMITS, step=2, numbers=range(1, 3))


def test_a_good_best_passes_the_same_checks() -> None:
    decode_best(raw(**best_fields()), robot=1, limits=LIMITS, step=2, numbers=range(1, 3))


def _array(dtype: object = "<f8", shape: object = (N, 2), data: object = None) -> dict:
    return {"dtype": dtype, "shape": shape, "data": plan().tobytes() if data is None else data}


def _with(values: np.ndarray, row: int, column: int, value: float) -> np.ndarray:
    values[row, column] = value
    return values


# Payloads the full checks refuse that a hurried decoder could let through: a bool or a float
# where an int goes, a value just outside the box's tolerance, inf, odd map sizes.
LOOKALIKE_BESTS: list[tuple[str, bytes]] = [
    ("version as bool", raw(**best_fields(v=True))),
    ("step as float", raw(**best_fields(k=2.0))),
    ("step as bool", raw(**best_fields(k=True))),
    ("number as bool", raw(**best_fields(l=True))),
    ("sender as bool", raw(**best_fields(sender=True))),
    ("sender as float", raw(**best_fields(sender=1.0))),
    ("shape of floats", raw(**best_fields(plan=_array(shape=[float(N), 2.0])))),
    ("length as float", raw(**best_fields(plan=_array(shape=[float(N), 2])))),
    ("one NaN speed", raw(**best_fields(plan=pack_array(_with(plan(), 3, 0, np.nan))))),
    ("one NaN turn", raw(**best_fields(plan=pack_array(_with(plan(), N - 1, 1, np.nan))))),
    ("shape as a map", raw(**best_fields(plan=_array(shape={"0": N})))),
    ("big-endian", raw(**best_fields(plan=_array(dtype=">f8")))),
    ("short data", raw(**best_fields(plan=_array(data=bytes(16 * N - 8))))),
    ("data as a string", raw(**best_fields(plan=_array(data="x" * 16 * N)))),
    ("array with an extra key", raw(**best_fields(plan={**_array(), "x": 1}))),
    ("extra field", raw(**best_fields(extra=1))),
    ("missing field", raw(**{k: v for k, v in best_fields().items() if k != "l"})),
    ("field renamed", raw(**{("n" if k == "l" else k): v for k, v in best_fields().items()})),
    ("inf", raw(**best_fields(plan=pack_array(plan() * [np.inf, 1])))),
    ("-inf turn", raw(**best_fields(plan=pack_array(plan() * [1, -np.inf])))),
    ("a speed past the tolerance", raw(**best_fields(plan=pack_array(plan() * 0 - 2e-9)))),
    ("not msgpack", b"\xc1" * 40),
    ("ext type", msgpack.packb({"v": msgpack.ExtType(5, b"x")})),
    *((f"bad: {case}", payload) for case, payload, _ in BAD_BESTS),
]


@pytest.mark.parametrize(("case", "payload"), LOOKALIKE_BESTS, ids=[c[0] for c in LOOKALIKE_BESTS])
def test_the_short_path_of_a_best_declines_what_the_full_checks_refuse(
    case: str, payload: bytes
) -> None:
    args = (payload, 1, LIMITS, 2, range(1, 3), 0)
    with pytest.raises(WireError):
        _checked_best(*args)
    assert _canonical_best(*args) is None
    with pytest.raises(WireError):
        decode_best(payload, robot=1, limits=LIMITS, step=2, numbers=range(1, 3))


def test_the_short_path_of_a_best_gives_what_the_full_checks_give() -> None:
    lower, upper = LIMITS.plan_bounds
    edges = [
        np.tile(lower, (N, 1)),  # every entry on the tolerance's edge of the box
        np.tile(upper, (N, 1)),
        np.zeros((N, 2)),
        *(plan(seed) for seed in range(20)),
    ]
    for sent in edges:
        for k, number, ahead in ((2, 1, 0), (3, 2, 1)):
            payload = encode_best(k, number, 1, sent)
            args = (payload, 1, LIMITS, 2, range(1, 3), ahead)
            short, full = _canonical_best(*args), _checked_best(*args)
            assert short is not None
            assert (short.k, short.number, short.robot) == (full.k, full.number, full.robot)
            assert np.array_equal(short.plan, full.plan) and np.array_equal(short.plan, sent)
            assert short.plan.flags.writeable and short.plan.dtype == full.plan.dtype


BAD_REPORTS: list[tuple[str, StepReport, str]] = [
    ("another robot's id", report(robot=0), "sender 0 on the key of 1"),
    ("stale", report(k=1), "stale: step 1"),
    ("input out of bounds", report(input=np.array([0.7, 0.0])), "input: speed"),
    ("input NaN", report(input=np.array([np.nan, 0.0])), "input: must be finite"),
    ("plan out of bounds", report(plan=plan() * [1, 5]), "plan: turn rate"),
    ("plan wrong shape", report(plan=plan()[:5]), "plan: shape"),
    ("negative cost", report(cost=-1.0), "cost: must be"),
    ("NaN cost", report(cost=np.nan), "cost: must be"),
    ("negative Nash gap", report(nash_gap=-1e-3), "nash_gap: must be"),
    ("inf Nash gap", report(nash_gap=np.inf), "nash_gap: must be"),
    ("negative history", report(cost_history=np.array([-1.0])), "cost_history"),
    ("inf residual", report(terminal_residual=np.inf), "terminal_residual"),
    ("history too long", report(cost_history=np.zeros(5000)), "exceeds|shape"),
    ("negative generations", report(generations=-1), "generations"),
]


@pytest.mark.parametrize(("case", "sent", "reason"), BAD_REPORTS, ids=[c[0] for c in BAD_REPORTS])
def test_bad_reports_are_refused(case: str, sent: StepReport, reason: str) -> None:
    with pytest.raises(WireError, match=reason):
        decode_report(encode_report(sent), robot=1, limits=LIMITS, step=2)


def test_report_with_a_bool_where_a_number_goes_is_refused() -> None:
    fields = msgpack.unpackb(encode_report(report()))
    fields["generations"] = True
    with pytest.raises(WireError, match="generations: must be an integer"):
        decode_report(raw(**fields), robot=1, limits=LIMITS, step=2)
    fields = msgpack.unpackb(encode_report(report()))
    fields["repaired"] = 1
    with pytest.raises(WireError, match="repaired: must be true or false"):
        decode_report(raw(**fields), robot=1, limits=LIMITS, step=2)
    fields = msgpack.unpackb(encode_report(report()))
    fields["final"] = 0
    with pytest.raises(WireError, match="final: must be true or false"):
        decode_report(raw(**fields), robot=1, limits=LIMITS, step=2)


def test_size_cap_applies_before_decoding() -> None:
    cap = LIMITS.max_bytes("best")
    with pytest.raises(WireError, match="exceeds"):
        decode_best(b"\xc1" * (cap + 1), robot=1, limits=LIMITS, step=2, numbers=range(1, 3))
    with pytest.raises(WireError, match="not msgpack"):  # 0xc1 is never valid msgpack
        decode_best(b"\xc1" * cap, robot=1, limits=LIMITS, step=2, numbers=range(1, 3))


def test_bools_must_be_zero_or_one_bytes() -> None:
    payload = msgpack.unpackb(encode_telemetry(_telemetry()))
    payload["repaired"]["data"] = bytes([2, 0, 1])
    with pytest.raises(WireError, match="booleans"):
        decode_telemetry(raw(**payload), limits=LIMITS)


def test_telemetry_with_inconsistent_shapes_is_refused() -> None:
    payload = msgpack.unpackb(encode_telemetry(_telemetry()))
    payload["inputs"] = pack_array(np.zeros((2, 2)))
    with pytest.raises(WireError, match="inputs: shape"):
        decode_telemetry(raw(**payload))


def _telemetry() -> StepTelemetry:
    m = LIMITS.robots
    return StepTelemetry(
        k=0,
        t_s=0.0,
        states=np.zeros((m, 3)),
        inputs=np.zeros((m, 2)),
        plans=np.zeros((m, N, 2)),
        repaired=np.zeros(m, bool),
        terminal_residual=np.zeros(m),
        opening_residual=np.zeros(m),
        generations=np.zeros(m, np.int64),
        cost_history=np.zeros((m, LIMITS.generations)),
        deadline_met=np.ones(m, bool),
        input_missing=np.zeros(m, bool),
        stale_bests=np.zeros(m, np.int64),
        refined=np.zeros(m, bool),
        compute_s=np.zeros(m),
        nash_gap=np.full(m, np.nan),
        input_change_v_mps=np.zeros(m),
        input_change_omega_radps=np.zeros(m),
    )


# ---------------------------------------------------------------------------------------------
# Session configs


def test_peer_config_is_loopback_with_multicast_off() -> None:
    config = session_config(mode="peer", connect=["tcp/127.0.0.1:7447"])
    assert json.loads(config.get_json("mode")) == "peer"
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]


def test_client_and_router_configs() -> None:
    client = session_config(mode="client", connect=["tcp/10.0.0.2:7447"], connect_timeout_s=3)
    assert json.loads(client.get_json("mode")) == "client"
    assert json.loads(client.get_json("connect/timeout_ms")) == 3000
    router = session_config(mode="router", listen=["tcp/0.0.0.0:7447"], lease_s=2)
    assert json.loads(router.get_json("mode")) == "router"
    assert json.loads(router.get_json("transport/link/tx/lease")) == 2000
    assert json.loads(router.get_json("scouting/multicast/enabled")) is False


@pytest.mark.parametrize(
    ("kwargs", "reason"),
    [
        ({"mode": "mesh"}, "mode: must be one of"),
        ({"mode": "client"}, "client mode"),
        ({"mode": "client", "connect": ["tcp/1.2.3.4:1"], "listen": ["tcp/1.2.3.4:2"]}, "client"),
        ({"mode": "router"}, "router mode"),
    ],
)
def test_bad_session_configs_are_refused(kwargs: dict[str, object], reason: str) -> None:
    with pytest.raises(WireError, match=reason):
        session_config(**kwargs)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "endpoint", ["127.0.0.1:7447", "tcp/127.0.0.1", "tcp/127.0.0.1:99999", "tcp//:1", ""]
)
def test_bad_endpoints_are_refused(endpoint: str) -> None:
    with pytest.raises(WireError, match="endpoint"):
        check_endpoint(endpoint)


def test_good_endpoints_pass() -> None:
    for endpoint in ("tcp/127.0.0.1:7447", "tcp/[::1]:0", "udp/host-a.local:7448"):
        assert check_endpoint(endpoint) == endpoint


@pytest.mark.parametrize(
    "endpoint",
    [
        "unixsock-stream/relative.sock",
        "unixsock-stream/",
        "unixsock-stream//a\0b",
        "unixsock-stream/" + "/a" * 60,
    ],
)
def test_bad_unix_sockets_are_refused(endpoint: str) -> None:
    with pytest.raises(WireError, match="Unix socket"):
        check_link_endpoint(endpoint)
    with pytest.raises(WireError, match="endpoint"):
        check_endpoint(endpoint)  # where a host and port are needed (a router, --connect)


def test_a_session_may_listen_and_connect_on_unix_sockets(tmp_path: Path) -> None:
    socket = unix_socket_endpoint(tmp_path, "robot-0")
    assert socket == f"unixsock-stream/{tmp_path.resolve()}/robot-0.sock"
    assert check_link_endpoint("tcp/127.0.0.1:7447") == "tcp/127.0.0.1:7447"
    config = session_config(mode="peer", listen=[socket], connect=[socket])
    assert json.loads(config.get_json("listen/endpoints")) == [socket]
    assert json.loads(config.get_json("connect/endpoints")) == [socket]
    assert unix_socket_endpoint(tmp_path / ("x" * 100), "robot-0") is None  # past sun_path


@pytest.mark.parametrize("gossip", [False, True])
def test_a_peer_without_gossip_links_only_to_the_peers_it_names(
    tmp_path: Path, gossip: bool
) -> None:
    """The launcher's loopback mesh: every agent names the world and its neighbours. Without
    gossip, c (which names only the hub) never links to a and b; with it, it links to both."""
    hub = f"tcp/127.0.0.1:{free_port()}"
    a, b, c = (unix_socket_endpoint(tmp_path, name) for name in "abc")
    configs = [
        session_config(listen=[hub], gossip=gossip),
        session_config(listen=[a], connect=[hub], gossip=gossip),
        session_config(listen=[b], connect=[hub, a], gossip=gossip),
        session_config(listen=[c], connect=[hub], gossip=gossip),
    ]
    sessions = []
    try:
        for config in configs:
            sessions.append(zenoh.open(config))
        expected = [3, 3, 3, 3] if gossip else [3, 2, 2, 1]
        linked = lambda: [len(list(s.info.peers_zid())) for s in sessions]  # noqa: E731
        deadline = time.perf_counter() + 10.0
        while linked() != expected and time.perf_counter() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)  # and no more links come
        assert linked() == expected
    finally:
        for session in sessions:
            session.close()


def test_stale_payloads_are_counted_and_bad_ones_logged_once_per_source(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """In realtime every step ends with neighbours' bests in flight: those are counted, not
    warned about; a bad payload is warned about once per source, even after stale ones."""
    drops = DropCounter(logging.getLogger("drops"))
    with caplog.at_level(logging.WARNING, logger="drops"):
        for _ in range(3):
            drops.drop("a/best", StaleStepError("stale: step 0, expected 1", 0))
        assert not caplog.records
        drops.drop("a/best", WireError("plan: not finite"))
        drops.drop("a/best", WireError("plan: not finite"))
        drops.drop("b/best", WireError("k: not an int"))
    assert [r.getMessage().split(":")[0] for r in caplog.records] == [
        "dropped a bad payload on a/best",
        "dropped a bad payload on b/best",
    ]
    assert drops.total == 6 and drops.bad == 3
    assert drops.by_source == {"a/best": 5, "b/best": 1}
    assert drops.summary().startswith("dropped 3 bad and 3 stale payloads")


def imported_after(statement: str) -> set[str]:
    """Top-level packages loaded by `statement` in a fresh interpreter."""
    code = f"import sys; {statement}; print(sorted({{m.split('.')[0] for m in sys.modules}}))"
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    return set(json.loads(out.stdout.replace("'", '"')))


def test_world_processes_import_no_agents_and_the_math_no_zenoh() -> None:
    wired = imported_after(
        "import world.runtime.process, world.runtime.wire, world.runtime.session, world.router"
    )
    assert not wired & {"agents", "viz", "rerun"}
    math_only = imported_after(
        "import world.model.unicycle, world.model.plant, world.model.record, agents.mpc.solver"
    )
    assert "zenoh" not in math_only
