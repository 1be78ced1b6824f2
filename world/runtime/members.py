"""Who is who in a secure run: the members' names and roles, and one member's folder.

`python -m world.runtime.credentials prepare` writes one folder per member (router, world,
robot-<j>, viewer, launcher); `load_member` reads one back on the member's host. A member's
name is its Zenoh username and its certificate's common name.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

from world.runtime.codec import WireError
from world.runtime.keys import KeySpace

ROUTER, WORLD, VIEWER, LAUNCHER = "router", "world", "viewer", "launcher"
ROBOT = "robot"
ROLES = (ROUTER, WORLD, ROBOT, VIEWER, LAUNCHER)
MAX_ROBOTS = 1000  # one certificate and ten ACL rules each: past this, a run is not hand-run
CA_FILE, CERT_FILE, KEY_FILE = "ca.pem", "cert.pem", "key.pem"
MEMBER_FILE, DICTIONARY_FILE, ACL_FILE, RUN_FILE = (
    "member.json",
    "usrpwd.txt",
    "acl.json",
    "run.json",
)


class SecurityError(WireError):
    """Credentials or options that cannot be used; the message says why, in one line (a
    WireError, so that every entry point reports it as bad input: exit 2)."""


def robot_member(robot: int) -> str:
    return f"{ROBOT}-{robot}"


def check_robots(robots: int) -> int:
    if isinstance(robots, bool) or not isinstance(robots, int) or not 1 <= robots <= MAX_ROBOTS:
        raise SecurityError(f"robots: must be an integer in 1..{MAX_ROBOTS}, got {robots!r}")
    return robots


def member_names(robots: int) -> list[str]:
    """Every member of a run of `robots` robots, the router first."""
    check_robots(robots)
    return [ROUTER, WORLD, *(robot_member(j) for j in range(robots)), VIEWER, LAUNCHER]


def role_of(member: str) -> tuple[str, int | None]:
    """("robot", j) for "robot-<j>", (member, None) for the other roles."""
    if member in (ROUTER, WORLD, VIEWER, LAUNCHER):
        return member, None
    head, _, tail = member.partition("-")
    if head == ROBOT and tail.isdigit() and str(int(tail)) == tail:
        return ROBOT, int(tail)
    raise SecurityError(
        f"member: not a member name (router, world, robot-<j>, viewer, launcher): {member!r}"
    )


@dataclasses.dataclass(frozen=True)
class Member:
    """One member's folder: where its files are, and who it is."""

    directory: Path
    name: str
    run_id: str
    prefix: str
    user: str
    password: str

    @property
    def ca_certificate(self) -> Path:
        return self.directory / CA_FILE

    @property
    def certificate(self) -> Path:
        return self.directory / CERT_FILE

    @property
    def private_key(self) -> Path:
        return self.directory / KEY_FILE

    @property
    def keys(self) -> KeySpace:
        return KeySpace(self.run_id, self.prefix)


def load_member(directory: str | os.PathLike[str]) -> Member:
    """The member whose folder `prepare` wrote at `directory` (copied to this host)."""
    path = Path(directory)
    if not path.is_dir():
        raise SecurityError(f"--credentials: no folder {str(path)!r}")
    try:
        data = json.loads((path / MEMBER_FILE).read_text())
        member = Member(
            directory=path.resolve(),
            name=str(data["name"]),
            run_id=str(data["run_id"]),
            prefix=str(data["prefix"]),
            user=str(data["user"]),
            password=str(data["password"]),
        )
    except (OSError, ValueError, KeyError, TypeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
        raise SecurityError(
            f"--credentials: {str(path)!r} is not a member folder ({reason})"
        ) from None
    role_of(member.name)
    for f in (member.ca_certificate, member.certificate, member.private_key):
        if not f.is_file():
            raise SecurityError(f"--credentials: {str(f)!r} is missing")
    return member


def check_member(member: Member, expected: str, run_id: str | None, prefix: str | None) -> Member:
    """`member` if it is `expected` (e.g. "robot-1") of run `run_id` under `prefix`."""
    if member.name != expected:
        raise SecurityError(
            f"--credentials: {str(member.directory)!r} is {member.name}'s folder, not {expected}'s"
        )
    if run_id is not None and member.run_id != run_id:
        raise SecurityError(
            f"--credentials: {str(member.directory)!r} is for run {member.run_id!r}, not {run_id!r}"
        )
    if prefix is not None and member.prefix != prefix:
        raise SecurityError(
            f"--credentials: {str(member.directory)!r} is for prefix {member.prefix!r}, "
            f"not {prefix!r}"
        )
    return member
