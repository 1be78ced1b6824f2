"""Command-line plumbing every process shares: exit codes, one-line errors, common flags.

Each flag that several entry points take (network, lease, start-up timeout) is declared here
once, with its default and its check; a bad value is one line naming it and exit code 2.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import logging
import sys
import tempfile
from pathlib import Path
from typing import NoReturn

import zenoh

from world.runtime.codec import WireError
from world.runtime.keys import DEFAULT_PREFIX
from world.runtime.members import ROUTER, SecurityError, check_member, load_member
from world.runtime.options import check_seconds
from world.runtime.secure_config import (
    check_user_file,
    client_settings,
    router_settings,
    zenoh_config,
)
from world.runtime.session import LOOPBACK_ANY_PORT, UNIX_SOCKET, session_settings

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_STOPPED = 130

# A silent session (SIGSTOPped, cut off) loses its links and liveliness tokens after this
# (Zenoh's default is 10 s; docs/decisions.md, "A lease of 1 s").
DEFAULT_LEASE_S = 1.0
DEFAULT_STARTUP_TIMEOUT_S = 60.0
MAX_STARTUP_TIMEOUT_S = 3600.0


def fail(message: str) -> NoReturn:
    """Print one line naming the problem and exit with code 2 (never a traceback)."""
    print(f"error: {message}", file=sys.stderr)
    raise SystemExit(EXIT_BAD_INPUT)


def check_out_file(path: Path, option: str = "--out") -> None:
    """Fail (exit 2) unless a file can be written at `path`: checked before a run, not after."""
    if not path.parent.exists():
        fail(f"{option}: folder {str(path.parent)!r} does not exist")
    if path.is_dir():
        fail(f"{option}: {str(path)!r} is a folder; give the record's file name")
    check_writable_folder(path.parent, option)


def check_writable_folder(folder: Path, option: str) -> None:
    """Fail (exit 2) unless a file can be written in `folder`. The probe's name is unique, so
    processes checking one folder at once (a world and a viewer) cannot delete each other's."""
    try:
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".ccmpc-write-probe-"):
            pass
    except OSError as exc:
        fail(f"{option}: cannot write in folder {str(folder)!r}: {exc.strerror or exc}")


def add_version_argument(parser: argparse.ArgumentParser) -> None:
    try:
        version = importlib.metadata.version("ccmpc")
    except importlib.metadata.PackageNotFoundError:
        version = "unknown (not installed)"
    parser.add_argument("--version", action="version", version=f"ccmpc {version}")


def setup_logging(name: str) -> logging.Logger:
    """Warnings and errors on stderr, one line each, prefixed with the process's name."""
    logging.basicConfig(
        stream=sys.stderr, level=logging.WARNING, format=f"{name}: %(levelname)s: %(message)s"
    )
    return logging.getLogger(name)


def add_startup_timeout_argument(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    *,
    default: float | None = DEFAULT_STARTUP_TIMEOUT_S,
    what: str = "the run",
    default_text: str | None = None,
) -> None:
    parser.add_argument(
        "--startup-timeout",
        type=float,
        default=default,
        metavar="SECONDS",
        help=f"seconds to wait for {what} (default: {default_text or f'{default:g}'})",
    )


# While a run goes on, the world writes its record this often (wall time) by default.
DEFAULT_CHECKPOINT_S = 10.0
MAX_CHECKPOINT_S = 3600.0


def add_checkpoint_argument(parser: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    parser.add_argument(
        "--checkpoint",
        type=float,
        default=DEFAULT_CHECKPOINT_S,
        metavar="SECONDS",
        help="the world writes the record so far this often while the run goes on, so that a "
        "world killed outright leaves its steps up to then; 0: only at the end "
        "(default: %(default)s)",
    )


def check_checkpoint(every_s: float) -> float:
    return check_seconds("--checkpoint", every_s, 0, MAX_CHECKPOINT_S)


def check_startup_timeout(timeout_s: float) -> float:
    return check_seconds("--startup-timeout", timeout_s, 0, MAX_STARTUP_TIMEOUT_S, lower_open=True)


def add_security_arguments(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    *,
    credentials_help: str = "this member's folder of a prepared run (python -m "
    "world.runtime.credentials prepare): mutual TLS, a password and the run's access-control "
    "list; needs --connect tls/HOST:PORT",
) -> None:
    """--zenoh-config FILE and --credentials DIR, for every process that opens a session."""
    parser.add_argument(
        "--zenoh-config",
        type=Path,
        metavar="FILE",
        help="Zenoh's own JSON5 configuration, with the project's settings on top",
    )
    parser.add_argument("--credentials", type=Path, metavar="DIR", help=credentials_help)


def add_session_arguments(
    parser: argparse.ArgumentParser, *, listen_default: str | None, peer_default: str | None
) -> None:
    """The same network options for the world, the agents and the logger."""
    group = parser.add_argument_group("network (Zenoh; multicast scouting is always off)")
    group.add_argument(
        "--listen",
        metavar="ENDPOINT",
        help=f"peer mode: listen here (default: {listen_default or LOOPBACK_ANY_PORT})",
    )
    group.add_argument(
        "--peer",
        metavar="ENDPOINT",
        action="append",
        help="peer mode: connect to this peer"
        + (f" (default: {peer_default})" if peer_default else ""),
    )
    group.add_argument(
        "--no-gossip",
        action="store_true",
        help="peer mode: link only to the --peer endpoints and to the peers that link here, "
        "not to the peers they know (Zenoh's gossip off)",
    )
    group.add_argument(
        "--connect", metavar="ENDPOINT", help="client mode: join the Zenoh router at ENDPOINT"
    )
    group.add_argument("--prefix", default=DEFAULT_PREFIX, help="key prefix (default: %(default)s)")
    group.add_argument(
        "--lease",
        type=float,
        default=DEFAULT_LEASE_S,
        metavar="SECONDS",
        help="Zenoh lease: a silent process counts as gone after this (default: %(default)s)",
    )
    add_security_arguments(group)


def add_insecure_argument(parser: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    parser.add_argument(
        "--insecure",
        action="store_true",
        help="run an open router on a non-loopback address: anyone who reaches it is a member "
        "(trusted networks only; the default is the secure topology, see --credentials)",
    )


_LOOPBACK_HOSTS = ("localhost", "[::1]", "::1")


def is_loopback(endpoint: str) -> bool:
    """Whether `endpoint` (proto/host:port, or a Unix socket) listens on this host only."""
    if endpoint.startswith(UNIX_SOCKET):
        return True
    host = endpoint.split("/", 1)[-1].rsplit(":", 1)[0]
    return host in _LOOPBACK_HOSTS or host.startswith("127.")


def check_open_router(endpoint: str, insecure: bool, option: str) -> None:
    """An open (unauthenticated) router only on loopback, or when --insecure says so."""
    if not insecure and not is_loopback(endpoint):
        raise WireError(
            f"{option}: an open router on {endpoint} admits anyone who reaches it; give "
            "--credentials of a prepared run (python -m world.runtime.credentials prepare), or "
            "--insecure on a trusted network"
        )


def check_lease(lease_s: float) -> float:
    return check_seconds("--lease", lease_s, 0.1, 600)


def config_from_args(
    args: argparse.Namespace,
    *,
    listen_default: str | None,
    peer_default: str | None,
    router: str | None = None,
    connect_timeout_s: float = 60.0,
    member: str | None = None,
) -> zenoh.Config:
    """The session config the options describe (router: listen there in router mode).

    member: who this process is in a secure run ("world", "robot-<j>", "viewer"): with
    --credentials the folder must be that member's, of this run id and prefix.
    """
    lease_s = check_lease(getattr(args, "lease", DEFAULT_LEASE_S))
    user_file = getattr(args, "zenoh_config", None)
    credentials = getattr(args, "credentials", None)
    if user_file is not None:
        check_user_file(user_file)
    no_gossip = getattr(args, "no_gossip", False)
    if no_gossip and (router is not None or args.connect is not None or credentials is not None):
        raise WireError("--no-gossip: only for peer mode (--listen, --peer)")
    if credentials is not None:
        return _secure_config(args, credentials, member, router, connect_timeout_s, lease_s)
    if router is not None:
        if args.connect or args.peer:
            raise WireError("--router: cannot be combined with --connect or --peer")
        settings = session_settings(mode="router", listen=[router], lease_s=lease_s)
    elif args.connect is not None:
        if args.listen or args.peer:
            raise WireError("--connect: a client cannot also --listen or --peer")
        settings = session_settings(
            mode="client",
            connect=[args.connect],
            connect_timeout_s=connect_timeout_s,
            lease_s=lease_s,
        )
    else:
        listen = [args.listen or listen_default or LOOPBACK_ANY_PORT]
        peers = args.peer if args.peer else ([peer_default] if peer_default else [])
        settings = session_settings(
            mode="peer", listen=listen, connect=peers, lease_s=lease_s, gossip=not no_gossip
        )
    return zenoh_config(settings, user_file)


def _secure_config(
    args: argparse.Namespace,
    credentials: Path,
    member: str | None,
    router: str | None,
    connect_timeout_s: float,
    lease_s: float,
) -> zenoh.Config:
    if member is None:  # pragma: no cover - every entry point names its member
        raise SecurityError("--credentials: this process is no member of a secure run")
    if router is not None or args.listen or args.peer:
        raise SecurityError(
            "--credentials: a member joins the run's router with --connect tls/HOST:PORT "
            "(start it with python -m world.router --credentials DIR/router), not "
            "--router, --listen or --peer"
        )
    if args.connect is None:
        raise SecurityError("--credentials: needs --connect tls/HOST:PORT (the run's router)")
    found = check_member(
        load_member(credentials), member, getattr(args, "run_id", None), args.prefix
    )
    settings = client_settings(
        found, [args.connect], connect_timeout_s=connect_timeout_s, lease_s=lease_s
    )
    return zenoh_config(settings, getattr(args, "zenoh_config", None))


def router_config_from_args(args: argparse.Namespace) -> zenoh.Config:
    """`python -m world.router`'s config: open on --listen, or with --credentials DIR/router the
    run's mutual TLS, passwords and access-control list (tls/ endpoints only)."""
    user_file = getattr(args, "zenoh_config", None)
    if user_file is not None:
        check_user_file(user_file)
    lease_s = check_lease(args.lease)
    if args.credentials is None:
        check_open_router(args.listen, args.insecure, "--listen")
        settings = session_settings(mode="router", listen=[args.listen], lease_s=lease_s)
    else:
        found = check_member(load_member(args.credentials), ROUTER, None, None)
        settings = router_settings(found, [args.listen], lease_s=lease_s)
    return zenoh_config(settings, user_file)
