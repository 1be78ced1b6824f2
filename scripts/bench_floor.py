"""Benchmark: the exchange's floor, and where one real round of each agent goes against it.

    python -m scripts.bench_floor                 # 5 robots: the floor, then a traced run
    python -m scripts.bench_floor --json          # one JSON object
    python -m scripts.bench_floor --robots 10 --duration 10

The floor: one process per robot, each opening its Zenoh session as an agent does (peer mode
on loopback, one Zenoh thread, nice +5; SCHED_BATCH with --batch, as in real time), on the run's
keys, with the ring of the
default N-robot scenario; each publishes a best of the real size (express, as in lockstep),
waits in the agent's Inbox for its neighbours' of the same number, and goes on: no
optimisation, no encoding, no decoding. Then the real lockstep run (`scripts.launch`, the same
robots) with every agent tracing its rounds (`agents.runtime.trace`: clocks only, the record is
the untraced one's), decomposed per agent: compute (between rounds), encode, put, decoding
and checking bests, other events, blocked waiting, the rest; and each best's latency from its
put to its arrival in the receiving agent (its callback, or the main thread taking it from a
channel). Every figure is also given as a ratio to the floor
round. It measures only.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import zenoh

from agents.runtime.agent import batch_scheduling, lower_priority
from agents.runtime.trace import RECEIPT_FIELDS, ROUND_FIELDS, TRACE_ENV
from scripts.network import free_port, mesh_links
from world.model.scenario import ScenarioError
from world.model.scenario_file import default_scenario, with_overrides
from world.runtime.cli import fail
from world.runtime.cores import (
    PIN_CHOICES,
    agent_cores,
    parse_cpus,
    pins_agents,
    run_on,
    usable_cpus,
)
from world.runtime.keys import KeySpace, new_run_id
from world.runtime.session import (
    Inbox,
    Presence,
    StopFlag,
    open_session,
    session_config,
)
from world.runtime.spawn import child_environment, run_folder
from world.runtime.wire import encode_best

R = {name: i for i, name in enumerate(ROUND_FIELDS)}
C = {name: i for i, name in enumerate(RECEIPT_FIELDS)}


def floor_member(
    run_id: str,
    robot: int,
    robots: int,
    rounds: int,
    *,
    listen: str,
    peers: list[str],
    batch: bool = False,
    cpus: set[int] | None = None,
) -> dict:
    """One floor process: `rounds` exchanges with its ring neighbours; its round times.
    Linked as the launcher's agents are: it listens on `listen` and connects to its
    neighbours' `peers`, with no gossip; with `cpus`, it runs there only, as an agent given
    --cpus does."""
    if cpus is not None:
        run_on(cpus)
    lower_priority()
    scenario = default_scenario(robots)
    neighbors = scenario.neighbors[robot]
    keys = KeySpace(run_id)
    stop = StopFlag().install()
    inbox, presence = Inbox(), Presence(keys)
    deadline = time.perf_counter() + 60.0
    config = session_config(listen=[listen], connect=peers, gossip=False)
    session = open_session(config, one_zenoh_thread=True)
    if batch:
        batch_scheduling()
    try:
        watch = session.liveliness().declare_subscriber(
            keys.presence(), inbox.on_presence, history=True
        )
        subscribers = [inbox.channel(session, keys.best(i), ("best", i)) for i in neighbors]
        block = zenoh.CongestionControl.BLOCK
        publisher = session.declare_publisher(
            keys.best(robot), congestion_control=block, express=True
        )
        payload = encode_best(0, 0, robot, np.zeros((scenario.mpc.horizon_steps, 2)))
        counts = dict.fromkeys(neighbors, 0)

        def wait(done: Callable[[], bool], awaiting: Callable[[], object] | None = None) -> None:
            while not done():
                event = inbox.get(stop, deadline, awaiting() if awaiting is not None else None)
                if event is None:
                    raise RuntimeError(f"floor member {robot}: timed out")
                if event[0] == "presence":
                    presence.update(event[1], event[2])
                else:
                    counts[event[1][1]] += 1

        # Each member sees only its neighbours' tokens, as an agent does.
        tokens = [session.liveliness().declare_token(keys.alive_robot(robot))]
        wait(lambda: presence.alive >= set(neighbors))
        tokens.append(session.liveliness().declare_token(keys.ready_robot(robot)))
        wait(lambda: presence.ready >= set(neighbors))
        deadline = float("inf")
        times = np.empty(rounds)
        started = time.perf_counter()
        for number in range(rounds):
            start = time.perf_counter()
            publisher.put(payload)
            wait(
                lambda n=number: all(counts[i] > n for i in neighbors),
                lambda n=number: next(("best", i) for i in neighbors if counts[i] <= n),
            )
            times[number] = time.perf_counter() - start
        wall_s = time.perf_counter() - started
        # Done: stay until every member is, so that no best is lost in a closing session.
        deadline = time.perf_counter() + 60.0
        for token in tokens:
            token.undeclare()
        wait(lambda: not presence.alive)
        inbox.close()
        for entity in (publisher, *subscribers, watch):
            entity.undeclare()
    finally:
        session.close()
    return {"wall_s": wall_s, "round_ms_median": float(np.median(times) * 1e3)}


def floor(
    robots: int, rounds: int, *, batch: bool = False, pin_members: bool = False
) -> dict[str, float]:
    """The floor of `robots` processes: the wall time per round, mean over the members.
    pin_members: on the cores the launcher would give its agents (agent_cores)."""
    run_id = new_run_id()
    cores = agent_cores(robots, usable_cpus()) if pin_members else [None] * robots
    neighbors = default_scenario(robots).neighbors
    with run_folder("floor") as folder:
        links = mesh_links(folder, robots)
        members = [
            subprocess.Popen(
                [
                    *(sys.executable, "-m", "scripts.bench_floor", "--member", str(j)),
                    *("--robots", str(robots), "--rounds", str(rounds)),
                    *("--run-id", run_id, "--listen", links[j]),
                    *(a for i in neighbors[j] for a in ("--peer", links[i])),
                    *(("--batch",) if batch else ()),
                    *(("--cpus", str(cores[j])) if cores[j] is not None else ()),
                ],
                env=child_environment(),
                stdout=subprocess.PIPE,
                text=True,
            )
            for j in range(robots)
        ]
        outs = [json.loads(m.communicate(timeout=600)[0]) for m in members]
    if any(m.returncode != 0 for m in members):
        raise RuntimeError("a floor member failed")
    return {
        "round_ms": statistics.mean(o["wall_s"] for o in outs) / rounds * 1e3,
        "round_ms_median": statistics.median(o["round_ms_median"] for o in outs),
    }


def traced_run(
    robots: int, duration_s: float, folder: Path, *, pin: str = "auto"
) -> dict[str, float]:
    """The real lockstep run with every agent tracing its rounds into `folder`."""
    start = time.perf_counter()
    done = subprocess.run(
        [
            *(sys.executable, "-m", "scripts.launch", "--robots", str(robots)),
            *("--duration", repr(duration_s), "--out", str(folder / "run.npz"), "--no-save"),
            *("--listen", f"tcp/127.0.0.1:{free_port()}"),
            *("--pin", pin),
        ],
        env=child_environment(**{TRACE_ENV: str(folder)}),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        timeout=1800,
    )
    if done.returncode != 0:
        raise RuntimeError(f"the traced run failed: {done.stderr.strip().splitlines()[-1:]}")
    return {"launcher_wall_s": time.perf_counter() - start}


def decompose(folder: Path, robots: int) -> dict[str, float]:
    """Per agent, the mean of each part of a round (ms), then the mean over agents; and the
    put-to-callback latency of the bests (median and 90th percentile over all, ms)."""
    traces = [np.load(folder / f"agent-{j}.npz") for j in range(robots)]
    parts: dict[str, list[float]] = {}
    put_at: dict[tuple[int, int, int], float] = {}
    for j, trace in enumerate(traces):
        rounds = trace["rounds"]
        for row in rounds:
            put_at[(int(row[R["k"]]), int(row[R["number"]]), j)] = row[R["encoded"]]
        # compute: from the end of round l - 1 to the start of round l, in the same step
        same_step = rounds[1:, R["k"]] == rounds[:-1, R["k"]]
        compute = (rounds[1:, R["entered"]] - rounds[:-1, R["left"]])[same_step]
        exchange = rounds[:, R["left"]] - rounds[:, R["entered"]]
        encode = rounds[:, R["encoded"]] - rounds[:, R["entered"]]
        put = rounds[:, R["put"]] - rounds[:, R["encoded"]]
        waited, best, other = (rounds[:, R[f]] for f in ("waited_s", "best_s", "other_s"))
        rest = exchange - encode - put - waited - best - other
        figures = {
            "compute": compute.mean(),
            "exchange": exchange.mean(),
            "encode": encode.mean(),
            "put": put.mean(),
            "decode_check": best.mean(),
            "other_events": other.mean(),
            "waiting": waited.mean(),
            "rest": rest.mean(),
        }
        for name, value in figures.items():
            parts.setdefault(name, []).append(float(value) * 1e3)
    latency = [
        row[C["received"]] - put_at[key]
        for trace in traces
        for row in trace["receipts"]
        if (key := (int(row[C["k"]]), int(row[C["number"]]), int(row[C["sender"]]))) in put_at
    ]
    out = {f"{name}_ms": statistics.mean(values) for name, values in parts.items()}
    out["round_ms"] = out["compute_ms"] + out["exchange_ms"]
    out["put_to_callback_ms_median"] = float(np.median(latency) * 1e3)
    out["put_to_callback_ms_p90"] = float(np.percentile(latency, 90) * 1e3)
    out["rounds_per_agent"] = float(statistics.mean(len(t["rounds"]) for t in traces))
    return out


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m scripts.bench_floor", description=__doc__)
    parser.add_argument("--robots", type=int, default=5, help="processes (default 5)")
    parser.add_argument("--rounds", type=int, default=3000, help="floor rounds (default 3000)")
    parser.add_argument(
        "--duration", type=float, default=20.0, help="traced run, simulated s (default 20)"
    )
    parser.add_argument("--floor-only", action="store_true", help="no traced run")
    parser.add_argument(
        "--batch", action="store_true", help="floor processes SCHED_BATCH, as in real time"
    )
    parser.add_argument(
        "--pin",
        choices=PIN_CHOICES,
        default="auto",
        help="the traced run's --pin, and the floor's members pinned as its agents are "
        "(default: %(default)s, which leaves lockstep agents unpinned)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    # A floor process (started by this benchmark, not by hand).
    parser.add_argument("--member", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--run-id", help=argparse.SUPPRESS)
    parser.add_argument("--listen", help=argparse.SUPPRESS)
    parser.add_argument("--peer", action="append", default=[], help=argparse.SUPPRESS)
    parser.add_argument("--cpus", help=argparse.SUPPRESS)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.member is not None:
        out = floor_member(
            args.run_id,
            args.member,
            args.robots,
            args.rounds,
            listen=args.listen,
            peers=args.peer,
            batch=args.batch,
            cpus=parse_cpus(args.cpus) if args.cpus is not None else None,
        )
        print(json.dumps(out))
        return 0
    try:
        with_overrides(default_scenario(args.robots), duration_s=args.duration)  # checks them
    except ScenarioError as exc:
        fail(str(exc))
    if not 1 <= args.rounds <= 10_000_000:
        fail(f"--rounds: must be in [1, 10000000], got {args.rounds}")
    results: dict[str, float] = {"robots": args.robots, "floor_rounds": args.rounds}
    pinned = pins_agents(args.pin, mode="lockstep", peer_mesh=True)
    measured = floor(args.robots, args.rounds, batch=args.batch, pin_members=pinned)
    results.update({f"floor_{k}": v for k, v in measured.items()})
    if not args.floor_only:
        with tempfile.TemporaryDirectory() as tmp:
            results.update(traced_run(args.robots, args.duration, Path(tmp), pin=args.pin))
            real = decompose(Path(tmp), args.robots)
        base = results["floor_round_ms"]
        for name, value in real.items():
            results[f"real_{name}"] = value
            if name.endswith("_ms") or "_ms_" in name:
                results[f"real_{name}_to_floor"] = value / base
        # The target: a round within 1.5 floors plus its compute.
        results["round_to_target"] = real["round_ms"] / (1.5 * base + real["compute_ms"])
    if args.json:
        print(json.dumps(results, indent=2))
    else:
        print(f"floor, {args.robots} processes: {results['floor_round_ms']:.3f} ms per round")
        for name, value in results.items():
            if name.startswith("real_") and not name.endswith("_to_floor"):
                ratio = results.get(f"{name}_to_floor")
                extra = f"  ({ratio:.2f} floors)" if ratio is not None else ""
                print(f"{name.removeprefix('real_'):28s} {value:9.3f}{extra}")
        if "round_to_target" in results:
            print(f"round / (1.5 floor + compute): {results['round_to_target']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
