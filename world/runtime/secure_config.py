"""The Zenoh settings of a secure run, and a user's own Zenoh file underneath ours.

One router holds the policy; every member is a client of it over mutual TLS with its own
certificate and password (docs/running.md, "On several hosts"). The settings functions are
pure: they take a member's folder and return plain dicts in Zenoh's own configuration layout,
which `zenoh_config` turns into a zenoh.Config, optionally on top of a user's
`--zenoh-config FILE` (Zenoh's JSON5; the project's settings win wherever both speak).

TLS names: a client checks the router's certificate against the endpoint's host, and rustls
matches an IP endpoint only against IP-address SANs: `prepare --host` must list every name and
address clients will connect to. A client presents its certificate only with `enable_mtls` set
on its side too.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from typing import Any

import zenoh

from world.runtime.codec import WireError
from world.runtime.members import ACL_FILE, DICTIONARY_FILE, ROUTER, Member, SecurityError, role_of
from world.runtime.session import CONNECT_RETRY, check_endpoint, flatten, insert_settings

__all__ = ["client_settings", "flatten", "merge", "router_settings", "zenoh_config"]

MAX_CONNECT_TIMEOUT_S = 24 * 3600.0


def tls_endpoints(endpoints: Sequence[str], what: str) -> list[str]:
    """`endpoints` if each is a tls/HOST:PORT endpoint (and there is one at least)."""
    out = []
    for e in endpoints:
        try:
            e = check_endpoint(e)
        except WireError as exc:
            raise SecurityError(str(exc)) from None
        if not e.startswith("tls/"):
            raise SecurityError(
                f"{what}: with credentials only tls/ endpoints are taken, got {e!r}"
            )
        out.append(e)
    if not out:
        raise SecurityError(f"{what}: needs at least one tls/HOST:PORT endpoint")
    return out


def _lease_ms(lease_s: float) -> int:
    if not (isinstance(lease_s, int | float) and math.isfinite(lease_s) and lease_s > 0):
        raise SecurityError(f"--lease: must be a positive number of seconds, got {lease_s!r}")
    return max(1, round(lease_s * 1000))


def router_settings(router: Member, listen: Sequence[str], *, lease_s: float | None = None) -> dict:
    """The router's settings: listens on tls/ endpoints only, requires a client certificate
    signed by the run's CA (mTLS) and a password from the run's dictionary, and enforces the
    run's access-control list."""
    if role_of(router.name)[0] != ROUTER:
        raise SecurityError(
            f"--credentials: {str(router.directory)!r} is {router.name}'s folder, not router's"
        )
    try:
        acl = json.loads((router.directory / ACL_FILE).read_text())
    except (OSError, ValueError) as exc:
        raise SecurityError(f"--credentials: {router.directory / ACL_FILE}: {exc}") from None
    settings: dict[str, Any] = {
        "mode": "router",
        "listen": {"endpoints": tls_endpoints(listen, "--listen")},
        "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "link": {
                "protocols": ["tls"],
                "tls": {
                    "root_ca_certificate": str(router.ca_certificate),
                    "listen_certificate": str(router.certificate),
                    "listen_private_key": str(router.private_key),
                    "enable_mtls": True,
                    "close_link_on_expiration": True,
                },
            },
            "auth": {"usrpwd": {"dictionary_file": str(router.directory / DICTIONARY_FILE)}},
        },
        "adminspace": {"enabled": False},
        "access_control": acl,
    }
    if lease_s is not None:
        settings["transport"]["link"]["tx"] = {"lease": _lease_ms(lease_s)}
    return settings


def client_settings(
    member: Member,
    connect: Sequence[str],
    *,
    connect_timeout_s: float = 60.0,
    lease_s: float | None = None,
    verify_name: bool = True,
) -> dict:
    """A member's client settings: connects to the router's tls/ endpoints with its own
    certificate (mTLS) and password, and checks the router's certificate against the run's CA
    and, with verify_name, against the endpoint's host name or IP address (the router's
    certificate must list it: `prepare --host`)."""
    if role_of(member.name)[0] == ROUTER:
        raise SecurityError("--credentials: the router's folder is not a client's")
    ok = isinstance(connect_timeout_s, int | float) and math.isfinite(connect_timeout_s)
    timeout_ms = round(connect_timeout_s * 1000) if ok else -1
    if not 0 <= timeout_ms <= MAX_CONNECT_TIMEOUT_S * 1000:
        raise SecurityError(f"connect timeout: must be 0..86400 s, got {connect_timeout_s!r}")
    settings: dict[str, Any] = {
        "mode": "client",
        "connect": {
            "endpoints": tls_endpoints(connect, "--connect"),
            "timeout_ms": timeout_ms,
            "retry": dict(CONNECT_RETRY),
        },
        "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {
                "protocols": ["tls"],
                "tls": {
                    "root_ca_certificate": str(member.ca_certificate),
                    "connect_certificate": str(member.certificate),
                    "connect_private_key": str(member.private_key),
                    # without it the client does not present its certificate
                    "enable_mtls": True,
                    "verify_name_on_connect": verify_name,
                },
            },
            "auth": {"usrpwd": {"user": member.user, "password": member.password}},
        },
    }
    if lease_s is not None:
        settings["transport"]["link"]["tx"] = {"lease": _lease_ms(lease_s)}
    return settings


def merge(base: Mapping[str, Any], top: Mapping[str, Any]) -> dict:
    """`base` with `top` on top: objects merge key by key, anything else in `top` replaces
    (lists too: the project's endpoints and ACL rules are never appended to a user's)."""
    out = dict(base)
    for key, value in top.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = merge(out[key], value)
        else:
            out[key] = value if not isinstance(value, Mapping) else merge({}, value)
    return out


def _one_line(exc: BaseException) -> str:
    """A Zenoh error without its source location and the configuration dump it may carry; a
    JSON5 parse error as `line:column: what was expected`."""
    text = str(exc).split(" at /")[0].strip()
    if not text:
        return repr(exc)
    lines = [line.strip() for line in text.splitlines()]
    if lines[0].startswith("-->"):  # pest's report: " --> 2:1", a caret, "= expected ..."
        where = lines[0].removeprefix("-->").strip()
        what = next((x.removeprefix("=").strip() for x in lines if x.startswith("=")), "")
        return f"line {where}: {what}" if what else f"line {where}"
    head, brace, _ = lines[0].partition(": {")
    return head if brace else lines[0][:300]


def check_user_file(user_file: str | os.PathLike[str]) -> None:
    """Fail unless `user_file` is a Zenoh configuration Zenoh itself can read."""
    zenoh_config({}, user_file)


def zenoh_config(
    settings: Mapping[str, Any], user_file: str | os.PathLike[str] | None = None
) -> zenoh.Config:
    """A zenoh.Config: the user's Zenoh JSON5 file (if any) with `settings` on top, leaf by
    leaf, so that the user's other settings stay and ours win wherever both speak."""
    try:
        if user_file is None:
            config = zenoh.Config()
        elif not os.path.isfile(user_file):
            raise SecurityError(f"--zenoh-config: no file {str(user_file)!r}")
        else:
            config = zenoh.Config.from_file(str(user_file))
    except (zenoh.ZError, OSError, ValueError) as exc:
        if isinstance(exc, SecurityError):
            raise
        raise SecurityError(f"--zenoh-config: {user_file}: {_one_line(exc)}") from None
    try:
        return insert_settings(config, settings)
    except (zenoh.ZError, ValueError) as exc:
        raise SecurityError(f"zenoh config: {_one_line(exc)}") from None
