"""Hosts and hostile members (issue 20): network namespaces as hosts (router, world and agents
apart, in the secure topology) with links cut and the router killed; and the waits a confused or
hostile member must not make endless (a squatted token, a state from the future, a best
numbered ahead)."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from helpers import (
    ENV,
    ROOT,
    Processes,
    ScenarioFile,
    Stderr,
    assert_same_record,
    finish,
    free_port,
)
from mailboxes import deliver, mailbox_with_neighbours

from agents.inprocess import run_inprocess
from agents.runtime.options import AgentOptions
from world.model.record import RunRecord
from world.model.scenario_file import default_scenario, load_scenario
from world.runtime import credentials
from world.runtime.keys import KeySpace, new_run_id
from world.runtime.process import World
from world.runtime.session import RunFailedError, StopFlag, StopRequestedError

MEMBER = str(ROOT / "tests" / "secure_member.py")

# ---------------------------------------------------------------------------------------------
# Open loopback runs: a lockstep step is bounded by --step-timeout, whoever holds it up


@pytest.mark.parametrize("attack", ["squat", "future"])
def test_a_squatted_token_or_a_state_from_the_future_fails_lockstep_within_the_step_timeout(
    attack: str, tmp_path: Path, scenario_file: ScenarioFile, processes: Processes, endpoint: str
) -> None:
    """squat: an outsider holds robot 1's alive and ready tokens and no agent 1 runs (as if the
    real one had died under them); future: an outsider sends agent 1 one well-formed state of
    the last step mid-run (and agent 2 one of the run's end, which once made it quit with exit
    0). Either way the world stops after its step timeout (2 s here), names the robots it
    waited for and exits 1; its record says it is incomplete; no agent exits 0."""
    # future: 300 quick steps, so that the forgery lands mid-run; squat: the run never starts,
    # so the world's own default scenario will do (--robots, for hand-run hosts)
    toml = scenario_file(duration_s=60.0)
    scenario = ("--robots", "3", "--duration", "60") if attack == "squat" else ("--scenario", toml)
    out, run_id = tmp_path / "run.npz", f"hold-{attack}-{os.getpid()}"
    world = processes.start(
        *("-m", "world", "--run-id", run_id, "--listen", endpoint, *map(str, scenario)),
        *("--out", str(out), "--step-timeout", "2"),
    )
    assert world.stdout is not None
    assert world.stdout.readline().startswith(f"run {run_id}: 3 robots, 300 steps, lockstep")
    if attack == "squat":
        outsider = processes.start(MEMBER, "squat", endpoint, run_id, "1")
        robots = (0, 2)
    else:
        outsider = processes.start(MEMBER, "future", endpoint, run_id, "3", "1:299", "2:300")
        robots = (0, 1, 2)
    agents = [
        processes.start("-m", "agents", "--run-id", run_id, "--peer", endpoint, "--robot", str(j))
        for j in robots
    ]
    code, stdout, stderr = finish(world, 90)
    assert code == 1, stderr
    assert "no report from robots [" in stderr and "within 2 s" in stderr, stderr
    assert "hold their tokens" in stderr
    assert "1" in stderr.split("no report from robots [")[1].split("]")[0]
    assert "INCOMPLETE" in stdout
    record = RunRecord.load(out)
    assert "no report from robots" in str(record.incomplete)
    assert len(record.inputs) < 300
    for j, agent in zip(robots, agents, strict=True):
        agent_code, _, agent_err = finish(agent, 30)
        assert agent_code != 0, agent_err
        if attack == "future" and j == 2:
            assert "the run ended (states of step 300) while this robot's last step" in agent_err
    outsider.send_signal(signal.SIGTERM)
    finish(outsider, 15)


def test_in_real_time_a_robot_that_holds_its_tokens_but_is_silent_is_left_out_until_they_change():
    """The real-time counterpart of the squatted token: the tick bounds each step, and a roster
    robot with no report for the gone grace leaves the roster (its neighbours stop waiting for
    it) until its tokens change (a restarted agent declares them anew)."""
    keys = KeySpace(new_run_id())
    world = World(default_scenario(3), keys, StopFlag(), gone_grace_s=0.05)
    world.roster = np.ones(3, dtype=bool)
    world.presence.alive.update({0, 1, 2})
    world.reports = {0: object(), 2: object()}  # type: ignore[dict-item]
    world._note_silent(0)
    assert world.dropped == set()
    time.sleep(0.1)
    world._note_silent(1)
    assert world.dropped == {1}
    world._handle(("presence", keys.ready_robot(1), True), step=2)
    assert world.dropped == set()


def test_a_best_numbered_two_ahead_does_not_hold_a_lockstep_round_for_good() -> None:
    """A forger feeding robot 0 bests of robot 1 one number ahead lets robot 0 run two rounds
    ahead of its other neighbours. Their mailboxes once took numbers l and l + 1 only, so robot
    0's best l + 2 was dropped as 'ahead' and their round l + 2 waited for it for good. Here a
    mailbox at round 0 gets neighbour 1's bests 0, 1, 2 at once: every round gets its best; and
    the forger's copy of a best already received fails the run naming the key."""
    mailbox = mailbox_with_neighbours(AgentOptions(mode="lockstep"))
    for number in (0, 1, 2):  # two ahead of round 0
        deliver(mailbox, 1, number)
    for number in (0, 1):
        deliver(mailbox, 4, number)
    exchange = mailbox.exchange(lambda number, plan: None)
    plans = np.zeros((1, mailbox.limits.horizon_steps, 2))
    for number in (0, 1):
        exchange(number, plans)
    deliver(mailbox, 4, 2)
    done: list[np.ndarray] = []

    def round_2() -> None:
        with contextlib.suppress(StopRequestedError):
            done.append(exchange(2, plans))

    worker = threading.Thread(target=round_2, daemon=True)
    worker.start()
    worker.join(timeout=0.5)
    if worker.is_alive():
        mailbox.stop.signal = signal.SIGTERM  # end the round that waits for good
        worker.join(timeout=2.0)
    assert done, "round 2 still waited for robot 1's best 2 after 0.5 s"
    with pytest.raises(RunFailedError, match="robot/1/best"):
        deliver(mailbox, 1, 1)


def test_the_router_killed_in_lockstep_fails_the_run_naming_it(
    tmp_path: Path, scenario_file: ScenarioFile, processes: Processes, endpoint: str
) -> None:
    """An open router on loopback, the launcher's processes its clients; the router SIGKILLed
    after step 2: the world waits its grace (3 s) for it, then exits 1 naming it, and the
    record of the steps done says it is incomplete (once: every robot 'left', the remaining
    steps ran with no inputs, exit 0)."""
    router = processes.start("-m", "world.router", "--listen", endpoint, "--lease", "1")
    assert router.stdout is not None and router.stdout.readline().startswith("router listening")
    toml = scenario_file(duration_s=40.0, particles=8, generations=10)
    out = tmp_path / "run.npz"
    launcher = processes.launch(
        "--scenario", str(toml), "--out", str(out), "--connect", endpoint, listen=False
    )
    stderr = Stderr(launcher)
    stderr.wait_steps(2)
    os.killpg(router.pid, signal.SIGKILL)
    code = launcher.wait(timeout=30)
    stderr.thread.join(timeout=5)
    assert code == 1, stderr.text
    assert "world: ERROR: lost the router before step" in stderr.text
    record = RunRecord.load(out)
    assert "lost the router" in str(record.incomplete)
    assert 2 <= len(record.inputs) < 200


# ---------------------------------------------------------------------------------------------
# Network namespaces as hosts: r (the router), w (the world), a (agents 0 and 1, and in
# lockstep agent 2), b (agent 2 in real time); each joined to r by a veth pair


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=10)


@pytest.fixture(scope="module")
def hosts() -> Iterator[dict[str, str]]:
    """{ns: its name, "dev-<ns>": r's end of its link, "ip-<ns>": r's address on it}."""
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("network namespaces need root and iproute2")
    tag = f"{os.getpid() % 100000}"
    names = {ns: f"cchost-{ns}-{tag}" for ns in ("r", "w", "a", "b")}
    try:
        _ip("netns", "add", names["r"])
    except (subprocess.CalledProcessError, OSError) as exc:
        pytest.skip(f"ip netns unavailable: {exc}")
    out = dict(names)
    try:
        for i, ns in enumerate(("w", "a", "b"), start=1):
            _ip("netns", "add", names[ns])
            outer, inner = f"cch{tag}r{ns}", f"cch{tag}{ns}"
            _ip("link", "add", outer, "netns", names["r"], "type", "veth", "peer", "name", inner)
            _ip("link", "set", inner, "netns", names[ns])
            _ip("-n", names["r"], "addr", "add", f"10.78.{i}.1/30", "dev", outer)
            _ip("-n", names[ns], "addr", "add", f"10.78.{i}.2/30", "dev", inner)
            _ip("-n", names["r"], "link", "set", outer, "up")
            _ip("-n", names[ns], "link", "set", inner, "up")
            out[f"dev-{ns}"], out[f"ip-{ns}"] = outer, f"10.78.{i}.1"
        for ns in names.values():
            _ip("-n", ns, "link", "set", "lo", "up")
        yield out
    finally:
        for ns in names.values():  # deleting a namespace deletes its veth ends
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10)


class Hosts:
    """One secure run across the namespaces: its credentials, its router, world and agents."""

    def __init__(
        self, hosts: dict[str, str], processes: Processes, tmp_path: Path, lease_s: float = 1.0
    ) -> None:
        self.hosts, self.processes, self.lease = hosts, processes, f"{lease_s:g}"
        self.port = free_port()
        self.run_id = f"hosts-{os.getpid()}-{self.port}"
        self.folder = tmp_path / "creds"
        addresses = [hosts[f"ip-{ns}"] for ns in ("w", "a", "b")]
        credentials.prepare(self.folder, self.run_id, 3, hosts=[*addresses, "127.0.0.1"])

    def start(self, ns: str, *argv: str) -> subprocess.Popen[str]:
        netns = ("ip", "netns", "exec", self.hosts[ns])
        proc = subprocess.Popen(
            [*netns, sys.executable, *argv],
            cwd=ROOT,
            env={**ENV, "RUST_LOG": "error"},
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        self.processes.started.append(proc)
        return proc

    def router(self) -> subprocess.Popen[str]:
        router = self.start(
            "r",
            *("-m", "world.router", "--credentials", str(self.folder / "router")),
            *("--listen", f"tls/0.0.0.0:{self.port}", "--lease", self.lease),
        )
        assert router.stdout is not None
        assert router.stdout.readline().startswith("router listening"), finish(router, 10)
        return router

    def member(self, ns: str, name: str, module: str, *argv: str) -> subprocess.Popen[str]:
        connect = f"tls/{self.hosts[f'ip-{ns}']}:{self.port}"
        return self.start(
            ns,
            *("-m", module, "--run-id", self.run_id, "--connect", connect),
            *("--credentials", str(self.folder / name), "--lease", self.lease, *argv),
        )

    def watcher(self) -> Watcher:
        """The launcher's member in the router's namespace, counting the world's steps."""
        endpoint = f"tls/127.0.0.1:{self.port}"
        return Watcher(self.start("r", MEMBER, "watch", str(self.folder), endpoint, "3"))

    def link(self, ns: str, state: str) -> None:
        _ip("-n", self.hosts["r"], "link", "set", self.hosts[f"dev-{ns}"], state)


class Watcher:
    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self.proc, self.steps, self.ready = proc, 0, False
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            if line.startswith("step "):
                self.steps = int(line.split()[1])
            elif line.strip() == "ready":
                self.ready = True

    def wait_steps(self, steps: int, timeout_s: float = 60) -> int:
        deadline = time.monotonic() + timeout_s
        while self.steps < steps:
            assert time.monotonic() < deadline, f"{self.steps} steps after {timeout_s} s"
            time.sleep(0.01)
        return self.steps


def test_lockstep_across_hosts_with_a_link_down_for_half_a_second_equals_inprocess(
    hosts: dict[str, str], tmp_path: Path, scenario_file: ScenarioFile, processes: Processes
) -> None:
    """Router, world and agents each in their own namespace, in the secure topology; the agents'
    link down for 0.5 s mid-run: the run completes bit-identical to the in-process run. The
    lease is 2 s, twice the cut and more: a cut's silence outlasts the cut (the keep-alive's
    phase, TCP's backoff), and past the lease the robots leave (docs/decisions.md, "A lease of
    1 s"). An outsider in a fourth namespace, which reaches the router's port, with the run's
    CA certificate (as a leak would give) but no credentials, opens no session by tcp/ or
    tls/: it reads nothing and publishes nothing."""
    run = Hosts(hosts, processes, tmp_path, lease_s=2.0)
    toml = scenario_file(duration_s=30.0)
    out = tmp_path / "run.npz"
    run.router()
    host, port = hosts["ip-b"], run.port
    connect = f"import socket; socket.create_connection(({host!r}, {port}), timeout=2).close()"
    reach = run.start("b", "-c", connect)
    ca = str(run.folder / "router" / "ca.pem")
    outsider = run.start("b", MEMBER, "outsider", f"tls/{host}:{port}", ca)
    watcher = run.watcher()
    world = run.member("w", "world", "world", "--scenario", str(toml), "--out", str(out))
    agents = [run.member("a", f"robot-{j}", "agents", "--robot", str(j)) for j in range(3)]
    reference = run_inprocess(load_scenario(toml))
    cut_at = watcher.wait_steps(3)
    run.link("a", "down")
    time.sleep(0.5)
    run.link("a", "up")
    code, stdout, stderr = finish(world, 60)
    assert code == 0, stderr
    assert cut_at < 150 and "complete, 150 of 150 steps" in stdout, (cut_at, stdout)
    for agent in agents:
        agent_code, _, agent_err = finish(agent, 30)
        assert agent_code == 0, agent_err
    assert_same_record(RunRecord.load(out), reference)
    assert finish(reach, 20)[0] == 0  # so the refusal is the credentials' doing
    outsider_code, outsider_out, outsider_err = finish(outsider, 30)
    assert outsider_code == 0, outsider_err
    assert json.loads(outsider_out) == {"opened": [], "received": 0}


def test_realtime_across_hosts_a_long_cut_then_the_router_killed_restarted_and_lost(
    hosts: dict[str, str], tmp_path: Path, scenario_file: ScenarioFile, processes: Processes
) -> None:
    """In real time, secure: agent 2's host cut off for 5 s (longer than the agents' grace for
    the world, 2 x lease + 1 = 3 s); then the router SIGKILLed and restarted on the same
    endpoint 0.5 s later (the run goes on); then SIGKILLed for good (the world stops after its
    grace: exit 1, the router named, the record of the steps done marked incomplete)."""
    run = Hosts(hosts, processes, tmp_path)
    toml = scenario_file(duration_s=60.0)
    out = tmp_path / "run.npz"
    router = run.router()
    watcher = run.watcher()
    world = run.member(
        "w", "world", "world", "--scenario", str(toml), "--out", str(out), "--mode", "realtime"
    )
    agents = [run.member("a", f"robot-{j}", "agents", "--robot", str(j)) for j in range(2)]
    agents.append(run.member("b", "robot-2", "agents", "--robot", "2"))
    cut_at = watcher.wait_steps(5)
    run.link("b", "down")
    time.sleep(5.0)
    run.link("b", "up")
    back_at = watcher.wait_steps(cut_at + 30)  # 6 s of run time
    os.killpg(router.pid, signal.SIGKILL)
    router.wait(timeout=10)
    time.sleep(0.5)
    router = run.router()
    killed_at = watcher.wait_steps(back_at + 5, timeout_s=20)  # the run went on
    os.killpg(router.pid, signal.SIGKILL)
    router.wait(timeout=10)
    start = time.monotonic()
    code, stdout, stderr = finish(world, 30)
    took_s = time.monotonic() - start
    assert code == 1, stderr
    assert "lost the router before step" in stderr and took_s < 10, (took_s, stderr)
    assert "INCOMPLETE" in stdout
    record = RunRecord.load(out)
    assert "lost the router" in str(record.incomplete)
    done = len(record.inputs)
    assert killed_at <= done < 300, (killed_at, done)
    missing = record.input_missing
    # robot 2 lost during the cut (its agent gave up on the world after 3 s: exit 1), the others
    # served to the end of the steps done, but for the router's restart
    assert missing[cut_at + 10 : cut_at + 20, 2].all()
    assert missing[back_at:done, 2].all()
    assert missing[cut_at:back_at, :2].sum() <= 3  # a real-time miss now and then, on 2 cores
    codes = [finish(agent, 30)[0] for agent in agents]
    assert codes == [1, 1, 1], codes
