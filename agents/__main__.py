"""`python -m agents`: one robot's agent process of a distributed run (agents/runtime/agent.py)."""

from __future__ import annotations

import argparse
import sys

from world.runtime.cli import (
    EXIT_BAD_INPUT,
    add_session_arguments,
    add_startup_timeout_argument,
    add_version_argument,
    check_startup_timeout,
    config_from_args,
    setup_logging,
)
from world.runtime.codec import WireError
from world.runtime.cores import parse_cpus, run_on
from world.runtime.keys import KeySpace
from world.runtime.session import DEFAULT_ENDPOINT, StopFlag


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m agents",
        description="One robot of a distributed run: fetches the scenario and the run's options "
        "from the world, runs its controller in synchronous rounds with its neighbours, sends "
        "its inputs.",
    )
    parser.add_argument("--run-id", required=True, help="the run's id (its key space)")
    parser.add_argument("--robot", type=int, required=True, help="this robot's index (0-based)")
    parser.add_argument(
        "--cpus",
        metavar="LIST",
        help="run only on these CPUs, as taskset writes them (e.g. 1 or 0,2-3); the launcher "
        "gives each agent one core, neighbours together, when agents outnumber the cores",
    )
    add_startup_timeout_argument(parser)
    add_version_argument(parser)
    add_session_arguments(parser, listen_default=None, peer_default=DEFAULT_ENDPOINT)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(f"agent {args.robot}")
    try:
        if args.robot < 0:
            raise WireError(f"--robot: must be >= 0, got {args.robot}")
        check_startup_timeout(args.startup_timeout)
        cpus = parse_cpus(args.cpus) if args.cpus is not None else None
        keys = KeySpace(args.run_id, args.prefix)
        config = config_from_args(
            args,
            listen_default=None,
            peer_default=DEFAULT_ENDPOINT,
            connect_timeout_s=args.startup_timeout,
            member=f"robot-{args.robot}",
        )
    except WireError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if cpus is not None:  # before Zenoh starts its threads: they inherit it
        run_on(cpus)
    from agents.runtime.agent import run_agent  # after the checks: bad input fails fast

    stop = StopFlag().install()
    return run_agent(
        keys,
        args.robot,
        config,
        startup_timeout_s=args.startup_timeout,
        stop=stop,
        world_grace_s=2 * args.lease + 1.0,  # the world's token may blink while a link heals
    )


if __name__ == "__main__":
    raise SystemExit(main())
