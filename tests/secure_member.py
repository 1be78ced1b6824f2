"""One host of the secure topology for tests (`ip netns exec NS python tests/secure_member.py`).

    outsider ENDPOINT CA : no credentials (optionally the run's CA certificate, as a leak would
        give): tries to open a session by tcp/ and by tls/ without a certificate; prints one JSON
        line {"opened": [...], "received": n}; exit 0.
    watch DIR ENDPOINT ROBOTS : the launcher's member: prints `ready` once the world and every
        robot hold their tokens, then `step <n>` for the n-th telemetry message, until SIGTERM.
    squat PEER RUN ROBOT : an open run's outsider (peer mode): holds robot ROBOT's alive and
        ready tokens, prints `holding`, until SIGTERM.
    future PEER RUN ROBOTS J:K... : an open run's outsider: once the world and every robot are
        there, publishes one well-formed state of step K for each robot J (a state from the
        future; K = the step count is the run's end), prints `sent`, then stays until SIGTERM.

Every session is opened in this process (a process lives in one network namespace; nothing is
forked after zenoh.open) and closed before it exits.
"""

from __future__ import annotations

import json
import signal
import sys
import time

import numpy as np
import zenoh

from world.runtime import members, secure_config
from world.runtime.keys import KeySpace
from world.runtime.session import Presence, session_config
from world.runtime.wire import encode_state

START_TIMEOUT_S = 10.0


def _outsider(endpoint: str, ca: str) -> int:
    host_port = endpoint.split("/", 1)[1]
    received: list[str] = []
    opened: list[str] = []
    attempts = {
        "tcp": {"connect": {"endpoints": [f"tcp/{host_port}"]}},
        "tls-no-cert": {
            "connect": {"endpoints": [f"tls/{host_port}"]},
            "transport": {"link": {"tls": {"root_ca_certificate": ca}}},
        },
    }
    for name, extra in attempts.items():
        settings = secure_config.merge(
            {"mode": "client", "scouting": {"multicast": {"enabled": False}}}, extra
        )
        settings["connect"]["timeout_ms"] = 1500
        try:
            session = zenoh.open(secure_config.zenoh_config(settings))
        except zenoh.ZError:
            continue
        opened.append(name)
        try:
            session.declare_subscriber("ccmpc/**", lambda s: received.append(str(s.key_expr)))
            session.put("ccmpc/v1/x/robot/0/input", b"forged")
            time.sleep(0.5)
        finally:
            session.close()
    print(json.dumps({"opened": opened, "received": len(received)}), flush=True)
    return 0


def _until_term() -> None:
    stop: list[int] = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    while not stop:
        time.sleep(0.05)


def _watch(directory: str, endpoint: str, robots: int) -> int:
    launcher = members.load_member(f"{directory}/launcher")
    keys = launcher.keys
    settings = secure_config.client_settings(launcher, [endpoint], connect_timeout_s=30)
    presence = Presence(keys)
    steps = [0]

    def on_token(sample: zenoh.Sample) -> None:
        presence.update(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
        if presence.world and len(presence.ready) == robots and not steps[0]:
            print("ready", flush=True)

    def on_telemetry(sample: zenoh.Sample) -> None:
        steps[0] += 1
        print(f"step {steps[0]}", flush=True)

    with zenoh.open(secure_config.zenoh_config(settings)) as session:
        session.liveliness().declare_subscriber(keys.presence(), on_token, history=True)
        session.declare_subscriber(keys.telemetry(), on_telemetry)
        _until_term()
    return 0


def _open_peer(peer: str) -> zenoh.Session:
    return zenoh.open(session_config(mode="peer", connect=[peer]))


def _squat(peer: str, run_id: str, robot: int) -> int:
    keys = KeySpace(run_id)
    with _open_peer(peer) as session:
        tokens = [
            session.liveliness().declare_token(keys.alive_robot(robot)),
            session.liveliness().declare_token(keys.ready_robot(robot)),
        ]
        print("holding", flush=True)
        _until_term()
        for t in tokens:
            t.undeclare()
    return 0


def _future(peer: str, run_id: str, robots: int, forged: list[tuple[int, int]]) -> int:
    keys = KeySpace(run_id)
    presence = Presence(keys)
    with _open_peer(peer) as session:
        session.liveliness().declare_subscriber(
            keys.presence(),
            lambda s: presence.update(str(s.key_expr), s.kind == zenoh.SampleKind.PUT),
            history=True,
        )
        publishers = [(session.declare_publisher(keys.state(j)), j, k) for j, k in forged]
        deadline = time.monotonic() + 60
        while not (presence.world and len(presence.ready) == robots):
            if time.monotonic() > deadline:
                return 1
            time.sleep(0.01)
        time.sleep(0.2)  # its subscribers are matched
        for publisher, j, k in publishers:
            publisher.put(encode_state(k, j, np.zeros(3), np.ones(robots, dtype=bool)))
        print("sent", flush=True)
        _until_term()
    return 0


def main(argv: list[str]) -> int:
    zenoh.init_log_from_env_or("error")
    role, *rest = argv
    if role == "outsider":
        return _outsider(rest[0], rest[1])
    if role == "watch":
        return _watch(rest[0], rest[1], int(rest[2]))
    if role == "squat":
        return _squat(rest[0], rest[1], int(rest[2]))
    if role == "future":
        pairs = [tuple(map(int, pair.split(":"))) for pair in rest[3:]]
        return _future(rest[0], rest[1], int(rest[2]), pairs)  # type: ignore[arg-type]
    print(f"unknown role {role!r}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
