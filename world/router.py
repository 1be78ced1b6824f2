"""`python -m world.router`: a Zenoh router for runs that span hosts (no zenohd binary needed).

Worlds, agents and launchers on any host join it with `--connect ENDPOINT`; any number of runs
can share it, each in its own key space. With `--credentials DIR/router` (a prepared run's
router folder) it listens on tls/ endpoints only, admits only that run's members (mutual TLS
and a password each) and enforces the run's access-control list. Without credentials it is open
and listens on loopback only, unless `--insecure`. Runs until SIGINT or SIGTERM.
"""

from __future__ import annotations

import argparse
import sys
import time

import zenoh

from world.runtime.cli import (
    DEFAULT_LEASE_S,
    EXIT_BAD_INPUT,
    EXIT_FAILED,
    EXIT_OK,
    add_insecure_argument,
    add_security_arguments,
    router_config_from_args,
)
from world.runtime.codec import WireError
from world.runtime.session import DEFAULT_ENDPOINT, StopFlag, open_session


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m world.router", description=__doc__)
    parser.add_argument(
        "--listen", metavar="ENDPOINT", default=DEFAULT_ENDPOINT, help="default: %(default)s"
    )
    parser.add_argument(
        "--lease",
        type=float,
        default=DEFAULT_LEASE_S,
        metavar="SECONDS",
        help="Zenoh lease: a silent member counts as gone after this (default: %(default)s)",
    )
    add_security_arguments(
        parser,
        credentials_help="the router's folder of a prepared run (DIR/router): admit only the "
        "run's members and enforce its access-control list; needs --listen tls/HOST:PORT",
    )
    add_insecure_argument(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        config = router_config_from_args(args)
    except WireError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    stop = StopFlag().install()
    try:
        session = open_session(config)
    except zenoh.ZError as exc:  # the endpoint is taken, or not an address of this host
        print(
            f"error: cannot listen on {args.listen}: {str(exc).split(' at ')[0]}", file=sys.stderr
        )
        return EXIT_FAILED
    with session:
        print(f"router listening on {args.listen}", flush=True)
        while not stop:
            time.sleep(0.1)
    return EXIT_OK


if __name__ == "__main__":
    raise SystemExit(main())
