"""Where a run's Rerun data goes: the command-line options and the logger process's argv.

No rerun import here: a launcher can parse and pass on these options without loading the SDK.
"""

from __future__ import annotations

import argparse
import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from world.runtime.keys import KeySpace

DEFAULT_RECORDING = Path("formation.rrd")
DEFAULT_GRPC_PORT = 9876
DEFAULT_WEB_PORT = 9090
_VIEWER_URL = re.compile(r"(rerun|rerun\+http|rerun\+https)://[^/\s]+/proxy")


class VizOptionsError(ValueError):
    """A viz option that cannot be used; the message names the option and the value."""


@dataclass(frozen=True)
class VizOptions:
    """The sinks of one run's recording; none at all means no logger is needed.

    save: an .rrd file; viewer: spawn the native viewer on grpc_port; connect_viewer: a viewer's
    gRPC URL (rerun+http://HOST:PORT/proxy); serve_web: serve the web viewer on web_port and
    its data on grpc_port, from the logger process, until it is stopped.
    """

    save: Path | None = None
    viewer: bool = False
    connect_viewer: str | None = None
    serve_web: bool = False
    grpc_port: int = DEFAULT_GRPC_PORT
    web_port: int = DEFAULT_WEB_PORT

    def __post_init__(self) -> None:
        if self.save is not None:
            if self.save.suffix != ".rrd":
                raise VizOptionsError(f"--save: must name an .rrd file, got {str(self.save)!r}")
            parent = self.save.parent
            if not parent.is_dir():
                raise VizOptionsError(f"--save: folder {str(parent)!r} does not exist")
        if self.connect_viewer is not None and not _VIEWER_URL.fullmatch(self.connect_viewer):
            raise VizOptionsError(
                "--connect-viewer: must be rerun+http://HOST:PORT/proxy (or rerun://, "
                f"rerun+https://), got {self.connect_viewer!r}"
            )
        for name, port in (("--grpc-port", self.grpc_port), ("--web-port", self.web_port)):
            if not 1 <= port <= 65535:
                raise VizOptionsError(f"{name}: must be in 1..65535, got {port!r}")
        if self.viewer and self.serve_web:
            raise VizOptionsError(
                f"--viewer and --serve-web: both would use gRPC port {self.grpc_port} (the "
                "native viewer and the web viewer's server take the same one); choose one"
            )
        if self.serve_web and self.grpc_port == self.web_port:
            raise VizOptionsError(
                f"--grpc-port and --web-port: must differ, both are {self.grpc_port}"
            )

    @property
    def enabled(self) -> bool:
        return bool(self.save or self.viewer or self.connect_viewer or self.serve_web)

    def argv(self) -> list[str]:
        """The same options, for `python -m viz`."""
        out: list[str] = []
        if self.save is not None:
            out += ["--save", str(self.save)]
        if self.viewer:
            out.append("--viewer")
        if self.connect_viewer is not None:
            out += ["--connect-viewer", self.connect_viewer]
        if self.serve_web:
            out.append("--serve-web")
        if self.grpc_port != DEFAULT_GRPC_PORT:
            out += ["--grpc-port", str(self.grpc_port)]
        if self.web_port != DEFAULT_WEB_PORT:
            out += ["--web-port", str(self.web_port)]
        return out


def add_viz_arguments(
    parser: argparse.ArgumentParser, *, default_save: Path | None = DEFAULT_RECORDING
) -> None:
    """--save FILE.rrd, --no-save, --viewer, --connect-viewer URL, --serve-web and ports."""
    group = parser.add_argument_group("Rerun (recording and viewers; never slows the run)")
    shown = str(default_save) if default_save is not None else "none"
    group.add_argument(
        "--save",
        type=Path,
        default=default_save,
        metavar="FILE.rrd",
        help=f"write the Rerun recording here (default: {shown})",
    )
    group.add_argument("--no-save", action="store_true", help="write no .rrd file")
    group.add_argument("--viewer", action="store_true", help="spawn the native Rerun viewer")
    group.add_argument(
        "--connect-viewer",
        metavar="URL",
        help="stream to a running viewer, e.g. rerun+http://HOST:9876/proxy",
    )
    group.add_argument(
        "--serve-web",
        action="store_true",
        help="headless machine: serve the web viewer (its URL is printed) until Ctrl-C",
    )
    group.add_argument(
        "--grpc-port",
        type=int,
        default=DEFAULT_GRPC_PORT,
        help="port of the spawned viewer or of the web viewer's data server (default: %(default)s)",
    )
    group.add_argument(
        "--web-port",
        type=int,
        default=DEFAULT_WEB_PORT,
        help="port of the web viewer's page (default: %(default)s)",
    )


def viz_options_from_args(args: argparse.Namespace) -> VizOptions:
    """The options add_viz_arguments parsed; raises VizOptionsError naming a bad one."""
    return VizOptions(
        save=None if args.no_save else args.save,
        viewer=args.viewer,
        connect_viewer=args.connect_viewer,
        serve_web=args.serve_web,
        grpc_port=args.grpc_port,
        web_port=args.web_port,
    )


def logger_argv(
    options: VizOptions,
    *,
    run_id: str,
    prefix: str | None = None,
    network: Sequence[str] = (),
    scenario_file: Path | None = None,
    recording_id: str | None = None,
    owner: int | None = None,
    python: str = sys.executable,
) -> list[str]:
    """argv of the logger of a distributed run: `python -m viz`, subscribed to the telemetry.

    network: the agents' Zenoh options, e.g. ("--peer", "tcp/127.0.0.1:7447") or
    ("--connect", ENDPOINT); scenario_file: the run's scenario (TOML or resolved JSON), else the
    logger asks the world's queryable; recording_id: default the run id, so that every sink and
    every later replay of the run land in the same Rerun recording; owner: the pid whose end
    ends a web viewer's serving (the launcher's own).
    """
    argv = [python, "-m", "viz", "--run-id", run_id]
    if prefix is not None:
        argv += ["--prefix", prefix]
    argv += list(network)
    if scenario_file is not None:
        argv += ["--scenario", str(scenario_file)]
    if recording_id is not None:
        argv += ["--recording-id", recording_id]
    if owner is not None:
        argv += ["--owner", str(owner)]
    return argv + options.argv()


def viz_token_key(keys: KeySpace) -> str:
    """The logger's liveliness token, declared once it is subscribed to the run's telemetry.

    A launcher that waits for it (briefly: the logger must never hold up a run) before it
    starts the agents loses no step. (Presence.parse_presence ignores it.)
    """
    return keys.alive_viz()
