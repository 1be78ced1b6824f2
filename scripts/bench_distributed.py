"""Benchmark: the paper's scenario over Zenoh (one process per robot, lockstep) vs in-process.

The distributed run is the real launcher (`python -m scripts.launch`, peer mode on loopback);
this process joins its network only to watch: the run's wall time is from every process being
ready to the telemetry of the last step, so process start-up (imports, loading the compiled
kernels) is reported apart. The in-process run is measured in the same invocation, after a
one-step warm-up, and then the exchange's floor (`scripts.bench_floor`: the same processes,
keys, sizes and ring, no optimisation). The floor's rounds keep both cores about 93 % busy,
so the run can take little less than the floor's rounds plus the in-process work spread over
the cores: that bound is reported beside the run, in the same minute.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import zenoh

from agents.inprocess import run_inprocess
from scripts.bench_floor import floor
from scripts.cli import check_duration
from scripts.network import free_port
from world.model.record import RunRecord
from world.model.scenario import Scenario
from world.model.scenario_file import default_scenario, with_overrides
from world.runtime.codec import WireError
from world.runtime.cores import PIN_CHOICES, pins_agents
from world.runtime.host_cpu import describe_shares, step_shares_percent, usable_cores
from world.runtime.keys import KeySpace, new_run_id
from world.runtime.session import CONNECT_RETRY, Presence, session_config
from world.runtime.spawn import child_environment
from world.runtime.telemetry import decode_telemetry

FLOOR_ROUNDS = 5000  # about 2 s of floor, so it runs in the same minute as the run it bounds


def inprocess_wall_s(scenario: Scenario) -> float:
    run_inprocess(with_overrides(scenario, duration_s=scenario.run.dt_s))  # load the kernels
    start = time.perf_counter()
    run_inprocess(scenario)
    return time.perf_counter() - start


def exchange_rounds(scenario: Scenario) -> int:
    """The run's exchange rounds: numbers 0..L in every step."""
    return scenario.step_count * (scenario.ccpso.generations + 1)


def distributed_run(
    duration_s: float, scenario: Scenario, out: Path, *, pin: str = "auto"
) -> dict[str, float]:
    """Launch the paper's scenario for duration_s over Zenoh and time it from here."""
    keys = KeySpace(new_run_id())
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    argv = ["--duration", f"{duration_s!r}", "--out", str(out), "--listen", endpoint]
    argv += ["--pin", pin]
    spawned = time.perf_counter()
    launcher = subprocess.Popen(
        [sys.executable, "-m", "scripts.launch", *argv, "--run-id", keys.run_id],
        env=child_environment(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    events: queue.SimpleQueue[tuple[str, object, object, float]] = queue.SimpleQueue()
    presence = Presence(keys)
    robots = set(range(scenario.robot_count))
    ready_at = last_at = 0.0
    # A client of the world, which routes the agents' tokens to it (its peers do not gossip).
    config = session_config(mode="client", connect=[endpoint])
    # Retry every 50 ms, not up to every 1 s: a short run ends before a slow retry lands.
    config.insert_json5("connect/retry", json.dumps({**CONNECT_RETRY, "period_max_ms": 50}))
    with zenoh.open(config) as session:
        watch = session.liveliness().declare_subscriber(
            keys.presence(),
            lambda s: events.put(
                ("p", str(s.key_expr), s.kind == zenoh.SampleKind.PUT, time.perf_counter())
            ),
            history=True,
        )
        telemetry = session.declare_subscriber(
            keys.telemetry(), lambda s: events.put(("t", s.payload, None, time.perf_counter()))
        )
        while launcher.poll() is None or not events.empty():
            try:
                kind, a, b, at = events.get(timeout=0.1)
            except queue.Empty:
                continue
            if kind == "p":
                presence.update(str(a), bool(b))
                if not ready_at and presence.world and robots <= presence.ready:
                    ready_at = at
            else:
                try:
                    if decode_telemetry(a).k == scenario.step_count - 1:  # type: ignore[arg-type]
                        last_at = at
                except WireError:
                    pass
        watch.undeclare()
        telemetry.undeclare()
    if launcher.returncode != 0 or not (ready_at and last_at):
        raise RuntimeError(f"the distributed run failed (exit status {launcher.returncode})")
    record = RunRecord.load(out)
    wall_s = last_at - ready_at
    return {
        "startup_s": ready_at - spawned,
        "wall_s": wall_s,
        "round_ms": wall_s / exchange_rounds(scenario) * 1e3,
        "agent_step_ms": float(record.compute_s.mean() * 1e3),
        **(step_shares_percent(record.cpu_stolen, record.cpu_idle) or {}),
        "E_T": float(record.E_T),
    }


def bench_distributed(
    duration_s: float = 100.0, floor_rounds: int = FLOOR_ROUNDS, *, pin: str = "auto"
) -> dict[str, float]:
    """Distributed and in-process wall times of the paper's scenario, their ratio, and the
    bound the exchange's floor sets. pin: the launcher's --pin (the floor's members pinned
    when the agents are)."""
    scenario = with_overrides(default_scenario(), duration_s=duration_s)
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        distributed = distributed_run(duration_s, scenario, Path(tmp) / "run.npz", pin=pin)
    inprocess_s = inprocess_wall_s(scenario)
    pinned = pins_agents(pin, mode="lockstep", peer_mesh=True)
    floor_round_ms = floor(scenario.robot_count, floor_rounds, pin_members=pinned)["round_ms"]
    floor_s = floor_round_ms * exchange_rounds(scenario) / 1e3
    cores = min(usable_cores(), scenario.robot_count)
    bound_s = floor_s + inprocess_s / cores
    return {
        **{f"distributed_{k}": v for k, v in distributed.items()},
        "inprocess_wall_s": inprocess_s,
        "ratio_distributed_to_inprocess": distributed["wall_s"] / inprocess_s,
        "floor_round_ms": floor_round_ms,
        "floor_s": floor_s,
        "bound_s": bound_s,
        "ratio_distributed_to_bound": distributed["wall_s"] / bound_s,
        "ratio_bound_to_inprocess": bound_s / inprocess_s,
        # Other work on the machine slows synchronous rounds most: report it with the figures.
        "loadavg_1min_before": load_before,
        "loadavg_1min_after": os.getloadavg()[0],
        "robots": scenario.robot_count,
        "cores": cores,
        "steps": scenario.step_count,
        "generations": scenario.ccpso.generations,
    }


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m scripts.bench_distributed", description=__doc__
    )
    parser.add_argument(
        "--duration", type=float, default=100.0, help="simulated seconds (default: %(default)s)"
    )
    parser.add_argument(
        "--pin",
        choices=PIN_CHOICES,
        default="auto",
        help="the launcher's --pin (default: %(default)s, which leaves lockstep agents unpinned)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    check_duration(args.duration)
    try:
        results = bench_distributed(args.duration, pin=args.pin)
    except RuntimeError as exc:  # a run that failed is reported, not a traceback
        print(f"error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(results, indent=2))
    else:
        print(
            f"{results['robots']} robots, {results['steps']} steps x "
            f"{results['generations']} generations, lockstep over Zenoh (peer, loopback)\n"
            f"distributed   {results['distributed_wall_s']:.1f} s wall "
            f"(+ {results['distributed_startup_s']:.1f} s start-up), "
            f"{results['distributed_round_ms']:.3f} ms per generation round\n"
            f"in-process    {results['inprocess_wall_s']:.1f} s wall\n"
            f"ratio         {results['ratio_distributed_to_inprocess']:.2f}x\n"
            f"floor         {results['floor_round_ms']:.3f} ms per round with no optimisation, "
            f"{results['floor_s']:.1f} s for the run's rounds\n"
            f"bound         {results['bound_s']:.1f} s: the floor plus the in-process work over "
            f"{results['cores']} cores, "
            f"{results['ratio_bound_to_inprocess']:.2f}x in-process; "
            f"the run is {results['ratio_distributed_to_bound']:.2f}x the bound\n"
            f"load average  {results['loadavg_1min_before']:.1f} before, "
            f"{results['loadavg_1min_after']:.1f} after (2 cores: above 2 means contention)"
        )
        shares = {
            key.removeprefix("distributed_"): value
            for key, value in results.items()
            if key.startswith("distributed_cpu_")
        }
        if shares:
            print(f"host CPU      {describe_shares(shares)} in the distributed run")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
