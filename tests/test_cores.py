"""Which CPUs the launcher gives its agents, and the --cpus lists an agent takes."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from world.runtime.codec import WireError
from world.runtime.cores import agent_cores, describe_cores, parse_cpus, pins_agents, usable_cpus

# A fresh process (a restarted agent) whose threads run before it pins itself: numpy's BLAS
# pool starts at import. Prints each thread's CPUs after run_on.
PINNED_AFTER_IMPORTS = """
import os, sys, threading, time
import numpy
from world.runtime.cores import run_on
threading.Thread(target=time.sleep, args=(5,), daemon=True).start()
run_on({int(sys.argv[1])})
threading.Thread(target=time.sleep, args=(5,), daemon=True).start()
print(sorted({tuple(sorted(os.sched_getaffinity(int(t)))) for t in os.listdir("/proc/self/task")}))
"""


def test_agents_outnumbering_the_cores_run_in_equal_blocks_of_neighbours_the_rest_float() -> None:
    assert agent_cores(5, [0, 1]) == [0, 0, 1, 1, None]
    assert agent_cores(20, [0, 1]) == [0] * 10 + [1] * 10
    assert agent_cores(7, [2, 5, 6]) == [2, 2, 5, 5, 6, 6, None]
    assert agent_cores(2, [0, 1]) == [0, 1]


def test_fewer_agents_than_cores_or_one_core_leave_the_placement_to_the_os() -> None:
    assert agent_cores(3, [0, 1, 2, 3]) == [None] * 3
    assert agent_cores(5, [0]) == [None] * 5


def test_by_default_only_a_real_time_peer_mesh_is_pinned() -> None:
    assert pins_agents("auto", mode="realtime", peer_mesh=True)
    assert not pins_agents("auto", mode="realtime", peer_mesh=False)  # through a router
    assert not pins_agents("auto", mode="lockstep", peer_mesh=True)
    assert pins_agents("always", mode="lockstep", peer_mesh=False)
    assert not pins_agents("never", mode="realtime", peer_mesh=True)


def test_a_pinned_process_has_every_thread_on_its_cpu_those_started_before_too() -> None:
    cpu = usable_cpus()[-1]
    done = subprocess.run(
        [sys.executable, "-c", PINNED_AFTER_IMPORTS, str(cpu)],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    assert done.stdout.strip() == str([(cpu,)])


def test_the_summary_names_each_block_and_the_floating_agents() -> None:
    assert describe_cores([0, 0, 1, 1, None]) == "agents 0-1 on CPU 0, 2-3 on CPU 1, 4 anywhere"
    assert describe_cores([None, None]) is None


def test_a_cpu_list_is_read_as_taskset_writes_it() -> None:
    cpus = usable_cpus()
    first = last = cpus[0]
    while last + 1 in cpus:  # the first run of consecutive usable CPUs
        last += 1
    assert parse_cpus(str(first)) == {first}
    assert parse_cpus(f"{first}-{last}") == set(range(first, last + 1))
    assert parse_cpus(",".join(map(str, cpus))) == set(cpus)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("x", "'x' is not a CPU list such as 0 or 0,2-3"),
        ("", "'' is not a CPU list"),
        ("-1", "'-1' is not a CPU list"),
        ("3-1", "'3-1' is not a CPU or a range of CPUs"),
        ("0-99999999999999", "is not one this process may use"),
        (str(os.cpu_count() or 1), "is not one this process may use"),
    ],
)
def test_a_bad_cpu_list_is_refused_naming_it(text: str, message: str) -> None:
    with pytest.raises(WireError, match="--cpus: ") as caught:
        parse_cpus(text)
    assert message in str(caught.value)
