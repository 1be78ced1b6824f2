"""A rogue Zenoh client for tests: garbage on every key of a running run, then a JSON summary.

Run as `PYTHONPATH=. python tests/rogue_publisher.py --connect EP --run-id ID --scenario FILE.json`.
It waits until every robot is ready (so its puts reach every subscriber), then until the world's
telemetry shows step 1 done (so a message for step 0 is stale everywhere), publishes its
garbage with reliable, blocking puts, and prints {"sent": {key: count}, "sent_by_step": k}.
It stays until the world leaves, so that nothing it sent is lost in its own shutdown.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import queue
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zenoh

from world.model.scenario import Scenario
from world.model.scenario_file import scenario_from_json
from world.runtime.codec import SCHEMA_VERSION, pack_array
from world.runtime.keys import KeySpace
from world.runtime.session import Presence, session_config
from world.runtime.telemetry import decode_telemetry
from world.runtime.wire import StepReport, encode_best, encode_report, encode_state

HUGE = 40_000  # floats: far beyond every cap, small enough for a quick test


def garbage(kind: str, robot: int, scenario: Scenario, rng: np.random.Generator) -> list[bytes]:
    """Every kind of bad payload for a key of `kind` ("state", "best", "input") of `robot`."""
    n, m = scenario.mpc.horizon_steps, scenario.robot_count
    other = (robot + 1) % m
    plan = np.zeros((n, 2))
    if kind == "state":
        good = encode_state(0, robot, np.zeros(3))  # step 0: stale by now

        def make(**f: Any) -> bytes:
            base = {"v": SCHEMA_VERSION, "kind": "state", "k": 5, "sender": "world"}
            return msgpack.packb({**base, "robot": robot, "state": pack_array(np.zeros(3)), **f})

        variants = [
            make(state=pack_array(np.zeros(4))),
            make(state=pack_array(np.array([np.nan, 0, 0]))),
            make(state=pack_array(np.array([0, np.inf, 0]))),
            make(robot=other),
            make(sender=robot),
            make(state=pack_array(np.zeros(HUGE))),
            make(k=-1),
            make(k=True),
        ]
    elif kind == "best":
        good = encode_best(0, 0, robot, plan)

        def make(**f: Any) -> bytes:
            base = {"v": SCHEMA_VERSION, "kind": "best", "k": 0, "l": 0, "sender": robot}
            return msgpack.packb({**base, "plan": pack_array(plan), **f})

        variants = [
            make(plan=pack_array(np.zeros((n + 1, 2)))),
            make(plan=pack_array(plan + np.nan)),
            make(plan=pack_array(plan + np.array([0.0, np.inf]))),
            make(plan=pack_array(plan + np.array([5.0, 0.0]))),  # out of bounds
            make(sender=other),
            make(plan=pack_array(np.zeros((HUGE, 2)))),
            make(l=10**6),
        ]
    else:
        report = StepReport(
            k=0,
            robot=robot,
            input=np.zeros(2),
            plan=plan,
            repaired=True,
            terminal_residual=0.0,
            opening_residual=0.0,
            generations=1,
            cost=0.0,
            nash_gap=float("nan"),
            cost_history=np.zeros(1),
            compute_s=0.0,
        )
        good = encode_report(report)
        fields = msgpack.unpackb(good)

        def make(**f: Any) -> bytes:
            return msgpack.packb({**fields, "k": 5, **f})

        variants = [
            make(input=pack_array(np.array([10.0, 0.0]))),  # out-of-bounds input
            make(input=pack_array(np.array([0.1, -50.0]))),
            make(input=pack_array(np.array([np.nan, 0.0]))),
            make(plan=pack_array(np.zeros((n, 3)))),
            make(sender=other),
            make(cost=-1.0),
            make(cost_history=pack_array(np.zeros(HUGE))),
            make(extra=1),
        ]
    return [
        rng.bytes(int(rng.integers(1, 200))),  # random bytes
        good[: len(good) // 2],  # truncated msgpack
        msgpack.packb({**msgpack.unpackb(good), "v": SCHEMA_VERSION + 1}),  # wrong version
        good,  # valid but stale (step 0)
        msgpack.packb([1, 2, 3]),
        *variants,
    ]


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--connect", required=True, help="the world: its client reaches the run")
    parser.add_argument("--run-id", required=True)
    parser.add_argument("--scenario", type=Path, required=True)
    args = parser.parse_args()
    scenario = scenario_from_json(args.scenario.read_text())
    keys = KeySpace(args.run_id)
    robots = range(scenario.robot_count)
    events: queue.SimpleQueue[tuple[str, Any, Any]] = queue.SimpleQueue()
    presence = Presence(keys)
    rng = np.random.default_rng(int.from_bytes(os.urandom(4), "little"))
    with zenoh.open(session_config(mode="client", connect=[args.connect])) as session:
        watch = session.liveliness().declare_subscriber(
            keys.presence(),
            lambda s: events.put(("presence", str(s.key_expr), s.kind == zenoh.SampleKind.PUT)),
            history=True,
        )
        telemetry = session.declare_subscriber(
            keys.telemetry(), lambda s: events.put(("telemetry", s.payload.to_bytes(), None))
        )
        last_k = -1

        def pump(until: Any) -> None:
            nonlocal last_k
            deadline = time.perf_counter() + 60
            while not until():
                kind, a, b = events.get(timeout=max(0.01, deadline - time.perf_counter()))
                if kind == "presence":
                    presence.update(a, b)
                else:
                    with contextlib.suppress(ValueError):  # our own garbage on this key
                        last_k = max(last_k, decode_telemetry(a).k)

        pump(lambda: presence.world and set(robots) <= presence.ready)
        pump(lambda: last_k >= 1)
        sent: dict[str, int] = {}
        block = zenoh.CongestionControl.BLOCK
        for j in [*robots, scenario.robot_count + 3]:  # and a robot that does not exist
            for kind, key in (
                ("state", keys.state(j)),
                ("best", keys.best(j)),
                ("input", keys.report(j)),
            ):
                payloads = garbage(kind, j % scenario.robot_count, scenario, rng)
                for payload in payloads:
                    session.put(key, payload, congestion_control=block)
                sent[key] = len(payloads)
        for key in (keys.telemetry(), keys.scenario(), f"{keys.root}/reference"):
            for payload in (rng.bytes(64), b"\x93\x01\x02"):
                session.put(key, payload, congestion_control=block)
            sent[key] = 2
        sent_by_step = last_k
        pump(lambda: not presence.world)
        print(json.dumps({"sent": sent, "sent_by_step": sent_by_step}), flush=True)
        watch.undeclare()
        telemetry.undeclare()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
