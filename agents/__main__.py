"""`python -m agents`: one robot's agent process of a distributed run (agents/runtime/agent.py)."""

from __future__ import annotations

import argparse
import sys

from world.runtime.session import (
    DEFAULT_ENDPOINT,
    EXIT_BAD_INPUT,
    StopFlag,
    add_session_arguments,
    check_agent_timing,
    config_from_args,
    setup_logging,
)
from world.runtime.wire import KeySpace, WireError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m agents",
        description="One robot of a distributed run: fetches the scenario from the world, "
        "runs its controller in synchronous rounds with its neighbours, sends its inputs.",
    )
    parser.add_argument("--run-id", required=True, help="the run's id (its key space)")
    parser.add_argument("--robot", type=int, required=True, help="this robot's index (0-based)")
    parser.add_argument(
        "--startup-timeout", type=float, default=60.0, help="seconds to wait for the run"
    )
    parser.add_argument(
        "--mode",
        choices=("lockstep", "realtime"),
        default="lockstep",
        help="the world's mode: realtime stops generations at each step's deadline",
    )
    parser.add_argument(
        "--margin",
        type=float,
        default=0.03,
        metavar="SECONDS",
        help="realtime: stop this long before the next tick (default: %(default)s)",
    )
    parser.add_argument(
        "--round-budget",
        type=float,
        metavar="SECONDS",
        help="longest wait for a neighbour's best in a round (default: 0.01 in realtime or "
        "with faults, else unbounded while the neighbour is alive)",
    )
    parser.add_argument(
        "--max-lag",
        type=int,
        metavar="GENERATIONS",
        help="realtime: a round waits only for a neighbour whose newest best of the step is "
        "more than this many generations behind, and uses each one's newest (default: 3)",
    )
    parser.add_argument(
        "--no-refine",
        action="store_true",
        help="realtime: report at the safe stop and end the step there (default: go on "
        "refining and send a final report that replaces it if in by the tick)",
    )
    parser.add_argument(
        "--rejoin", action="store_true", help="a restart: do not wait for dead neighbours"
    )
    add_session_arguments(parser, listen_default=None, peer_default=DEFAULT_ENDPOINT)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(f"agent {args.robot}")
    try:
        if args.robot < 0:
            raise WireError(f"--robot: must be >= 0, got {args.robot}")
        if not args.startup_timeout > 0:
            raise WireError(f"--startup-timeout: must be > 0, got {args.startup_timeout}")
        check_agent_timing(args.margin, args.round_budget, args.max_lag, args.mode)
        keys = KeySpace(args.run_id, args.prefix)
        config = config_from_args(
            args,
            listen_default=None,
            peer_default=DEFAULT_ENDPOINT,
            connect_timeout_s=args.startup_timeout,
        )
    except WireError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    from agents.runtime.agent import run_agent  # after the checks: bad input fails fast
    from agents.runtime.options import AgentOptions

    options = AgentOptions(
        mode=args.mode,
        margin_s=args.margin,
        round_budget_s=args.round_budget,
        max_lag=args.max_lag,
        world_grace_s=2 * args.lease + 1.0,  # the world's token may blink while a link heals
        rejoin=args.rejoin,
        refine=not args.no_refine,
    )
    stop = StopFlag().install()
    return run_agent(
        keys,
        args.robot,
        config,
        startup_timeout_s=args.startup_timeout,
        stop=stop,
        options=options,
    )


if __name__ == "__main__":
    raise SystemExit(main())
