"""Realtime mode and crashes on real processes: deadlines, SIGKILL (with and without restart),
SIGSTOP past the lease. Loopback, unique ports, multicast off; wall-clock by nature, so short.

Assertions are about the protocol (a step is never late by a period, a dead robot halts, a
restarted or resumed one rejoins), with margins for a loaded 2-core machine.
"""

from __future__ import annotations

import dataclasses
import gc
import os
import signal
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from helpers import LEASE_S, Processes, ScenarioFile, assert_complete, child_pid, group_gone
from mailboxes import (
    BUDGET_S,
    deliver,
    mailbox_with_neighbours,
    plan_numbered,
    robot_0_mailbox,
    timed_round,
)
from recordings import read_rrd, verify

from agents.runtime.mailbox import Mailbox
from agents.runtime.options import AgentOptions, resolved
from scripts.cli import find_child
from viz import recording as rec
from world.model.convergence import THRESHOLD
from world.model.record import RunRecord
from world.model.scenario_file import default_scenario
from world.runtime.options import DEFAULT_MAX_LAG, POLISH_MAX_LAG
from world.runtime.process import LEAD_IN_PERIODS
from world.runtime.session import RunFailedError, freeze_heap
from world.runtime.wire import encode_best, encode_state

SWARM = {"particles": 12, "generations": 40}  # the small realtime scenario's
DT_S = 0.2


# An input misses its tick when a process is held up for longer than the agents' margin (30 ms
# of a 200 ms step). These tests' runs leave the two cores partly idle, so with the suite alone
# on the machine only the hypervisor holds one up that long: 30 ms of one core is 7.5 % of the
# two cores' step. The tests judge the protocol: a miss counts against it unless the
# hypervisor took at least this share of the machine in that step or the one before.
STOLEN_EXPLAINS = 0.02


def unexplained(missed: np.ndarray, record: RunRecord) -> np.ndarray:
    """(step, robot) pairs of missed (K, M) in steps where the host's steal does not explain
    a miss (off Linux, where nothing is measured, none is explained)."""
    stolen = np.nan_to_num(record.cpu_stolen, nan=0.0)
    around = np.maximum(stolen, np.concatenate([[0.0], stolen[:-1]]))
    return np.argwhere(missed & (around < STOLEN_EXPLAINS)[:, None])


def longest_run(flags: np.ndarray) -> tuple[int, int]:
    """[start, stop) of the longest run of True in a 1-D bool array; (0, 0) if there is none."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], flags.astype(np.int8), [0]])))
    if not edges.size:
        return 0, 0
    starts, stops = edges[0::2], edges[1::2]
    i = int(np.argmax(stops - starts))
    return int(starts[i]), int(stops[i])


def fault_window(record: RunRecord, robot: int) -> tuple[int, int]:
    """[start, stop) of the robot's longest run without input, the fault's; every other
    input that missed its tick (any robot's) must be one the host's steal explains."""
    start, stop = longest_run(record.input_missing[:, robot])
    others = record.input_missing.copy()
    others[start:stop, robot] = False
    assert not unexplained(others, record).size, unexplained(others, record)
    assert others.mean() <= 0.01, others.mean()
    return start, stop


def test_realtime_paper_scenario_meets_its_deadlines(tmp_path: Path, processes: Processes) -> None:
    """The paper's scenario for 20 s in real time with 5 agents: every input by its tick."""
    record = processes.run_realtime(tmp_path / "run.npz", "--duration", "20", timeout_s=150)
    assert_complete(record, 100)
    hit = float(record.deadline_met.mean())
    gens = record.generations
    print(f"deadline hit rate {hit:.3f}, generations mean {gens.mean():.1f} min {gens.min()}")
    # The world had every robot's input at every tick (measured on an idle machine: every
    # deadline met, 95.8 generations on average, min 85), but where the host's steal explains
    # a miss, and those at most 1 % of the robot-steps.
    missed = record.input_missing | ~record.deadline_met
    assert not unexplained(missed, record).size, unexplained(missed, record)
    assert missed.mean() <= 0.01 and hit >= 0.99, np.argwhere(missed)
    assert record.tick_late_s.max() < DT_S
    assert (gens >= 1).all() and record.repaired.mean() > 0.5
    # Each applied report's arrival before the tick it was due at, as the world timed it (one
    # stamped after it is late, even if the world found it queued); step 0's states went out
    # a lead-in of two periods before its tick.
    slack = record.input_slack_s
    due_s = np.full((len(slack), 1), DT_S)
    due_s[0] = (1 + LEAD_IN_PERIODS) * DT_S
    timed = (slack >= 0) & (slack < due_s)
    assert (timed | missed).all(), np.argwhere(~(timed | missed))


def kill_at_5_s(
    processes: Processes, scenario_file: ScenarioFile, out: Path, *extra: str, duration: float
) -> tuple[RunRecord, str, int, int]:
    toml = scenario_file(duration_s=duration, **SWARM)
    proc, stderr = processes.launch_realtime(out, "--scenario", str(toml), *extra)
    stderr.wait_steps(25, timeout_s=90)  # t = 5 s
    victim = child_pid(proc.pid, "--robot\x001\x00")
    os.kill(victim, signal.SIGKILL)
    code = proc.wait(timeout=duration + 60)
    stderr.thread.join(timeout=5)
    assert group_gone(proc.pid)
    return RunRecord.load(out), stderr.text, code, victim


def test_sigkill_at_5_s_the_run_goes_on_and_the_robot_halts(
    tmp_path: Path, scenario_file: ScenarioFile, processes: Processes
) -> None:
    out = tmp_path / "run.npz"
    record, text, code, victim = kill_at_5_s(processes, scenario_file, out, duration=9.0)
    assert code == 1 and f"agent 1 (pid {victim}) was killed by SIGKILL" in text
    assert_complete(record, 45)
    assert record.tick_late_s.max() < DT_S
    killed, end = fault_window(record, 1)
    assert killed >= 24 and end == 45, (killed, end)  # from the kill to the end
    assert np.array_equal(np.isnan(record.input_slack_s), record.input_missing)
    # Its tail runs out: the robot stands still within a horizon of the kill.
    assert (record.inputs[killed + 10 :, 1] == 0).all()
    others = [0, 2]
    # The others keep to the desired points that their neighbours' true states give (robot 1's
    # is where it stopped): from the kill on, e_j's position part stays small (measured over
    # ten runs, three beside a one-core busy loop: 0.19 to 0.49). Its heading part is bounded
    # by construction ((N_j + mu_j) pi, a sum of wrapped differences) and exceeds pi in the
    # start's turns, so it is no test of divergence.
    after = np.abs(record.error_robot[killed:, others, :2])
    print(f"killed at step {killed}; the others' e_j position part after it: max {after.max():.3f}")
    assert after.max() < 1.0, f"e_j position part after the kill: max {after.max():.3f}"


def test_sigkill_with_restart_rejoins_and_converges_again(
    tmp_path: Path, scenario_file: ScenarioFile, processes: Processes
) -> None:
    out = tmp_path / "run.npz"
    record, text, code, _ = kill_at_5_s(processes, scenario_file, out, "--restart", duration=16.0)
    assert code == 0, text[-3000:]
    assert "restarted agent 1" in text
    assert_complete(record, 80)
    assert record.tick_late_s.max() < DT_S
    killed, rejoined = fault_window(record, 1)
    assert killed >= 24 and rejoined > killed, ("the kill left no trace", killed, rejoined)
    assert rejoined < 70, rejoined
    after = record.error[rejoined:]
    print(f"no input at steps {killed}-{rejoined - 1}; after the rejoin e(t) min {after.min():.3f}")
    assert after.min() <= THRESHOLD, f"e(t) after the rejoin: min {after.min():.3f}"


def test_sigstop_for_twice_the_lease_is_detected_survived_and_rejoined(
    tmp_path: Path, scenario_file: ScenarioFile, processes: Processes
) -> None:
    out = tmp_path / "run.npz"
    toml = scenario_file(duration_s=16.0, **SWARM)
    proc, stderr = processes.launch_realtime(out, "--scenario", str(toml))
    stderr.wait_steps(15, timeout_s=90)
    victim = child_pid(proc.pid, "--robot\x002\x00")
    os.kill(victim, signal.SIGSTOP)
    stopped_at = time.perf_counter()
    time.sleep(2 * LEASE_S)
    os.kill(victim, signal.SIGCONT)
    frozen_s = time.perf_counter() - stopped_at
    code = proc.wait(timeout=90)
    stderr.thread.join(timeout=5)
    assert code == 0, stderr.text[-3000:]  # survived: it exited cleanly at the end
    assert "robot 2 left the run" in stderr.text  # detected by its lease
    assert group_gone(proc.pid)
    record = RunRecord.load(out)
    assert_complete(record, 80)
    frozen, resumed = fault_window(record, 2)
    without_s = (resumed - frozen) * DT_S
    assert frozen >= 14 and without_s > max(LEASE_S, frozen_s - 2 * DT_S), (frozen, resumed)
    assert without_s < frozen_s + 3 * LEASE_S and resumed < 76, (frozen, resumed)  # rejoined
    print(f"frozen {frozen_s:.2f} s, robot 2 without input for {without_s:.1f} s")


@pytest.mark.parametrize(
    ("sig", "state"),
    [(signal.SIGINT, "running"), (signal.SIGTERM, "agent frozen"), (signal.SIGTERM, "starting")],
)
def test_a_signal_ends_a_realtime_run_within_5_s_with_a_complete_record_and_a_valid_rrd(
    tmp_path: Path,
    scenario_file: ScenarioFile,
    processes: Processes,
    sig: signal.Signals,
    state: str,
) -> None:
    """Ctrl-C (SIGINT to the whole group) mid-run; `kill` (SIGTERM to the launcher alone) while
    an agent is SIGSTOPped, or while the processes are still starting: every process is gone
    within 5 s, the record holds the steps done and the recording the same steps."""
    rrd, out = tmp_path / "run.rrd", tmp_path / "run.npz"
    toml = scenario_file(duration_s=60.0, **SWARM)
    proc, stderr = processes.launch_realtime(out, "--scenario", str(toml), "--save", str(rrd))
    if state == "starting":
        # Once the launcher has started its children, which are importing or connecting.
        deadline = time.perf_counter() + 60
        while find_child(proc.pid, "agents") is None:
            assert time.perf_counter() < deadline and proc.poll() is None, stderr.text[-2000:]
            time.sleep(0.05)
    else:
        stderr.wait_steps(10, timeout_s=90)
    if state == "agent frozen":
        os.kill(child_pid(proc.pid, "--robot\x001\x00"), signal.SIGSTOP)
        time.sleep(0.5)
    if state == "running":
        os.killpg(proc.pid, sig)
    else:
        proc.send_signal(sig)
    sent = time.perf_counter()
    code = proc.wait(timeout=30)
    stopped_s = time.perf_counter() - sent
    stderr.thread.join(timeout=5)
    assert code == 130, stderr.text[-3000:]
    assert stopped_s < 5.0 and group_gone(proc.pid), f"stopped after {stopped_s:.2f} s"
    print(f"{state}: stopped {stopped_s:.2f} s after {sig.name}")
    if state == "starting" and "no record" in stderr.text:
        assert not out.exists()  # the world had not started: there was nothing to record
        return
    record = RunRecord.load(out)
    steps = len(record.inputs)
    assert f"record of {steps} steps" in stderr.text
    assert state == "starting" or steps >= 10
    assert_complete(record, steps)
    if steps:
        verify(rrd)
        logged = read_rrd(rrd).get(f"/{rec.ERROR_FORMATION}")
        # Every step the world applied is in the recording (it is published as it is applied).
        assert logged is not None and logged.steps == list(range(steps)), steps


def deadline_of_a_state(*, since_tick_s: float | None, busy_s: float) -> tuple[float, float, float]:
    """A realtime Mailbox of robot 0 gets its state of step 0 (sent since_tick_s after the
    tick) through a timed callback, and handles it busy_s later: (before, deadline, after),
    before and after bracketing the callback."""
    mailbox = robot_0_mailbox(AgentOptions(mode="realtime"))
    inbox, stop = mailbox.inbox, mailbox.stop
    state = np.array(default_scenario().initial[0])
    sample = SimpleNamespace(payload=encode_state(0, 0, state, since_tick_s=since_tick_s))
    before = time.perf_counter()
    inbox.on_timed_sample(("state", 0))(sample)
    after = time.perf_counter()
    time.sleep(busy_s)
    mailbox.handle(inbox.get(stop))
    mailbox.begin_step()
    assert mailbox.deadline is not None
    return before, mailbox.deadline, after


def test_a_deadline_counts_from_the_receipt_of_the_state() -> None:
    """A main loop that gets to its state late (still finishing a generation) must not move
    its deadline past the world's tick: the deadline counts from the Zenoh callback's stamp."""
    before, deadline, after = deadline_of_a_state(since_tick_s=None, busy_s=0.05)
    budget = default_scenario().run.dt_s - AgentOptions().margin_s
    assert before + budget <= deadline <= after + budget


def test_a_deadline_counts_from_the_tick_when_the_state_left_after_it() -> None:
    """With many robots the world's states go out one by one; the last robot's deadline must
    still be the world's (its tick + dt), not its own state's arrival + dt."""
    before, deadline, after = deadline_of_a_state(since_tick_s=0.04, busy_s=0.0)
    budget = default_scenario().run.dt_s - AgentOptions().margin_s - 0.04
    assert before + budget <= deadline <= after + budget


def test_a_deadline_counts_from_the_tick_when_the_state_left_before_it() -> None:
    """Step 0's states go out a lead-in before its tick: the deadline is that much later."""
    before, deadline, after = deadline_of_a_state(since_tick_s=-0.15, busy_s=0.0)
    budget = default_scenario().run.dt_s - AgentOptions().margin_s + 0.15
    assert before + budget <= deadline <= after + budget


def test_step_0_has_a_lead_in_before_its_tick(
    tmp_path: Path, scenario_file: ScenarioFile, processes: Processes
) -> None:
    """With --lead-in 1.0 the first reports are due 1.2 s after the first states: more than a
    period before their deadline even if the first step's rounds wait their whole budget (40
    generations x 10 ms), which no report of a later step can be."""
    toml = scenario_file(duration_s=1.0, **SWARM)
    record = processes.run_realtime(
        tmp_path / "run.npz", "--scenario", str(toml), "--lead-in", "1.0", timeout_s=90
    )
    assert_complete(record, 5)
    assert record.deadline_met.all() and not record.input_missing.any()
    assert (record.input_slack_s[0] > DT_S).all(), record.input_slack_s[0]
    assert record.tick_late_s.max() < DT_S


@pytest.mark.parametrize(("optimizer", "lag"), [("ccpso", DEFAULT_MAX_LAG), ("sqp", 0)])
def test_realtime_sqp_waits_for_every_exchange_by_default(optimizer: str, lag: int) -> None:
    """SQP's two exchanges are whole solves: with CCPSO's lag its rounds used the opening
    plans, and it cycled (E_T 2.90, not settled, against 2.70 and settled waiting)."""
    scenario = default_scenario(5)
    scenario = dataclasses.replace(
        scenario, mpc=dataclasses.replace(scenario.mpc, optimizer=optimizer)
    )
    assert resolved(AgentOptions(mode="realtime"), scenario).max_lag == lag
    assert resolved(AgentOptions(mode="realtime", max_lag=5), scenario).max_lag == 5
    assert resolved(AgentOptions(mode="lockstep"), scenario).max_lag is None


def test_the_last_generations_take_the_strict_lag() -> None:
    """The swarm's rounds may lag by max_lag; those of the last polish_generations of the L by
    at most POLISH_MAX_LAG: the Jacobi rounds that settle the game need fresh bests."""
    scenario = default_scenario()  # L = 100, polish in the last 10
    mailbox = robot_0_mailbox(resolved(AgentOptions(mode="realtime"), scenario))
    lags = [mailbox.round_lag(n) for n in (1, 50, 90, 91, 100)]
    assert lags == [DEFAULT_MAX_LAG] * 3 + [POLISH_MAX_LAG] * 2
    tight = robot_0_mailbox(AgentOptions(mode="realtime", max_lag=1))
    assert tight.round_lag(20) == 1 and tight.round_lag(95) == 1
    unpolished = dataclasses.replace(
        scenario, ccpso=dataclasses.replace(scenario.ccpso, polish_generations=0)
    )
    loose = robot_0_mailbox(AgentOptions(mode="realtime", max_lag=7), unpolished)
    assert loose.round_lag(95) == 7 and loose.round_lag(100) == 7


def test_a_realtime_round_uses_bests_within_the_lag_without_waiting() -> None:
    """Bounded staleness: a round of number l goes on at once while each neighbour's newest
    best of the step is at least l - max_lag, with that newest; an older one makes it wait
    (for the budget) and counts as stale."""
    options = AgentOptions(mode="realtime", round_budget_s=BUDGET_S, max_lag=2)
    mailbox = mailbox_with_neighbours(options)
    for sender in (1, 4):
        deliver(mailbox, sender, 0)
    deliver(mailbox, 1, 1)
    took_s, speeds = timed_round(mailbox, 2)  # wants number 0 or later: both have it
    assert took_s < BUDGET_S / 2
    assert speeds.tolist() == [0.01, 0.0]  # slots in neighbour order: 1 (its number 1), 4
    assert mailbox.stale == 0
    took_s, speeds = timed_round(mailbox, 3)  # wants number 1: robot 4 has only 0
    assert took_s >= BUDGET_S
    assert speeds.tolist() == [0.01, 0.0] and mailbox.stale == 1
    deliver(mailbox, 4, 2)
    took_s, speeds = timed_round(mailbox, 3)
    assert took_s < BUDGET_S / 2
    assert speeds.tolist() == [0.01, 0.02] and mailbox.stale == 1


def test_a_lockstep_round_waits_for_the_same_number() -> None:
    """Without a lag (lockstep), a round of number l uses number l only: an older best is used
    once the budget runs out, and counted stale."""
    mailbox = mailbox_with_neighbours(AgentOptions(round_budget_s=BUDGET_S))
    for sender in (1, 4):
        deliver(mailbox, sender, 0)
    took_s, speeds = timed_round(mailbox, 0)
    assert took_s < BUDGET_S / 2 and mailbox.stale == 0
    deliver(mailbox, 1, 1)
    took_s, speeds = timed_round(mailbox, 1)
    assert took_s >= BUDGET_S
    assert speeds.tolist() == [0.01, 0.0] and mailbox.stale == 1


def queue_best(mailbox: Mailbox, sender: int, number: int, k: int = 0) -> None:
    payload = encode_best(k, number, sender, plan_numbered(number, k))
    mailbox.inbox.on_sample(("best", sender))(SimpleNamespace(payload=payload))


def test_a_realtime_round_decodes_only_each_neighbours_newest_queued_best() -> None:
    """Of the bests queued from one neighbour only the last is decoded (a bad one before it
    is never read, so never counted); when the last is of the next step, or bad, the newest
    of this step before it is taken."""
    mailbox = mailbox_with_neighbours(AgentOptions(mode="realtime", round_budget_s=0.05))
    mailbox.inbox.on_sample(("best", 1))(SimpleNamespace(payload=b"not msgpack"))
    for number in (0, 1, 2):
        queue_best(mailbox, 1, number)
    queue_best(mailbox, 4, 0)
    queue_best(mailbox, 4, 1)
    queue_best(mailbox, 4, 7, k=1)  # robot 4 is already in the next step
    mailbox.drain()
    assert mailbox.step_newest_number(1) == 2 and mailbox.step_newest_number(4) == 1
    assert mailbox.drops.total == 0 and len(mailbox.next_bests) == 1
    assert mailbox.inbox.poll() is None
    queue_best(mailbox, 1, 3)
    mailbox.inbox.on_sample(("best", 1))(SimpleNamespace(payload=b"not msgpack"))
    mailbox.drain()
    assert mailbox.step_newest_number(1) == 3 and mailbox.drops.bad == 1


@pytest.mark.parametrize("max_lag", [None, 2])
def test_a_best_of_the_next_step_is_not_used_in_this_one(max_lag: int | None) -> None:
    """A neighbour already in step k + 1 has sent nothing of step k: this step's round falls
    back to what the neighbour sent before (here nothing: zeros), not to its next plan."""
    mode = "lockstep" if max_lag is None else "realtime"
    options = AgentOptions(mode=mode, round_budget_s=0.05, max_lag=max_lag)
    mailbox = mailbox_with_neighbours(options)
    deliver(mailbox, 4, 0)
    deliver(mailbox, 1, 5, k=1)
    _, speeds = timed_round(mailbox, 0)
    assert speeds.tolist() == [0.0, 0.0]
    mailbox.next_step()  # step 1: robot 1's early best is its newest now
    deliver(mailbox, 4, 0, k=1)
    _, speeds = timed_round(mailbox, 0)
    assert speeds.tolist() == pytest.approx([0.051, 0.001])
    # Lockstep asked for number 0 and got robot 1's 5 (the newest it has): stale.
    assert mailbox.stale == (1 if max_lag is None else 0)


def test_freeze_heap_leaves_a_full_collection_nothing_of_start_up_to_walk() -> None:
    """Start-up's objects (modules, compiled kernels, the session) are exempt from the
    collector's full passes, which otherwise stalled every agent in the same step."""
    long_lived = [[i] for i in range(1000)]
    try:
        freeze_heap()
        assert gc.get_freeze_count() >= len(long_lived)
        assert not gc.get_objects(generation=2)
    finally:
        gc.unfreeze()


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_a_second_state_of_one_step_fails_lockstep_and_is_dropped_in_realtime(mode: str) -> None:
    mailbox = robot_0_mailbox(AgentOptions(mode=mode))
    state = encode_state(0, 1, np.array([0.0, -3.0, 1.5]))
    mailbox.handle(("data", ("state", 1), state))
    if mode == "lockstep":
        with pytest.raises(RunFailedError, match="two states of step 0 for robot 1"):
            mailbox.handle(("data", ("state", 1), state))
    else:
        mailbox.handle(("data", ("state", 1), state))
        assert mailbox.drops.bad == 1
