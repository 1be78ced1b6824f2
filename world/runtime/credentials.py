"""A run's credentials for hand-run hosts: a certificate authority, and one folder per member.

`prepare` writes, for one run, a fresh certificate authority and one folder per member (router,
world, robot-<j>, viewer, launcher). Each folder is what that member's host needs and nothing
more: the CA certificate, the member's certificate and private key, its `member.json` (name,
role, run, user and password); the router's folder also holds the usrpwd dictionary and the
access-control list (world/runtime/access.py). The CA's private key is not kept: nobody can be
added to a run later. Every process takes its folder as `--credentials DIR/<member>`; the
launcher takes the whole DIR and hands each child its own.

    python -m world.runtime.credentials prepare --run-id ID --robots N --out DIR [--host H ...]

prints which folder goes to which host.
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import json
import os
import re
import secrets
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import NoReturn

from world.runtime.access import access_control
from world.runtime.codec import WireError
from world.runtime.keys import DEFAULT_PREFIX, KeySpace
from world.runtime.members import (
    ACL_FILE,
    CA_FILE,
    CERT_FILE,
    DICTIONARY_FILE,
    KEY_FILE,
    MEMBER_FILE,
    ROUTER,
    RUN_FILE,
    SecurityError,
    check_robots,
    member_names,
)

DEFAULT_HOSTS = ("localhost", "127.0.0.1", "::1")
DEFAULT_VALID_DAYS = 30


# ---------------------------------------------------------------------------------------------
# Generating a run's credentials


_DNS_NAME = re.compile(
    r"(?=.{1,253}$)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
    r"(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*"
)


def _host_names(hosts: Sequence[str]) -> list:
    """The router certificate's subject alternative names: an IP address SAN for an address,
    a DNS name SAN otherwise (rustls matches an IP endpoint only against IP SANs)."""
    from cryptography import x509

    names: list = []
    for h in hosts:
        if isinstance(h, str) and _is_ip(h):
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        elif isinstance(h, str) and _DNS_NAME.fullmatch(h):
            names.append(x509.DNSName(h))
        else:
            raise SecurityError(f"--host: not a host name or IP address: {h!r}")
    return names


def _is_ip(h: str) -> bool:
    try:
        ipaddress.ip_address(h)
    except ValueError:
        return False
    return True


def _write(path: Path, data: bytes | str, mode: int = 0o600) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    with os.fdopen(fd, "wb") as f:
        f.write(data.encode() if isinstance(data, str) else data)


def _certificate(
    subject_cn: str,
    key,
    issuer_cn: str,
    issuer_key,
    *,
    ca: bool,
    sans: list,
    server: bool,
    days: int,
):
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    now = datetime.datetime.now(datetime.UTC)
    builder = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, subject_cn)]))
        .issuer_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, issuer_cn)]))
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(hours=1))
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=ca, path_length=0 if ca else None), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
    )
    usage = x509.KeyUsage(
        digital_signature=True,
        key_cert_sign=ca,  # only the CA signs certificates
        crl_sign=ca,
        content_commitment=False,
        key_encipherment=False,
        data_encipherment=False,
        key_agreement=False,
        encipher_only=False,
        decipher_only=False,
    )
    builder = builder.add_extension(usage, critical=True)
    if not ca:
        purpose = ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH
        builder = builder.add_extension(x509.ExtendedKeyUsage([purpose]), critical=False)
        builder = builder.add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(issuer_key.public_key()),
            critical=False,
        )
        if sans:
            builder = builder.add_extension(x509.SubjectAlternativeName(sans), critical=False)
    return builder.sign(issuer_key, hashes.SHA256())


def prepare(
    out: str | os.PathLike[str],
    run_id: str,
    robots: int,
    *,
    hosts: Sequence[str] = DEFAULT_HOSTS,
    neighbors: Sequence[Sequence[int]] | None = None,
    prefix: str = DEFAULT_PREFIX,
    valid_days: int = DEFAULT_VALID_DAYS,
    tls: bool = True,
) -> dict[str, Path]:
    """Write a run's credentials into the new folder `out`; returns {member: its folder}.

    hosts: the router's host names and IP addresses, written into its certificate's subject
    alternative names (a client checks the endpoint's host against them). Every password is
    fresh (128 random bits); files are 0600, folders 0700; `out` must not exist yet.
    """
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ec

    try:
        keys = KeySpace(run_id, prefix)
    except WireError as exc:
        raise SecurityError(str(exc)) from None
    check_robots(robots)
    if (
        isinstance(valid_days, bool)
        or not isinstance(valid_days, int)
        or not 1 <= valid_days <= 3650
    ):
        raise SecurityError(f"valid days: must be an integer in 1..3650, got {valid_days!r}")
    router_sans = _host_names(list(hosts))
    if not router_sans:
        raise SecurityError("--host: the router's certificate needs at least one host name or IP")
    acl = access_control(keys, robots, neighbors, tls=tls)  # checks neighbors before any write
    root = Path(out)
    if root.exists():
        raise SecurityError(f"--out: {root} exists already (credentials are never overwritten)")
    try:
        root.mkdir(mode=0o700, parents=False)
    except OSError as exc:
        raise SecurityError(f"--out: cannot create {root}: {exc.strerror}") from None

    pem = serialization.Encoding.PEM
    ca_name = f"ccmpc run {run_id} CA"
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_cert = _certificate(
        ca_name, ca_key, ca_name, ca_key, ca=True, sans=[], server=False, days=valid_days
    )
    ca_pem = ca_cert.public_bytes(pem)
    folders: dict[str, Path] = {}
    dictionary: list[str] = []
    for member in member_names(robots):
        folder = root / member
        folder.mkdir(mode=0o700)
        key = ec.generate_private_key(ec.SECP256R1())
        from cryptography import x509

        server = member == ROUTER
        sans = router_sans if server else [x509.DNSName(member)]
        cert = _certificate(
            member, key, ca_name, ca_key, ca=False, sans=sans, server=server, days=valid_days
        )
        _write(folder / CA_FILE, ca_pem, 0o644)
        _write(folder / CERT_FILE, cert.public_bytes(pem), 0o644)
        _write(
            folder / KEY_FILE,
            key.private_bytes(pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()),
        )
        password = secrets.token_hex(16)
        if member != ROUTER:
            dictionary.append(f"{member}:{password}")
        _write(
            folder / MEMBER_FILE,
            json.dumps(
                {
                    "name": member,
                    "run_id": run_id,
                    "prefix": prefix,
                    "user": member,
                    "password": password,
                },
                indent=1,
            )
            + "\n",
        )
        folders[member] = folder
    _write(root / ROUTER / DICTIONARY_FILE, "\n".join(dictionary) + "\n")
    _write(root / ROUTER / ACL_FILE, json.dumps(acl, indent=1) + "\n")
    _write(
        root / RUN_FILE,
        json.dumps(
            {
                "run_id": run_id,
                "prefix": prefix,
                "robots": robots,
                "router_hosts": list(hosts),
                "neighbors": None if neighbors is None else [list(map(int, n)) for n in neighbors],
            },
            indent=1,
        )
        + "\n",
        0o644,
    )
    return folders


def copy_plan(folders: Mapping[str, Path], run_id: str, listen: Sequence[str]) -> list[str]:
    """What to copy to which host, one line each. Each member's folder holds its private key
    and password: it goes to that member's host only, over a channel you trust."""
    connect = listen[0]
    lines = [
        f"run {run_id}: copy each folder to its member's host only (each holds that member's "
        "private key and password), e.g. with scp -r, then delete this copy",
        f"  {folders[ROUTER]}/  ->  the router's host; it listens on {', '.join(listen)}",
    ]
    for member, folder in folders.items():
        if member != ROUTER:
            lines.append(f"  {folder}/  ->  {member}'s host; it connects to {connect}")
    return lines


# ---------------------------------------------------------------------------------------------
# python -m world.runtime.credentials prepare ...


def _neighbors_arg(text: str | None, robots: int) -> list[list[int]] | None:
    if text is None:
        return None
    if text == "ring":
        if robots < 3:
            return [[i for i in range(robots) if i != j] for j in range(robots)]
        return [[(j - 1) % robots, (j + 1) % robots] for j in range(robots)]
    try:
        data = json.loads(text)
        if not isinstance(data, list) or not all(
            isinstance(n, list) and all(isinstance(i, int) and not isinstance(i, bool) for i in n)
            for n in data
        ):
            raise ValueError
    except ValueError:
        raise SecurityError(
            f"--neighbors: 'ring' or a JSON list of index lists, got {text!r}"
        ) from None
    return data


class _UsageError(Exception):
    pass


class _OneLineParser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # argparse's usage errors: one line, exit 2
        raise _UsageError(message)


def build_parser(
    parser_class: type[argparse.ArgumentParser] = argparse.ArgumentParser,
) -> argparse.ArgumentParser:
    parser = parser_class(
        prog="python -m world.runtime.credentials",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("prepare", help="write a run's credentials for hand-run hosts")
    p.add_argument("--run-id", required=True)
    p.add_argument("--robots", required=True, type=int)
    p.add_argument("--out", required=True, metavar="DIR", help="a new folder")
    p.add_argument(
        "--host",
        action="append",
        metavar="NAME_OR_IP",
        help="the router's host name or IP address as clients will connect to it (repeatable; "
        f"default: {', '.join(DEFAULT_HOSTS)})",
    )
    p.add_argument("--port", type=int, default=7447, help="the router's port (default: 7447)")
    p.add_argument(
        "--neighbors",
        metavar="ring|JSON",
        help="robot j reads only its neighbours' states and bests (default: all)",
    )
    p.add_argument("--valid-days", type=int, default=DEFAULT_VALID_DAYS)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser(_OneLineParser)
    try:
        args = parser.parse_args(argv)
        hosts = args.host or list(DEFAULT_HOSTS)
        if not 1 <= args.port <= 65535:
            raise SecurityError(f"--port: must be 1..65535, got {args.port}")
        neighbors = _neighbors_arg(args.neighbors, check_robots(args.robots))
        folders = prepare(
            args.out,
            args.run_id,
            args.robots,
            hosts=hosts,
            neighbors=neighbors,
            valid_days=args.valid_days,
        )
    except (_UsageError, SecurityError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    listen = [f"tls/{'[' + h + ']' if ':' in h else h}:{args.port}" for h in hosts]
    print("\n".join(copy_plan(folders, args.run_id, listen)))
    return 0


def load_run(directory: str | os.PathLike[str]) -> dict:
    """The run.json of a prepared run's folder: {run_id, prefix, robots, ...}."""
    path = Path(directory)
    if not path.is_dir():
        raise SecurityError(f"--credentials: no folder {str(path)!r}")
    try:
        data = json.loads((path / RUN_FILE).read_text())
        run = {"run_id": str(data["run_id"]), "prefix": str(data["prefix"])}
        run["robots"] = check_robots(data["robots"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
        raise SecurityError(
            f"--credentials: {str(path)!r} is not a prepared run's folder ({reason}); "
            "give the folder prepare wrote (it holds run.json)"
        ) from None
    return run


if __name__ == "__main__":
    raise SystemExit(main())
