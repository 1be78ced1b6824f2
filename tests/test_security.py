"""The secure topology (world/runtime/credentials.py, access.py, secure_config.py): generated
credentials, the router's mTLS + usrpwd + default-deny ACL, and who can reach what on loopback;
then the project's own processes in a secure run (across network namespaces: test_hosts.py)."""

from __future__ import annotations

import json
import stat
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from helpers import ENV, ROOT, Processes, ScenarioFile, assert_same_record, finish, free_port

from agents.inprocess import run_inprocess
from world.model.record import RunRecord
from world.model.scenario_file import load_scenario
from world.runtime import access, credentials, secure_config
from world.runtime import members as roster
from world.runtime.keys import KeySpace
from world.runtime.members import SecurityError

RUN = "sec-test"
ROBOTS = 4
RING = [[(j - 1) % ROBOTS, (j + 1) % ROBOTS] for j in range(ROBOTS)]  # robot 0: 3 and 1
KEYS = KeySpace(RUN)
SETTLE_S = 0.3  # declarations reaching the router and the other clients
WAIT_S = 1.0  # a put allowed through arrives within this (loopback, idle)


def includes(outer: str, inner: str) -> bool:
    return zenoh.KeyExpr(outer).includes(zenoh.KeyExpr(inner))


# ---------------------------------------------------------------------------------------------
# Pure parts


def test_members_and_roles() -> None:
    assert roster.member_names(2) == [
        "router",
        "world",
        "robot-0",
        "robot-1",
        "viewer",
        "launcher",
    ]
    assert roster.role_of("robot-12") == ("robot", 12)
    assert roster.role_of("viewer") == ("viewer", None)
    for bad in ("robot-", "robot-01", "robot--1", "admin", "robot-x"):
        with pytest.raises(SecurityError):
            roster.role_of(bad)
    for bad in (0, -1, roster.MAX_ROBOTS + 1, True, 2.0):
        with pytest.raises(SecurityError):
            roster.member_names(bad)  # type: ignore[arg-type]


def _allowed(acl: dict, member: str, flow: str, message: str) -> list[str]:
    policy = next(p for p in acl["policies"] if p["subjects"] == [member])
    rules = [r for r in acl["rules"] if r["id"] in policy["rules"]]
    return [
        k for r in rules if flow in r["flows"] and message in r["messages"] for k in r["key_exprs"]
    ]


def test_acl_is_default_deny_and_each_member_writes_only_its_own_keys() -> None:
    acl = access.access_control(KEYS, ROBOTS, RING)
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    ids = [r["id"] for r in acl["rules"]]
    assert len(ids) == len(set(ids))
    assert all(r["permission"] == "allow" for r in acl["rules"])
    assert {s["id"] for s in acl["subjects"]} == set(roster.member_names(ROBOTS)) - {"router"}
    for s in acl["subjects"]:  # both the password's user and the certificate's name must match
        assert s["usernames"] == [s["id"]] and s["cert_common_names"] == [s["id"]]
    every_key = [f(j) for j in range(ROBOTS) for f in (KEYS.state, KEYS.best, KEYS.report)] + [
        KEYS.telemetry(),
        KEYS.scenario(),
    ]
    every_token = [KEYS.alive_world(), KEYS.alive_viz(), KEYS.alive_launcher()] + [
        f(j) for j in range(ROBOTS) for f in (KEYS.alive_robot, KEYS.ready_robot)
    ]

    def writes(member: str) -> set[str]:
        allowed = _allowed(acl, member, "ingress", "put")
        return {k for k in every_key if any(includes(a, k) for a in allowed)}

    def tokens(member: str) -> set[str]:
        allowed = _allowed(acl, member, "ingress", "liveliness_token")
        return {k for k in every_token if any(includes(a, k) for a in allowed)}

    for j in range(ROBOTS):
        assert writes(f"robot-{j}") == {KEYS.best(j), KEYS.report(j)}
        assert tokens(f"robot-{j}") == {KEYS.alive_robot(j), KEYS.ready_robot(j)}
        reads = set(_allowed(acl, f"robot-{j}", "egress", "put"))
        assert reads == {KEYS.state(i) for i in (j, *RING[j])} | {KEYS.best(i) for i in RING[j]}
        assert _allowed(acl, f"robot-{j}", "ingress", "declare_queryable") == []
    assert writes("world") == {KEYS.state(j) for j in range(ROBOTS)} | {KEYS.telemetry()}
    assert tokens("world") == {KEYS.alive_world()}
    assert _allowed(acl, "world", "ingress", "declare_queryable") == [KEYS.scenario()]
    for reader in ("viewer", "launcher"):
        assert writes(reader) == set()
        assert _allowed(acl, reader, "egress", "put") == [KEYS.telemetry()]
        assert _allowed(acl, reader, "ingress", "reply") == []
    assert tokens("viewer") == {KEYS.alive_viz()} and tokens("launcher") == {KEYS.alive_launcher()}
    # without neighbour lists a robot may read every state and best, still write only its own
    loose = access.access_control(KEYS, ROBOTS)
    assert set(_allowed(loose, "robot-2", "egress", "put")) == {
        f"{KEYS.root}/robot/*/state",
        f"{KEYS.root}/robot/*/best",
    }
    assert set(_allowed(loose, "robot-2", "ingress", "put")) == {KEYS.best(2), KEYS.report(2)}
    assert "cert_common_names" not in access.access_control(KEYS, 2, tls=False)["subjects"][0]
    with pytest.raises(SecurityError, match="one list per robot"):
        access.access_control(KEYS, ROBOTS, RING[:2])
    with pytest.raises(SecurityError, match="out of"):
        access.access_control(KEYS, 2, [[1], [5]])


def test_merge_puts_ours_on_top_and_keeps_the_rest() -> None:
    user = {"a": {"b": 1, "c": [1, 2]}, "d": "keep", "e": {"f": 1}}
    ours = {"a": {"c": [3], "g": {"h": True}}, "e": 5}
    assert secure_config.merge(user, ours) == {
        "a": {"b": 1, "c": [3], "g": {"h": True}},
        "d": "keep",
        "e": 5,
    }
    assert user == {"a": {"b": 1, "c": [1, 2]}, "d": "keep", "e": {"f": 1}}  # unchanged
    assert secure_config.flatten({"a": {"b": 1, "c": {"d": [1]}}, "e": {}}) == [
        ("a/b", 1),
        ("a/c/d", [1]),
        ("e", {}),
    ]


@pytest.fixture(scope="module")
def creds(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return credentials.prepare(
        tmp_path_factory.mktemp("creds") / "run", RUN, ROBOTS, neighbors=RING
    )


def test_prepare_writes_one_private_folder_per_member(creds: dict[str, Path]) -> None:
    assert list(creds) == roster.member_names(ROBOTS)
    root = creds["router"].parent
    assert stat.S_IMODE(root.stat().st_mode) == 0o700
    ca = x509.load_pem_x509_certificate((root / "router" / "ca.pem").read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    passwords = set()
    for name, folder in creds.items():
        assert stat.S_IMODE(folder.stat().st_mode) == 0o700
        for secret in ("key.pem", "member.json"):
            assert stat.S_IMODE((folder / secret).stat().st_mode) == 0o600
        assert (folder / "ca.pem").read_bytes() == (root / "router" / "ca.pem").read_bytes()
        cert = x509.load_pem_x509_certificate((folder / "cert.pem").read_bytes())
        cert.verify_directly_issued_by(ca)
        cn = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value
        assert cn == name
        eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        want = (
            ExtendedKeyUsageOID.SERVER_AUTH if name == "router" else ExtendedKeyUsageOID.CLIENT_AUTH
        )
        assert list(eku) == [want]
        member = roster.load_member(folder)
        assert (member.name, member.user, member.run_id) == (name, name, RUN)
        assert len(member.password) == 32
        passwords.add(member.password)
    assert len(passwords) == len(creds)  # fresh for each member
    sans = (
        x509.load_pem_x509_certificate((creds["router"] / "cert.pem").read_bytes())
        .extensions.get_extension_for_class(x509.SubjectAlternativeName)
        .value
    )
    assert sans.get_values_for_type(x509.DNSName) == ["localhost"]
    assert [str(a) for a in sans.get_values_for_type(x509.IPAddress)] == ["127.0.0.1", "::1"]
    lines = (creds["router"] / "usrpwd.txt").read_text().split()
    assert sorted(lines) == sorted(
        f"{m}:{roster.load_member(creds[m]).password}" for m in creds if m != "router"
    )
    acl = json.loads((creds["router"] / "acl.json").read_text())
    assert acl == access.access_control(KEYS, ROBOTS, RING)


def test_prepare_refuses_bad_input_before_writing(tmp_path: Path) -> None:
    out = tmp_path / "c"
    for kwargs, match in [
        ({"run_id": "a/b", "robots": 2}, "run id"),
        ({"run_id": "r", "robots": 0}, "robots"),
        ({"run_id": "r", "robots": 2, "hosts": ["bad host"]}, "--host"),
        ({"run_id": "r", "robots": 2, "hosts": []}, "at least one"),
        ({"run_id": "r", "robots": 2, "valid_days": 0}, "valid days"),
        ({"run_id": "r", "robots": 2, "neighbors": [[1]]}, "neighbors"),
    ]:
        with pytest.raises(SecurityError, match=match):
            credentials.prepare(out, **kwargs)  # type: ignore[arg-type]
        assert not out.exists()
    out.mkdir()
    with pytest.raises(SecurityError, match="exists already"):
        credentials.prepare(out, "r", 2)
    with pytest.raises(SecurityError, match="not a member folder"):
        roster.load_member(out)


def test_settings_and_a_users_zenoh_config_underneath(
    creds: dict[str, Path], tmp_path: Path
) -> None:
    router = roster.load_member(creds["router"])
    robot = roster.load_member(creds["robot-1"])
    rs = secure_config.router_settings(router, ["tls/127.0.0.1:7447"], lease_s=2.5)
    assert rs["mode"] == "router" and rs["transport"]["link"]["protocols"] == ["tls"]
    tls = rs["transport"]["link"]["tls"]
    assert tls["enable_mtls"] is True and Path(tls["listen_private_key"]).is_file()
    assert rs["transport"]["link"]["tx"] == {"lease": 2500}
    assert rs["access_control"]["default_permission"] == "deny"
    cs = secure_config.client_settings(robot, ["tls/127.0.0.1:7447"])
    assert cs["transport"]["auth"]["usrpwd"] == {"user": "robot-1", "password": robot.password}
    assert cs["transport"]["link"]["tls"]["verify_name_on_connect"] is True
    assert cs["transport"]["link"]["tls"]["enable_mtls"] is True
    for bad, match in [(["tcp/127.0.0.1:7447"], "only tls/ endpoints"), ([], "at least one")]:
        with pytest.raises(SecurityError, match=match):
            secure_config.client_settings(robot, bad)
        with pytest.raises(SecurityError, match=match):
            secure_config.router_settings(router, bad)
    for bad_s in (float("nan"), float("inf"), -1.0, 0.0):
        with pytest.raises(SecurityError, match="--lease"):
            secure_config.router_settings(router, ["tls/127.0.0.1:7447"], lease_s=bad_s)
        if bad_s != 0.0:
            with pytest.raises(SecurityError, match="connect timeout"):
                secure_config.client_settings(
                    robot, ["tls/127.0.0.1:7447"], connect_timeout_s=bad_s
                )
    with pytest.raises(SecurityError, match="not router's"):
        secure_config.router_settings(robot, ["tls/127.0.0.1:7447"])
    with pytest.raises(SecurityError, match="not a client's"):
        secure_config.client_settings(router, ["tls/127.0.0.1:7447"])

    user_file = tmp_path / "mine.json5"
    user_file.write_text(
        "{ // a user's own Zenoh configuration\n"
        "  transport: { link: { tx: { lease: 4321 } },\n"
        "               auth: { usrpwd: { user: 'me', password: 'mine' } } },\n"
        "  listen: { endpoints: ['tcp/0.0.0.0:7447'] },\n"
        "  access_control: { enabled: false },\n"
        "}\n"
    )
    config = secure_config.zenoh_config(rs, user_file)
    assert json.loads(config.get_json("transport/link/tx/lease")) == 2500  # ours on top
    rs_no_lease = secure_config.router_settings(router, ["tls/127.0.0.1:7447"])
    config = secure_config.zenoh_config(rs_no_lease, user_file)
    assert json.loads(config.get_json("transport/link/tx/lease")) == 4321  # theirs kept
    assert json.loads(config.get_json("listen/endpoints")) == ["tls/127.0.0.1:7447"]
    assert json.loads(config.get_json("access_control/enabled")) is True
    assert json.loads(config.get_json("access_control/default_permission")) == "deny"
    config = secure_config.zenoh_config(cs, user_file)
    assert json.loads(config.get_json("transport/auth/usrpwd/user")) == "robot-1"
    (tmp_path / "broken.json5").write_text("{ mode: ")
    with pytest.raises(SecurityError, match="--zenoh-config"):
        secure_config.zenoh_config(cs, tmp_path / "broken.json5")
    with pytest.raises(SecurityError, match="--zenoh-config"):
        secure_config.zenoh_config(cs, tmp_path / "missing.json5")


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "world.runtime.credentials", *args],
        cwd=ROOT,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_prepare_command_prints_the_copy_plan_and_bad_input_is_one_line_exit_2(
    tmp_path: Path,
) -> None:
    out = tmp_path / "run"
    done = _cli(
        "prepare", "--run-id", "R1", "--robots", "2", "--out", str(out), "--host", "10.9.0.1"
    )
    assert done.returncode == 0, done.stderr
    assert "tls/10.9.0.1:7447" in done.stdout
    for member in roster.member_names(2):
        assert f"{out / member}/" in done.stdout
    assert roster.load_member(out / "robot-1").run_id == "R1"
    for bad in [
        ["prepare", "--run-id", "R1", "--robots", "2", "--out", str(out)],  # exists
        ["prepare", "--run-id", "R1", "--robots", "0", "--out", str(tmp_path / "x")],
        ["prepare", "--run-id", "R1", "--robots", "many", "--out", str(tmp_path / "x")],
        ["prepare", "--run-id", "a b", "--robots", "2", "--out", str(tmp_path / "x")],
        ["prepare", "--robots", "2", "--out", str(tmp_path / "x")],
        ["prepare", "--run-id", "R", "--robots", "2", "--out", str(tmp_path / "x"), "--port", "0"],
        [
            "prepare",
            "--run-id",
            "R",
            "--robots",
            "3",
            "--out",
            str(tmp_path / "x"),
            "--neighbors",
            "[[1],[0]]",
        ],
        ["nonsense"],
    ]:
        done = _cli(*bad)
        assert done.returncode == 2, (bad, done.stdout, done.stderr)
        assert done.stderr.count("\n") == 1 and done.stderr.startswith("error: "), done.stderr
        assert not (tmp_path / "x").exists()


# ---------------------------------------------------------------------------------------------
# On loopback: a router session (mode "router") with the generated config, clients with theirs


class Net:
    def __init__(self, creds: dict[str, Path], endpoint: str) -> None:
        self.creds = creds
        self.endpoint = endpoint
        self.sessions: list[zenoh.Session] = []

    def open(self, member: str, **overrides: object) -> zenoh.Session:
        settings = secure_config.client_settings(
            roster.load_member(self.creds[member]), [self.endpoint], connect_timeout_s=3
        )
        session = zenoh.open(secure_config.zenoh_config(secure_config.merge(settings, overrides)))
        self.sessions.append(session)
        return session

    def open_raw(self, settings: dict) -> zenoh.Session:
        session = zenoh.open(secure_config.zenoh_config(settings))
        self.sessions.append(session)
        return session


@pytest.fixture(scope="module")
def net(creds: dict[str, Path]) -> Iterator[Net]:
    zenoh.init_log_from_env_or("error")
    endpoint = f"tls/127.0.0.1:{free_port()}"
    router = secure_config.router_settings(roster.load_member(creds["router"]), [endpoint])
    with zenoh.open(secure_config.zenoh_config(router)):
        n = Net(creds, endpoint)
        try:
            yield n
        finally:
            for s in n.sessions:
                s.close()


class Inbox:
    def __init__(self) -> None:
        self.got: list[tuple[str, bytes]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        self.got.append((str(sample.key_expr), sample.payload.to_bytes()))

    def wait(self, predicate: Callable[[list[tuple[str, bytes]]], bool], s: float = WAIT_S) -> bool:
        deadline = time.monotonic() + s
        while time.monotonic() < deadline:
            if predicate(self.got):
                return True
            time.sleep(0.02)
        return predicate(self.got)


@pytest.fixture(scope="module")
def members(net: Net) -> dict[str, zenoh.Session]:
    names = ["world", "robot-0", "robot-1", "robot-2", "viewer", "launcher"]
    return {name: net.open(name) for name in names}


def _listen(session: zenoh.Session, keys: list[str]) -> Inbox:
    inbox = Inbox()
    for k in keys:
        session.declare_subscriber(k, inbox)
    return inbox


def _presence(session: zenoh.Session) -> Inbox:
    inbox = Inbox()
    session.liveliness().declare_subscriber(KEYS.presence(), inbox, history=True)
    return inbox


def test_members_reach_what_the_run_needs(members: dict[str, zenoh.Session]) -> None:
    w, r0, r1, viewer = members["world"], members["robot-0"], members["robot-1"], members["viewer"]
    at_r1 = _listen(r1, [KEYS.state(1), KEYS.best(0)])
    at_w = _listen(w, [KEYS.report(0)])
    at_viewer = _listen(viewer, [KEYS.telemetry()])
    w.declare_queryable(KEYS.scenario(), lambda q: q.reply(KEYS.scenario(), b"scenario"))
    seen_by_r1 = _presence(r1)
    tokens = [
        w.liveliness().declare_token(KEYS.alive_world()),
        r0.liveliness().declare_token(KEYS.alive_robot(0)),
        r0.liveliness().declare_token(KEYS.ready_robot(0)),
        viewer.liveliness().declare_token(KEYS.alive_viz()),
    ]
    publishers = [  # declared publishers, as the processes use (they learn who subscribes)
        (w.declare_publisher(KEYS.state(1)), b"state"),
        (w.declare_publisher(KEYS.telemetry()), b"telemetry"),
        (r0.declare_publisher(KEYS.best(0)), b"best"),
        (r0.declare_publisher(KEYS.report(0)), b"report"),
    ]
    time.sleep(SETTLE_S)
    for pub, payload in publishers:
        pub.put(payload)
    assert at_r1.wait(lambda g: len(g) == 2), at_r1.got
    assert sorted(at_r1.got) == [(KEYS.best(0), b"best"), (KEYS.state(1), b"state")]
    assert at_w.wait(lambda g: g == [(KEYS.report(0), b"report")]), at_w.got
    assert at_viewer.wait(lambda g: g == [(KEYS.telemetry(), b"telemetry")]), at_viewer.got
    replies = [r.ok.payload.to_bytes() for r in r1.get(KEYS.scenario(), timeout=2) if r.ok]
    assert replies == [b"scenario"]
    replies = [r.ok.payload.to_bytes() for r in viewer.get(KEYS.scenario(), timeout=2) if r.ok]
    assert replies == [b"scenario"]
    want = {KEYS.alive_world(), KEYS.alive_robot(0), KEYS.ready_robot(0), KEYS.alive_viz()}
    assert seen_by_r1.wait(lambda g: {k for k, _ in g} == want), seen_by_r1.got
    for t in tokens:
        t.undeclare()
    for pub, _ in publishers:
        pub.undeclare()


def test_robot_0s_credentials_are_refused_on_robot_1s_keys(
    members: dict[str, zenoh.Session],
) -> None:
    w, r0, r1, r2 = members["world"], members["robot-0"], members["robot-1"], members["robot-2"]
    at_w = _listen(w, [KEYS.report(1), KEYS.report(0)])
    # robot 2 is robot 1's neighbour (not robot 0's): it would take robot 1's best and state
    at_r2 = _listen(r2, [KEYS.best(1), KEYS.state(1), KEYS.state(2)])
    at_r1 = _listen(r1, [KEYS.state(1)])
    at_viewer = _listen(members["viewer"], [KEYS.telemetry()])
    seen_by_w = _presence(w)
    spy = _listen(r0, [KEYS.state(2), KEYS.best(2)])  # not robot 0's neighbour
    time.sleep(SETTLE_S)
    squatted = [
        r0.liveliness().declare_token(KEYS.alive_robot(1)),
        r0.liveliness().declare_token(KEYS.ready_robot(1)),
        r0.liveliness().declare_token(KEYS.alive_world()),
    ]
    for key in (KEYS.best(1), KEYS.report(1), KEYS.state(1), KEYS.state(2), KEYS.telemetry()):
        r0.put(key, b"forged")
    w.put(KEYS.state(2), b"state 2")  # the world's own put: robot 2 takes it, robot 0 may not
    r2.put(KEYS.best(2), b"best 2")
    r0.put(KEYS.report(0), b"own report")  # its own key still goes through
    assert at_w.wait(lambda g: (KEYS.report(0), b"own report") in g), at_w.got
    assert at_r2.wait(lambda g: (KEYS.state(2), b"state 2") in g), at_r2.got
    time.sleep(SETTLE_S)
    assert at_w.got == [(KEYS.report(0), b"own report")]
    assert at_r2.got == [(KEYS.state(2), b"state 2")]
    assert at_r1.got == [] and at_viewer.got == []
    # robot 0's own subscribers get its own puts inside its session; nothing from the router
    assert [p for _, p in spy.got if p != b"forged"] == []
    assert {k for k, _ in seen_by_w.got} & {
        KEYS.alive_robot(1),
        KEYS.ready_robot(1),
        KEYS.alive_world(),
    } == set()
    for t in squatted:
        t.undeclare()


def test_the_viewer_and_the_launcher_cannot_publish(
    net: Net, members: dict[str, zenoh.Session]
) -> None:
    viewer, launcher = members["viewer"], members["launcher"]
    # a session's own subscribers get its own puts, so each forger is watched by another one
    at_launcher = _listen(launcher, [KEYS.telemetry()])
    at_second_viewer = _listen(net.open("viewer"), [KEYS.telemetry()])
    at_w = _listen(members["world"], [KEYS.report(0)])
    at_r0 = _listen(members["robot-0"], [KEYS.state(0)])
    seen_by_r0 = _presence(members["robot-0"])
    time.sleep(SETTLE_S)
    tokens = [
        viewer.liveliness().declare_token(KEYS.alive_world()),
        launcher.liveliness().declare_token(KEYS.alive_viz()),
        launcher.liveliness().declare_token(KEYS.alive_robot(0)),
    ]
    for name, session in (("viewer", viewer), ("launcher", launcher)):
        for key in (KEYS.telemetry(), KEYS.report(0), KEYS.state(0)):
            session.put(key, f"forged by the {name}".encode())
    members["world"].put(KEYS.telemetry(), b"real")
    assert at_launcher.wait(lambda g: (KEYS.telemetry(), b"real") in g)
    assert at_second_viewer.wait(lambda g: (KEYS.telemetry(), b"real") in g)
    time.sleep(SETTLE_S)
    assert (KEYS.telemetry(), b"forged by the viewer") not in at_launcher.got
    assert at_second_viewer.got == [(KEYS.telemetry(), b"real")]  # nobody's forgery
    assert at_w.got == [] and at_r0.got == [] and seen_by_r0.got == []
    for t in tokens:
        t.undeclare()


def test_the_viewer_cannot_serve_the_scenario(members: dict[str, zenoh.Session]) -> None:
    impostor = members["viewer"].declare_queryable(
        KEYS.scenario(), lambda q: q.reply(KEYS.scenario(), b"fake")
    )
    time.sleep(SETTLE_S)
    replies = [
        r.ok.payload.to_bytes() for r in members["robot-1"].get(KEYS.scenario(), timeout=1) if r.ok
    ]
    assert b"fake" not in replies
    impostor.undeclare()


def test_outsiders_are_refused(net: Net, creds: dict[str, Path], tmp_path: Path) -> None:
    robot1 = roster.load_member(creds["robot-1"])
    base = secure_config.client_settings(robot1, [net.endpoint], connect_timeout_s=1)
    tls = base["transport"]["link"]["tls"]
    other = credentials.prepare(tmp_path / "other", RUN, ROBOTS)  # same run id, another CA
    other1 = roster.load_member(other["robot-1"])
    host_port = net.endpoint.split("/", 1)[1]
    attempts = {
        "nothing": {
            "mode": "client",
            "connect": {"endpoints": [net.endpoint], "timeout_ms": 1000},
            "scouting": {"multicast": {"enabled": False}},
        },
        "plain tcp": secure_config.merge(
            base,
            {
                "connect": {"endpoints": [f"tcp/{host_port}"]},
                "transport": {"link": {"protocols": ["tcp"]}},
            },
        ),
        "CA only, no certificate": secure_config.merge(
            base,
            {
                "transport": {
                    "link": {
                        "tls": {
                            "connect_certificate": None,
                            "connect_private_key": None,
                            "enable_mtls": False,
                        }
                    }
                }
            },
        ),
        "certificate, no password": secure_config.merge(
            base, {"transport": {"auth": {"usrpwd": {"user": None, "password": None}}}}
        ),
        "certificate, wrong password": secure_config.merge(
            base, {"transport": {"auth": {"usrpwd": {"password": "0" * 32}}}}
        ),
        "another run's certificate and password": secure_config.merge(
            secure_config.client_settings(other1, [net.endpoint], connect_timeout_s=1),
            {"transport": {"link": {"tls": {"root_ca_certificate": tls["root_ca_certificate"]}}}},
        ),
    }
    zenoh.open(secure_config.zenoh_config(base)).close()  # robot 1's own settings do open
    for name, settings in attempts.items():
        with pytest.raises(zenoh.ZError):
            session = zenoh.open(secure_config.zenoh_config(settings))
            session.close()
            pytest.fail(f"{name}: a session opened")


def test_a_stolen_certificate_without_its_password_has_no_rights(
    net: Net, creds: dict[str, Path], members: dict[str, zenoh.Session]
) -> None:
    """robot 0's certificate with robot 1's password: the transport opens (both are valid), but
    no ACL subject matches (user robot-1 with certificate robot-0): default deny."""
    r1 = roster.load_member(creds["robot-1"])
    mixed = net.open(
        "robot-0", transport={"auth": {"usrpwd": {"user": r1.user, "password": r1.password}}}
    )
    at_w = _listen(members["world"], [KEYS.report(0), KEYS.report(1)])
    spy = _listen(mixed, [KEYS.state(0), KEYS.state(1)])
    time.sleep(SETTLE_S)
    for key in (KEYS.report(0), KEYS.report(1)):
        mixed.put(key, b"forged")
    members["world"].put(KEYS.state(1), b"state")
    members["world"].put(KEYS.state(0), b"state")
    time.sleep(SETTLE_S * 2)
    assert at_w.got == [] and spy.got == []


def test_a_declared_publisher_needs_its_subscribers_declarations_egress(
    creds: dict[str, Path],
) -> None:
    """Why each writer's policy allows `declare_subscriber` egress on the keys it writes: a
    declared publisher sends only to subscribers it has been told of (write-side filtering).
    Without that rule robot 0's best never leaves its session."""
    acl = access.access_control(KEYS, ROBOTS, RING)
    acl["rules"] = [r for r in acl["rules"] if r["id"] != "robot-0/publish-matching"]
    for p in acl["policies"]:
        p["rules"] = [i for i in p["rules"] if i != "robot-0/publish-matching"]
    endpoint = f"tls/127.0.0.1:{free_port()}"
    router = secure_config.router_settings(roster.load_member(creds["router"]), [endpoint])
    router["access_control"] = acl
    with zenoh.open(secure_config.zenoh_config(router)):
        n = Net(creds, endpoint)
        try:
            at_r1 = _listen(n.open("robot-1"), [KEYS.best(0)])
            r0 = n.open("robot-0")
            time.sleep(SETTLE_S)
            publisher = r0.declare_publisher(KEYS.best(0))
            time.sleep(SETTLE_S)
            publisher.put(b"best")
            assert not at_r1.wait(lambda g: g != [])  # with the rule it comes at once: above
        finally:
            for s in n.sessions:
                s.close()


def test_the_router_takes_no_plain_tcp_listener(creds: dict[str, Path], tmp_path: Path) -> None:
    """transport/link/protocols = ["tls"]: a tcp/ endpoint slipped in (say by a user's config
    under ours) makes the router fail to open rather than listen unencrypted."""
    settings = secure_config.router_settings(
        roster.load_member(creds["router"]), [f"tls/127.0.0.1:{free_port()}"]
    )
    settings["listen"]["endpoints"].append(f"tcp/127.0.0.1:{free_port()}")
    with pytest.raises(zenoh.ZError, match="Unsupported protocol"):
        zenoh.open(secure_config.zenoh_config(settings)).close()


def test_tls_checks_the_routers_name_or_ip(tmp_path: Path) -> None:
    """The router's certificate lists `localhost` only: a client that connects by IP refuses it
    unless name verification is off; by name it connects."""
    folders = credentials.prepare(tmp_path / "c", RUN, 1, hosts=["localhost"])
    port = free_port()
    router = secure_config.router_settings(
        roster.load_member(folders["router"]), [f"tls/127.0.0.1:{port}"]
    )
    world = roster.load_member(folders["world"])
    with zenoh.open(secure_config.zenoh_config(router)):
        by_ip = secure_config.client_settings(world, [f"tls/127.0.0.1:{port}"], connect_timeout_s=1)
        with pytest.raises(zenoh.ZError):
            zenoh.open(secure_config.zenoh_config(by_ip)).close()
        unchecked = secure_config.client_settings(
            world, [f"tls/127.0.0.1:{port}"], connect_timeout_s=1, verify_name=False
        )
        zenoh.open(secure_config.zenoh_config(unchecked)).close()
        by_name = secure_config.client_settings(
            world, [f"tls/localhost:{port}"], connect_timeout_s=1
        )
        zenoh.open(secure_config.zenoh_config(by_name)).close()


# ---------------------------------------------------------------------------------------------
# The project's processes in a secure run on loopback: router, world and agents hand-run, each
# with its member's folder, and the launcher given the run's folder


def _secure_run(tmp_path: Path) -> tuple[Path, str, str]:
    """(the run's folder, its id, the router's tls/ endpoint) for a 3-robot run."""
    run_id = "secure-run"
    credentials.prepare(tmp_path / "creds", run_id, 3)
    return tmp_path / "creds", run_id, f"tls/127.0.0.1:{free_port()}"


def _router(processes: Processes, folder: Path, endpoint: str) -> subprocess.Popen[str]:
    router = processes.start(
        "-m", "world.router", "--credentials", str(folder / "router"), "--listen", endpoint
    )
    assert router.stdout is not None
    assert router.stdout.readline().startswith("router listening on"), finish(router, 10)
    return router


def test_hand_run_secure_processes_record_equals_inprocess(
    tmp_path: Path, scenario_file: ScenarioFile, processes: Processes
) -> None:
    folder, run_id, endpoint = _secure_run(tmp_path)
    toml = scenario_file()
    out = tmp_path / "run.npz"
    router = _router(processes, folder, endpoint)
    common = ("--run-id", run_id, "--connect", endpoint)
    world = processes.start(
        *("-m", "world", *common, "--scenario", str(toml), "--out", str(out)),
        *("--credentials", str(folder / "world"), "--wait-viz", "30"),
    )
    viewer = processes.start(  # the Rerun logger as the run's viewer: it may only read
        *("-m", "viz", *common, "--save", str(tmp_path / "run.rrd"), "--nice", "0"),
        *("--credentials", str(folder / "viewer")),
    )
    agents = [
        processes.start(
            *("-m", "agents", *common, "--robot", str(j)),
            *("--credentials", str(folder / f"robot-{j}")),
        )
        for j in range(3)
    ]
    reference = run_inprocess(load_scenario(toml))  # while the processes run
    for proc in [*agents, world]:
        code, _, stderr = finish(proc, 60)
        assert code == 0, stderr
    record = RunRecord.load(out)
    assert_same_record(record, reference)
    code, _, stderr = finish(viewer, 60)
    assert code == 0 and f"{len(record.inputs)} steps logged, 0 dropped" in stderr, stderr
    assert router.poll() is None  # the router serves on; the processes fixture ends it


def test_a_robots_folder_is_refused_for_another_robot_and_tcp_with_credentials(
    tmp_path: Path, processes: Processes
) -> None:
    """Refused before any work (one line, exit 2), not left to the router's access-control
    list: there, robot 0's folder as robot 1 would be denied every key and wait out its
    start-up timeout. The same for the other misuses the options allow."""
    folder, run_id, endpoint = _secure_run(tmp_path)
    agent = ("-m", "agents", "--run-id", run_id, "--robot", "1")
    cases = {
        "robot-0's folder, not robot-1's": (
            *agent,
            *("--connect", endpoint, "--credentials", str(folder / "robot-0")),
        ),
        "only tls/ endpoints": (
            *agent,
            *("--connect", endpoint.replace("tls/", "tcp/")),
            *("--credentials", str(folder / "robot-1")),
        ),
        "needs --connect tls/": (*agent, "--credentials", str(folder / "robot-1")),
        "no folder": (*agent, "--connect", endpoint, "--credentials", str(tmp_path / "none")),
        "for run 'secure-run', not 'other'": (
            *("-m", "agents", "--run-id", "other", "--robot", "1", "--connect", endpoint),
            *("--credentials", str(folder / "robot-1")),
        ),
        "world's folder, not router's": (
            *("-m", "world.router", "--listen", endpoint),
            *("--credentials", str(folder / "world")),
        ),
        "not --router, --listen or --peer": (
            *("-m", "world", "--run-id", run_id, "--router", endpoint),
            *("--out", str(tmp_path / "w.npz"), "--credentials", str(folder / "world")),
        ),
        "world's folder, not viewer's": (
            *("-m", "viz", "--run-id", run_id, "--connect", endpoint, "--no-save"),
            *("--serve-web", "--credentials", str(folder / "world")),
        ),
        "--zenoh-config": (
            *("-m", "world", "--run-id", run_id, "--out", str(tmp_path / "w.npz")),
            *("--zenoh-config", str(tmp_path / "missing.json5")),
        ),
        "prepared for 3 robots, the scenario has 5": (
            *("-m", "scripts.launch", "--robots", "5", "--out", str(tmp_path / "l.npz")),
            *("--connect", endpoint, "--credentials", str(folder)),
        ),
        "admits anyone who reaches it": (*("-m", "world.router", "--listen", "tcp/0.0.0.0:7447"),),
        "--lease: must be in": (
            *("-m", "world.router", "--listen", endpoint, "--lease", "nan"),
            *("--credentials", str(folder / "router")),
        ),
    }
    started = {what: processes.start(*argv) for what, argv in cases.items()}
    for what, proc in started.items():
        code, _, stderr = finish(proc, 30)
        assert code == 2, (what, stderr)
        assert stderr.count("\n") == 1 and "error: " in stderr, (what, stderr)
        assert what in stderr, (what, stderr)
    assert not (tmp_path / "w.npz").exists() and not (tmp_path / "l.npz").exists()


def test_the_launchers_router_is_secure_by_default_and_equals_inprocess(
    tmp_path: Path, scenario_file: ScenarioFile, processes: Processes
) -> None:
    """`--router ENDPOINT` and no --insecure: the launcher writes the run's credentials into
    --credentials DIR (a new folder; without it, a temporary one), starts a secure router on
    tls/HOST:PORT and every process joins it with its own folder."""
    toml = scenario_file()
    out, folder = tmp_path / "run.npz", tmp_path / "creds"
    code, stdout, stderr = processes.run_launcher(
        *("--scenario", str(toml), "--out", str(out)),
        *("--router", f"tcp/127.0.0.1:{free_port()}", "--credentials", str(folder)),
        listen=False,
        timeout_s=60,
    )
    assert code == 0, stderr
    assert "note: a secure run: the router listens on tls/127.0.0.1:" in stderr
    run = credentials.load_run(folder)
    assert f"run id        {run['run_id']}" in stdout and run["robots"] == 3
    assert roster.load_member(folder / "robot-2").name == "robot-2"
    assert_same_record(RunRecord.load(out), run_inprocess(load_scenario(toml)))
