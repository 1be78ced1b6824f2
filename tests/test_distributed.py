"""The distributed runtime on real processes: loopback only, unique ports, multicast off.

Every run is checked against the in-process loop (computed here, in this process), which is the
independent answer: in lockstep mode the two records must be bit-identical but for wall times.
"""

from __future__ import annotations

import json
import os
import re
import signal
import stat
import subprocess
import tempfile
import time
from pathlib import Path

import pytest
from helpers import (
    ROOT,
    Processes,
    ScenarioFile,
    Stderr,
    assert_same_record,
    child_pid,
    finish,
    group_gone,
)

from agents.inprocess import run_inprocess
from world.model.record import RunRecord
from world.model.scenario import Scenario
from world.model.scenario_file import load_scenario, with_overrides
from world.runtime.cores import agent_cores, usable_cpus
from world.runtime.session import UNIX_SOCKET
from world.runtime.spawn import remove_orphaned_folders

# ---------------------------------------------------------------------------------------------
# Equivalence


def test_three_robots_over_zenoh_equal_inprocess(
    tmp_path: Path, scenario_file: ScenarioFile, processes: Processes
) -> None:
    toml = scenario_file()
    out = tmp_path / "run.npz"
    # a checkpoint after every step: they change nothing, and the final record replaces them
    code, stdout, stderr = processes.run_launcher(
        "--scenario", str(toml), "--out", str(out), "--checkpoint", "0.001"
    )
    assert code == 0, stderr
    assert "run id" in stdout and "E_T" in stdout
    assert re.search(
        r"memory +\d+ MiB resident, \d+ MiB proportional per agent \(medians of 3\)", stdout
    )
    assert re.search(r"agents' CPU +[1-9]\d* µs per robot-generation, all threads\n", stdout)
    assert_same_record(RunRecord.load(out), run_inprocess(load_scenario(toml)))


def test_a_cold_cache_is_compiled_in_a_child_then_loaded_by_the_launcher(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The agents fork from the launcher: a compile there would leave the compiler's heap in
    each of them, so it runs in a forked child, and the launcher loads what it cached."""
    from agents.runtime import agent
    from scripts import distributed
    from world.model.scenario_file import default_scenario

    seen = tmp_path / "warm-ups"

    def warm_up(scenario: Scenario, robot: int) -> None:
        with seen.open("a") as out:
            out.write(f"{os.getpid()}\n")

    monkeypatch.setattr(agent, "warm_up", warm_up)
    monkeypatch.setattr(distributed, "_kernels_cached", lambda: False)
    distributed.compile_kernels(default_scenario(3))
    child, launcher = seen.read_text().split()
    assert int(launcher) == os.getpid() and int(child) != os.getpid()
    monkeypatch.setattr(distributed, "_kernels_cached", lambda: True)
    seen.unlink()
    distributed.compile_kernels(default_scenario(3))
    assert seen.read_text().split() == [str(os.getpid())]


@pytest.mark.slow
def test_paper_scenario_first_10_s_over_zenoh_equals_inprocess(
    tmp_path: Path, processes: Processes
) -> None:
    out = tmp_path / "paper.npz"
    proc = processes.launch("--duration", "10", "--out", str(out))
    reference = run_inprocess(with_overrides(Scenario(), duration_s=10.0))  # while it runs
    code, _, stderr = finish(proc, timeout_s=240)
    assert code == 0, stderr
    assert_same_record(RunRecord.load(out), reference)


# ---------------------------------------------------------------------------------------------
# Isolation and the multi-host shape


def test_two_runs_on_one_router_do_not_interfere(
    tmp_path: Path, scenario_file: ScenarioFile, processes: Processes, endpoint: str
) -> None:
    toml = scenario_file(duration_s=1.4)
    router = processes.start("-m", "world.router", "--listen", endpoint)
    try:
        runs = {
            seed: processes.launch(
                *("--scenario", str(toml), "--seed", str(seed)),
                *("--out", str(tmp_path / f"run{seed}.npz")),
                *("--connect", endpoint, "--run-id", f"iso-{seed}"),
                listen=False,
            )
            for seed in (1, 2)
        }
        for seed, proc in runs.items():
            code, _, stderr = finish(proc)
            assert code == 0, stderr
            reference = run_inprocess(with_overrides(load_scenario(toml), seed=seed))
            assert_same_record(RunRecord.load(tmp_path / f"run{seed}.npz"), reference)
    finally:
        os.killpg(router.pid, signal.SIGINT)
        code, stdout, _ = finish(router, timeout_s=10)
    assert code == 0 and "router listening" in stdout


def test_world_router_and_client_agents_that_know_only_endpoint_run_id_index(
    tmp_path: Path, scenario_file: ScenarioFile, processes: Processes, endpoint: str
) -> None:
    toml = scenario_file()
    out = tmp_path / "run.npz"
    run_id = "multi-host"
    world = processes.start(
        *("-m", "world", "--run-id", run_id, "--scenario", str(toml)),
        *("--out", str(out), "--router", endpoint),
    )
    agent = ("-m", "agents", "--connect", endpoint, "--run-id", run_id, "--robot")
    agents = [processes.start(*agent, str(j)) for j in range(3)]
    stranger = processes.start(*agent, "7")
    code, _, stderr = finish(stranger)
    assert code == 2 and "robots 0..2, got 7" in stderr
    for proc in [*agents, world]:
        code, _, stderr = finish(proc)
        assert code == 0, stderr
    assert_same_record(RunRecord.load(out), run_inprocess(load_scenario(toml)))


# ---------------------------------------------------------------------------------------------
# Bad input on the wire


def test_rogue_publisher_changes_nothing_and_every_message_is_counted(
    tmp_path: Path, scenario_file: ScenarioFile, processes: Processes, endpoint: str
) -> None:
    # 200 cheap steps: forked agents are ready within a second, and the rogue must see them
    toml = scenario_file(duration_s=40.0, particles=4, generations=4)
    scenario = load_scenario(toml)
    resolved = tmp_path / "resolved.json"
    resolved.write_text(scenario.to_json())
    out = tmp_path / "run.npz"
    run_id = "rogue-target"
    launcher = processes.launch(
        *("--scenario", str(toml), "--out", str(out)),
        *("--listen", endpoint, "--run-id", run_id),
        listen=False,
    )
    rogue = processes.start(
        str(ROOT / "tests" / "rogue_publisher.py"),
        *("--connect", endpoint, "--run-id", run_id, "--scenario", str(resolved)),
    )
    code, _, stderr = finish(launcher)
    assert code == 0, stderr
    code, stdout, rogue_err = finish(rogue)
    assert code == 0, rogue_err
    report = json.loads(stdout)
    print(f"the rogue sent its garbage by step {report['sent_by_step']} of {scenario.step_count}")
    assert report["sent_by_step"] <= scenario.step_count - 20, "the rogue was too late to judge"

    record = RunRecord.load(out)
    assert_same_record(record, run_inprocess(scenario), ignore=frozenset({"dropped_messages"}))
    expected = 0
    for key, count in report["sent"].items():
        match = re.search(r"/robot/(\d+)/(state|best|input)$", key)
        if match is None:
            continue  # telemetry, scenario, reference: nobody of the run subscribes
        j, kind = int(match.group(1)), match.group(2)
        if j >= scenario.robot_count:
            continue
        listeners = {
            "state": 1 + len(scenario.neighbors[j]),  # the robot and its neighbours
            "best": sum(j in nbrs for nbrs in scenario.neighbors),
            "input": 1,  # the world
        }[kind]
        expected += count * listeners
    assert expected > 100
    assert int(record.dropped_messages) == expected
    assert "dropped a bad payload" in stderr  # logged, once per source


# ---------------------------------------------------------------------------------------------
# Stopping and dying


def test_sigint_to_the_group_stops_every_process_and_leaves_a_complete_record(
    tmp_path: Path, scenario_file: ScenarioFile, processes: Processes
) -> None:
    toml = scenario_file(duration_s=40.0, particles=8, generations=10)
    out = tmp_path / "run.npz"
    launcher = processes.launch("--scenario", str(toml), "--out", str(out))
    stderr = Stderr(launcher)
    stderr.wait_steps(3)
    os.killpg(launcher.pid, signal.SIGINT)
    sent = time.perf_counter()
    code = launcher.wait(timeout=10)
    assert time.perf_counter() - sent < 5.0
    assert code == 130, stderr.text[-2000:]
    assert group_gone(launcher.pid)
    record = RunRecord.load(out)
    steps = len(record.inputs)
    scenario = load_scenario(toml)
    assert 3 <= steps < scenario.step_count
    assert f"record of {steps} steps" in stderr.text
    assert str(record.incomplete) == "stopped by SIGINT"  # the steps done, and why no more
    reference = run_inprocess(with_overrides(scenario, duration_s=steps * scenario.run.dt_s))
    assert_same_record(record, reference, ignore=frozenset({"scenario", "incomplete"}))


def launched_to_step_2(
    tmp_path: Path, scenario_file: ScenarioFile, processes: Processes, *options: str
) -> tuple[subprocess.Popen[str], Stderr]:
    """A launcher on a 40 s scenario (its record tmp_path/run.npz), once two steps are done."""
    toml = scenario_file(duration_s=40.0, particles=8, generations=10)
    out = str(tmp_path / "run.npz")
    launcher = processes.launch("--scenario", str(toml), "--out", out, *options)
    stderr = Stderr(launcher)
    stderr.wait_steps(2)
    return launcher, stderr


def test_a_killed_agent_is_named_and_the_launcher_exits_nonzero(
    tmp_path: Path, scenario_file: ScenarioFile, processes: Processes
) -> None:
    launcher, stderr = launched_to_step_2(tmp_path, scenario_file, processes)
    victim = child_pid(launcher.pid, "--robot\x001\x00")
    os.kill(victim, signal.SIGKILL)
    code = launcher.wait(timeout=15)
    stderr.thread.join(timeout=5)
    assert code == 1
    assert f"agent 1 (pid {victim}) was killed by SIGKILL" in stderr.text
    assert group_gone(launcher.pid)


def test_the_agents_of_a_loopback_mesh_link_by_unix_sockets_in_the_runs_private_folder(
    tmp_path: Path, scenario_file: ScenarioFile, processes: Processes
) -> None:
    launcher, stderr = launched_to_step_2(tmp_path, scenario_file, processes)
    sockets = []
    for j in range(3):
        agent = child_pid(launcher.pid, "--robot\x00" + str(j) + "\x00")
        args = Path(f"/proc/{agent}/cmdline").read_bytes().decode().replace("\0", " ").split()
        sockets.append(Path(args[args.index("--listen") + 1].removeprefix(UNIX_SOCKET)))
    folder = sockets[0].parent
    assert [s.name for s in sockets] == ["robot-0.sock", "robot-1.sock", "robot-2.sock"]
    assert all(s.parent == folder and stat.S_ISSOCK(s.stat().st_mode) for s in sockets)
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700  # no other user reaches the agents
    # The rounds ran, so each pair of agents is linked (peers do not route for each other), and
    # an agent listens on nothing else: those links are Unix ones. /proc/net/unix names the
    # connected ones (state 03) by the listener's path.
    rows = [line.split() for line in Path("/proc/net/unix").read_text().splitlines()[1:]]
    linked = [r[7] for r in rows if len(r) == 8 and r[5] == "03" and Path(r[7]).parent == folder]
    assert len(linked) >= 3, linked
    launcher.send_signal(signal.SIGINT)
    assert launcher.wait(timeout=30) == 130
    stderr.thread.join(timeout=5)
    assert not folder.exists()


def test_a_loopback_mesh_links_each_agent_to_the_world_and_its_neighbours_only(
    tmp_path: Path,
) -> None:
    from scripts.launch import build_parser
    from scripts.network import Network

    network = Network.from_args(build_parser().parse_args([]))
    links = network.agent_links(6, tmp_path)
    assert links == [f"{UNIX_SOCKET}{tmp_path.resolve()}/robot-{j}.sock" for j in range(6)]
    assert network.world == ("--listen", network.endpoint, "--no-gossip")
    argv = network.agent_argv(0, links, (1, 5))
    assert argv == [
        *("--peer", network.endpoint, "--no-gossip", "--listen", links[0]),
        *("--peer", links[1], "--peer", links[5]),
    ]
    # The launcher is a client of the world, which routes every agent's tokens to it.
    assert network.launcher_config(1.0).get_json("mode") == '"client"'
    # Across hosts the launcher cannot name the links: gossip finds them.
    across = Network.from_args(build_parser().parse_args(["--listen", "tcp/0.0.0.0:7447"]))
    assert "--no-gossip" not in across.world + across.agent
    assert across.agent_links(6, tmp_path) is None
    assert across.agent_argv(0, None, (1, 5)) == ["--peer", "tcp/0.0.0.0:7447"]


def test_pinned_agents_outnumbering_the_cores_each_run_on_one_core_every_thread(
    tmp_path: Path, scenario_file: ScenarioFile, processes: Processes
) -> None:
    cpus = usable_cpus()[:2]
    if len(cpus) < 2:
        pytest.skip("one CPU: there is nothing to place")
    own = os.sched_getaffinity(0)
    os.sched_setaffinity(0, cpus)  # the launcher inherits two cores: three agents outnumber them
    try:
        launcher, stderr = launched_to_step_2(tmp_path, scenario_file, processes, "--pin", "always")
    finally:
        os.sched_setaffinity(0, own)
    expected = agent_cores(3, cpus)
    assert expected == [cpus[0], cpus[1], None]
    for j, core in enumerate(expected):
        agent = child_pid(launcher.pid, "--robot\x00" + str(j) + "\x00")
        threads = [int(t) for t in os.listdir(f"/proc/{agent}/task")]
        assert len(threads) > 2  # Zenoh's threads too, started after the pin
        allowed = {frozenset(os.sched_getaffinity(t)) for t in threads}
        assert allowed == {frozenset([core] if core is not None else cpus)}, (j, allowed)
    launcher.send_signal(signal.SIGINT)
    assert launcher.wait(timeout=30) == 130
    stderr.thread.join(timeout=5)


def test_a_sigkilled_launchers_folder_is_removed_by_the_next_launch(
    tmp_path: Path, scenario_file: ScenarioFile, processes: Processes
) -> None:
    """SIGKILL cleans nothing up: the launcher's scenario folder (with --router, its private
    keys) stays until a later launch finds its pid gone (once it stayed for good)."""
    launcher, _ = launched_to_step_2(tmp_path, scenario_file, processes)
    left = list(Path(tempfile.gettempdir()).glob(f"ccmpc-run-{launcher.pid}-*"))
    assert len(left) == 1 and (left[0] / "scenario.json").is_file()
    os.killpg(launcher.pid, signal.SIGKILL)
    launcher.wait(timeout=10)
    deadline = time.perf_counter() + 10
    while not group_gone(launcher.pid):
        assert time.perf_counter() < deadline
        time.sleep(0.05)
    assert left[0].is_dir()
    assert left[0] in remove_orphaned_folders()
    assert not left[0].exists()


def test_a_sigkilled_world_leaves_its_last_checkpoint_as_the_record(
    tmp_path: Path, scenario_file: ScenarioFile, processes: Processes
) -> None:
    """A world killed outright writes nothing at its end: its checkpoints hold the steps."""
    out = tmp_path / "run.npz"
    launcher, stderr = launched_to_step_2(tmp_path, scenario_file, processes, "--checkpoint", "0.1")
    deadline = time.perf_counter() + 30
    while not out.exists():
        assert time.perf_counter() < deadline, stderr.text
        time.sleep(0.02)
    world = child_pid(launcher.pid, "-m\x00world\x00")
    os.kill(world, signal.SIGKILL)
    code = launcher.wait(timeout=30)
    stderr.thread.join(timeout=5)
    assert code == 1, stderr.text
    assert f"world (pid {world}) was killed by SIGKILL" in stderr.text
    assert "the world's last checkpoint" in stderr.text and str(out) in stderr.text
    record = RunRecord.load(out)
    assert 1 <= len(record.inputs) < 200
    assert str(record.incomplete).startswith("the world's last checkpoint, after step")
    assert group_gone(launcher.pid)


def test_when_every_robot_is_gone_the_world_fails_and_keeps_the_steps_done(
    tmp_path: Path, scenario_file: ScenarioFile, processes: Processes
) -> None:
    out = tmp_path / "run.npz"
    launcher, stderr = launched_to_step_2(tmp_path, scenario_file, processes, "--lease", "0.5")
    for j in range(3):
        os.kill(child_pid(launcher.pid, f"--robot\x00{j}\x00"), signal.SIGKILL)
    code = launcher.wait(timeout=30)
    stderr.thread.join(timeout=5)
    assert code == 1, stderr.text
    assert "every robot left the run before step" in stderr.text
    steps = len(RunRecord.load(out).inputs)
    assert 2 <= steps < 200, steps  # the steps done, not a complete-looking record
    assert group_gone(launcher.pid)


# ---------------------------------------------------------------------------------------------
# Bad input on the command line


@pytest.mark.parametrize(
    ("module", "args", "message"),
    [
        ("scripts.launch", ["--connect", "nowhere"], "endpoint"),
        ("scripts.launch", ["--listen", "tcp/127.0.0.1:99999"], "endpoint"),
        ("scripts.launch", ["--run-id", "a/b"], "run id"),
        ("scripts.launch", ["--startup-timeout", "0"], "--startup-timeout"),
        ("scripts.launch", ["--mode", "realtime", "--lead-in", "-1"], "--lead-in: must"),
        ("world", ["--run-id", "r", "--mode", "realtime", "--lead-in", "11"], "[0, 10]"),
        ("scripts.launch", ["--lead-in", "0.5"], "--lead-in: only with --mode realtime"),
        ("world", ["--run-id", "r", "--router", "tcp/x"], "endpoint"),
        ("world", ["--run-id", "r", "--scenario", "/no/such.toml"], "cannot read"),
        ("agents", ["--run-id", "r", "--robot", "-1"], "--robot"),
        ("agents", ["--run-id", "r*", "--robot", "0"], "run id"),
        (
            "agents",
            ["--run-id", "r", "--robot", "0", "--connect", "tcp/127.0.0.1:7447", "--no-gossip"],
            "--no-gossip: only for peer mode",
        ),
    ],
)
def test_bad_input_is_one_line_and_exit_code_2(
    processes: Processes, module: str, args: list[str], message: str
) -> None:
    code, _, stderr = finish(processes.start("-m", module, *args), timeout_s=60)
    assert code == 2
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], stderr
