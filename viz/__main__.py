"""`python -m viz`: log a run to Rerun from its telemetry (Zenoh or a pipe) or from its record.

Sources (one): `--record RUN.npz` replays a finished run; `--stdin` reads the frames an
in-process run writes (viz/live.py); otherwise `--run-id ID` subscribes to the world's telemetry
on Zenoh (network options as for the agents). Sinks: --save, --viewer, --connect-viewer,
--serve-web. SIGINT or SIGTERM ends the logging cleanly: every sink is flushed and closed, so
the .rrd file is complete and valid. Exit codes: 0 done, 130 stopped by a signal (the recording
is valid up to there), 1 a sink or the source failed, 2 bad options.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
from pathlib import Path

from viz.options import VizOptionsError, add_viz_arguments, viz_options_from_args
from viz.runner import fail, from_pipe, replay
from world.runtime.cli import add_session_arguments
from world.runtime.session import StopFlag


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m viz",
        description="Log a formation run to Rerun: live from the world's telemetry on Zenoh, "
        "from an in-process run's pipe, or from a finished run record.",
    )
    source = parser.add_argument_group("source (one of)")
    source.add_argument("--record", type=Path, help="replay a finished run record (.npz)")
    source.add_argument(
        "--stdin", action="store_true", help="read frames from an in-process run (viz/live.py)"
    )
    source.add_argument("--run-id", help="Zenoh: the run's id (its key space)")
    source.add_argument(
        "--scenario", type=Path, help="Zenoh: the run's scenario (default: ask the world)"
    )
    source.add_argument(
        "--startup-timeout",
        type=float,
        default=60.0,
        help="Zenoh: seconds to wait for the world (default: %(default)s)",
    )
    parser.add_argument(
        "--recording-id", help="Rerun recording id (default: the run id, or the record's name)"
    )
    parser.add_argument(
        "--owner",
        type=int,
        metavar="PID",
        help="with --serve-web: stop serving once process PID is gone (a launcher passes its "
        "own; --stdin: the parent process, always)",
    )
    parser.add_argument(
        "--nice",
        type=int,
        default=10,
        help="raise this process's niceness by N, so that on a busy machine the control loop "
        "gets the CPU first (default: %(default)s; 0 keeps it)",
    )
    add_viz_arguments(parser, default_save=None)
    add_session_arguments(parser, listen_default=None, peer_default=None)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(stream=sys.stderr, level=logging.WARNING, format="viz: %(message)s")
    sources = [args.record is not None, args.stdin, args.run_id is not None and not args.stdin]
    if sum(sources) != 1:
        fail("give one source: --record RUN.npz, --stdin, or --run-id ID (Zenoh)")
    try:
        options = viz_options_from_args(args)
    except VizOptionsError as exc:
        fail(str(exc))
    if not options.enabled:
        fail("no sink: give --save FILE.rrd, --viewer, --connect-viewer URL or --serve-web")
    if args.owner is not None and args.owner <= 0:
        fail(f"--owner: must be a process id (> 0), got {args.owner}")
    if args.nice < 0:
        fail(f"--nice: must be >= 0 (a logger never outranks the run), got {args.nice}")
    os.nice(args.nice)
    stop = StopFlag().install()
    if args.stdin:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent owns this process's lifetime
    if args.record is not None:
        code = replay(args, options, stop)
    elif args.stdin:
        code = from_pipe(args, options, stop)
    else:
        from viz.zenoh_source import from_zenoh  # Zenoh only where it is used

        code = from_zenoh(args, options, stop)
    return code


if __name__ == "__main__":
    raise SystemExit(main())
