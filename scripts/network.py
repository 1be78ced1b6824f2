"""How a distributed run's processes meet: the network each child is given, the launcher's own
session, and a free loopback port."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import socket
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import zenoh

from world.runtime.cli import DEFAULT_LEASE_S, is_loopback
from world.runtime.keys import KeySpace
from world.runtime.members import (
    LAUNCHER,
    ROUTER,
    VIEWER,
    WORLD,
    SecurityError,
    check_member,
    load_member,
    robot_member,
)
from world.runtime.secure_config import (
    check_user_file,
    client_settings,
    tls_endpoints,
    zenoh_config,
)
from world.runtime.session import (
    StopFlag,
    check_endpoint,
    session_settings,
    unix_socket_endpoint,
)

if TYPE_CHECKING:
    from scripts.distributed import Children


@dataclass(frozen=True)
class Network:
    """How the run's processes meet: their network options and the launcher's own session."""

    world: tuple[str, ...]
    agent: tuple[str, ...]
    mode: str
    endpoint: str
    lease_s: float = DEFAULT_LEASE_S
    credentials: Path | None = None  # a prepared run's folder: each child gets its member's
    zenoh_config: Path | None = None  # the user's Zenoh file, passed to every child
    router_listen: str | None = None  # a secure router the launcher starts (tls/HOST:PORT)

    @property
    def loopback_mesh(self) -> bool:
        """The launcher's own peer mesh on this host: each agent links only to the world and to
        its neighbours (docs/decisions.md, "Each agent linked to the world and its neighbours
        only")."""
        return self.mode == "peer" and is_loopback(self.endpoint)

    def agent_links(self, robots: int, folder: Path) -> list[str] | None:
        """Each agent's listening endpoint in a loopback mesh: a Unix socket in the run's
        private `folder` (docs/decisions.md, "Agents linked by Unix sockets"), or a free
        loopback port when that path is too long; None (Zenoh's gossip finds the peers) in
        any other network."""
        return mesh_links(folder, robots) if self.loopback_mesh else None

    def agent_argv(
        self, robot: int, links: Sequence[str] | None, neighbors: Sequence[int]
    ) -> list[str]:
        """Robot `robot`'s agent's network options: with `links` (agent_links), it listens on
        its own and connects to its neighbours'."""
        out = [*self.agent, *self.member_argv(robot_member(robot))]
        if links is None:
            return out
        peers = [a for j in neighbors for a in ("--peer", links[j])]
        return [*out, "--listen", links[robot], *peers]

    def member_argv(self, member: str) -> list[str]:
        """The options that tell a child which member it is (none for an open run)."""
        out = []
        if self.credentials is not None:
            out += ["--credentials", str(self.credentials / member)]
        if self.zenoh_config is not None:
            out += ["--zenoh-config", str(self.zenoh_config)]
        return out

    @classmethod
    def from_args(cls, args: argparse.Namespace, *, lease_s: float = DEFAULT_LEASE_S) -> Network:
        """From --router, --connect or --listen; with none of them, a peer mesh on loopback."""
        zcfg = getattr(args, "zenoh_config", None)
        if zcfg is not None:
            check_user_file(zcfg)
            zcfg = zcfg.resolve()
        credentials = getattr(args, "credentials", None)
        if args.router is not None and not getattr(args, "insecure", False):
            return cls.secure_router(args.router, credentials, lease_s, zcfg)
        if credentials is not None:
            if args.connect is None:
                raise SecurityError(
                    "--credentials: the run's members join its router: start python -m "
                    "world.router --credentials DIR/router --listen tls/HOST:PORT, then give "
                    "--connect tls/HOST:PORT (not --router or --listen)"
                )
            ep = tls_endpoints([args.connect], "--connect")[0]
            net = ("--connect", ep)
            return cls(net, net, "client", ep, lease_s, credentials.resolve(), zcfg)
        if args.router is not None:  # --insecure: the world opens a plain router there
            ep = check_endpoint(args.router)
            world = ("--router", ep, "--insecure")
            return cls(world, ("--connect", ep), "client", ep, lease_s, None, zcfg)
        if args.connect is not None:
            ep = check_endpoint(args.connect)
            return cls(("--connect", ep), ("--connect", ep), "client", ep, lease_s, None, zcfg)
        ep = check_endpoint(args.listen or f"tcp/127.0.0.1:{free_port()}")
        # On this host the launcher names every link the run needs; across hosts gossip finds them.
        sparse = ("--no-gossip",) if is_loopback(ep) else ()
        world, agent = ("--listen", ep, *sparse), ("--peer", ep, *sparse)
        return cls(world, agent, "peer", ep, lease_s, None, zcfg)

    @classmethod
    def secure_router(
        cls, endpoint: str, credentials: Path | None, lease_s: float, zcfg: Path | None
    ) -> Network:
        """`--router ENDPOINT` without --insecure: the launcher starts `python -m world.router`
        listening on tls/HOST:PORT with the run's credentials (generated into `credentials`,
        or a temporary folder, by `prepare_credentials`), and every process joins it."""
        proto_host, port = check_endpoint(endpoint).rsplit(":", 1)
        host = proto_host.split("/", 1)[1]
        listen = f"tls/{host}:{port}"
        local = "127.0.0.1" if host in ("0.0.0.0", "[::]") else host
        ep = f"tls/{local}:{port}"
        folder = None if credentials is None else credentials.resolve()
        net = ("--connect", ep)
        return cls(net, net, "client", ep, lease_s, folder, zcfg, router_listen=listen)

    def router_hosts(self) -> list[str]:
        """The names and addresses the launcher's router certificate lists: loopback, the
        address it listens on, and this host's names (for agents on other hosts)."""
        assert self.router_listen is not None
        host = self.router_listen.split("/", 1)[1].rsplit(":", 1)[0].strip("[]")
        names = ["localhost", "127.0.0.1", "::1"]
        if host not in ("0.0.0.0", "::"):
            names.append(host)
        names += [socket.gethostname(), socket.getfqdn()]
        return [n for n in dict.fromkeys(names) if n and _usable_host(n)]

    def router_argv(self) -> list[str]:
        assert self.router_listen is not None and self.credentials is not None
        return [
            *("--credentials", str(self.credentials / ROUTER), "--listen", self.router_listen),
            *("--lease", f"{self.lease_s:g}"),
        ]

    def launcher_config(self, connect_timeout_s: float) -> zenoh.Config:
        if self.credentials is not None:
            member = load_member(self.credentials / LAUNCHER)
            settings = client_settings(
                member, [self.endpoint], connect_timeout_s=connect_timeout_s, lease_s=self.lease_s
            )
        elif self.mode == "client" or self.loopback_mesh:
            # In a loopback mesh, a client of the world, which routes the agents' tokens to it.
            settings = session_settings(
                mode="client",
                connect=[self.endpoint],
                connect_timeout_s=connect_timeout_s,
                lease_s=self.lease_s,
            )
        else:
            settings = session_settings(mode="peer", connect=[self.endpoint], lease_s=self.lease_s)
        return zenoh_config(settings, self.zenoh_config)

    def check_members(self, robots: int, keys: KeySpace, viewer: bool) -> None:
        """Every member folder this run's children need is there, and of this run."""
        if self.credentials is None:
            return
        members = [WORLD, LAUNCHER, *(robot_member(j) for j in range(robots))]
        for name in members + ([VIEWER] if viewer else []):
            check_member(load_member(self.credentials / name), name, keys.run_id, keys.prefix)


def _usable_host(name: str) -> bool:
    try:
        from world.runtime.credentials import _host_names

        _host_names([name])
    except SecurityError:
        return False
    return True


def prepare_credentials(network: Network, folder: Path, keys: KeySpace, robots: int) -> Network:
    """The network with its secure router's credentials: those already in `network`'s folder
    (prepared by hand), or else new ones written into `folder`."""
    from world.runtime.credentials import prepare

    if network.credentials is not None and network.credentials.exists():
        return network
    target = network.credentials or folder
    prepare(target, keys.run_id, robots, hosts=network.router_hosts(), prefix=keys.prefix)
    return dataclasses.replace(network, credentials=target.resolve())


def mesh_links(folder: Path, robots: int) -> list[str]:
    """Robot j's endpoint in a mesh on this host: a Unix socket `robot-<j>` in `folder`, or a
    free loopback port when that path is too long."""
    sockets = [unix_socket_endpoint(folder, f"robot-{j}") for j in range(robots)]
    return [s if s is not None else f"tcp/127.0.0.1:{free_port()}" for s in sockets]


def free_port() -> int:
    """A loopback TCP port free right now (the world binds it a moment later)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@contextlib.contextmanager
def launcher_session(
    network: Network, children: Children, stop: StopFlag, deadline: float
) -> Iterator[zenoh.Session | None]:
    """The launcher's own session; None if a child died or a signal came first."""
    session = None
    while session is None:
        try:
            # Short tries, so that a dead child or a signal is noticed while a router comes up.
            session = zenoh.open(network.launcher_config(connect_timeout_s=0.5))
        except zenoh.ZError:
            if stop or children.exited() or time.perf_counter() > deadline:
                break
    try:
        yield session
    finally:
        if session is not None:
            session.close()
