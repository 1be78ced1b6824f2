"""The router's access-control list of a secure run: default deny, and per member only the
flows of its role.

The router's interceptors see a message *ingress* when it comes from a member and *egress*
when the router sends it to one, so each flow of the run is allowed twice: a state put by the
world is `put` ingress for the world and `put` egress for the robot that subscribed; robot j's
`declare_subscriber` (ingress) is what lets the router route the states to it at all. A rule's
key expressions must *include* the message's key expression: a liveliness subscriber on
`<run>/**` needs a rule on `<run>/**` (or wider). A writer also needs `declare_subscriber`
*egress* on the keys it writes: a declared publisher sends only to subscribers the router told
it of (tests/test_security.py). A member's subject is its username and its certificate's
common name together, so a stolen certificate without its password, or a password with
another member's certificate, gets no rights at all.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from world.runtime.keys import KeySpace
from world.runtime.members import (
    LAUNCHER,
    ROBOT,
    ROUTER,
    VIEWER,
    WORLD,
    SecurityError,
    check_robots,
    member_names,
    role_of,
)

# The ACL's message names (zenoh 1.x AclMessage), as the configuration spells them.
PUT, DELETE, QUERY, REPLY = "put", "delete", "query", "reply"
DECLARE_SUBSCRIBER, DECLARE_QUERYABLE = "declare_subscriber", "declare_queryable"
LIVELINESS_TOKEN, LIVELINESS_QUERY = "liveliness_token", "liveliness_query"
DECLARE_LIVELINESS_SUBSCRIBER = "declare_liveliness_subscriber"
INGRESS, EGRESS = "ingress", "egress"


def _rule(rule_id: str, flow: str, messages: Sequence[str], key_exprs: Sequence[str]) -> dict:
    return {
        "id": rule_id,
        "permission": "allow",
        "flows": [flow],
        "messages": list(messages),
        "key_exprs": list(key_exprs),
    }


def _robot_reads(
    keys: KeySpace, j: int, robots: int, neighbors: Sequence[Sequence[int]] | None
) -> list[str]:
    r = keys.root
    if neighbors is None:
        return [f"{r}/robot/*/state", f"{r}/robot/*/best"]
    if len(neighbors) != robots:
        raise SecurityError(f"neighbors: one list per robot ({robots}), got {len(neighbors)}")
    near = sorted({int(i) for i in neighbors[j]} - {j})
    if any(not 0 <= i < robots for i in near):
        raise SecurityError(
            f"neighbors: robot {j}'s list {list(neighbors[j])} is out of 0..{robots - 1}"
        )
    return [keys.state(i) for i in (j, *near)] + [keys.best(i) for i in near]


def member_rules(
    keys: KeySpace, member: str, robots: int, neighbors: Sequence[Sequence[int]] | None = None
) -> list[dict]:
    """The allow rules of one member (ids prefixed with its name).

    neighbors[j]: robot j's neighbours; robot j may read their states and bests and its own
    state. None: every robot may read every state and best (writing stays its own).
    """
    role, j = role_of(member)
    r = keys.root
    presence = [keys.presence()]  # every token of the run: the processes watch all of them
    watch = [
        _rule(
            f"{member}/watch", INGRESS, [DECLARE_LIVELINESS_SUBSCRIBER, LIVELINESS_QUERY], presence
        ),
        _rule(f"{member}/tokens-seen", EGRESS, [LIVELINESS_TOKEN], presence),
    ]
    scenario_reader = [
        _rule(f"{member}/scenario-ask", INGRESS, [QUERY], [keys.scenario()]),
        _rule(f"{member}/scenario-answer", EGRESS, [REPLY, DECLARE_QUERYABLE], [keys.scenario()]),
    ]
    if role == WORLD:
        written = [f"{r}/robot/*/state", keys.telemetry()]
        reports = [f"{r}/robot/*/input"]
        return [
            *watch,
            _rule(f"{member}/token", INGRESS, [LIVELINESS_TOKEN], [keys.alive_world()]),
            _rule(f"{member}/publish", INGRESS, [PUT], written),
            # who subscribes to what it publishes (publisher matching)
            _rule(f"{member}/publish-matching", EGRESS, [DECLARE_SUBSCRIBER], written),
            _rule(f"{member}/serve", INGRESS, [DECLARE_QUERYABLE, REPLY], [keys.scenario()]),
            _rule(f"{member}/serve-asked", EGRESS, [QUERY], [keys.scenario()]),
            _rule(f"{member}/read", INGRESS, [DECLARE_SUBSCRIBER], reports),
            _rule(f"{member}/receive", EGRESS, [PUT], reports),
        ]
    if role == ROBOT:
        assert j is not None
        check_robots(robots)
        if not 0 <= j < robots:
            raise SecurityError(f"member: {member} is not a robot of a {robots}-robot run")
        reads = _robot_reads(keys, j, robots, neighbors)
        own = [keys.best(j), keys.report(j)]
        tokens = [keys.alive_robot(j), keys.ready_robot(j)]
        return [
            *watch,
            *scenario_reader,
            _rule(f"{member}/tokens", INGRESS, [LIVELINESS_TOKEN], tokens),
            _rule(f"{member}/publish", INGRESS, [PUT], own),
            _rule(f"{member}/publish-matching", EGRESS, [DECLARE_SUBSCRIBER], own),
            _rule(f"{member}/read", INGRESS, [DECLARE_SUBSCRIBER], reads),
            _rule(f"{member}/receive", EGRESS, [PUT], reads),
        ]
    if role in (VIEWER, LAUNCHER):
        rules = [
            *watch,
            *scenario_reader,
            _rule(f"{member}/read", INGRESS, [DECLARE_SUBSCRIBER], [keys.telemetry()]),
            _rule(f"{member}/receive", EGRESS, [PUT], [keys.telemetry()]),
        ]
        token = keys.alive_viz() if role == VIEWER else keys.alive_launcher()
        rules.append(_rule(f"{member}/token", INGRESS, [LIVELINESS_TOKEN], [token]))
        return rules
    return []  # the router's own session publishes nothing


def access_control(
    keys: KeySpace,
    robots: int,
    neighbors: Sequence[Sequence[int]] | None = None,
    *,
    tls: bool = True,
) -> dict:
    """The router's `access_control` section: default deny, one subject and one policy per
    member. tls: a subject is its username *and* its certificate's common name (both must
    match); without TLS (loopback only) the username alone."""
    rules: list[dict] = []
    subjects: list[dict] = []
    policies: list[dict] = []
    for member in member_names(robots):
        if member == ROUTER:
            continue
        own = member_rules(keys, member, robots, neighbors)
        rules += own
        subject: dict[str, Any] = {"id": member, "usernames": [member]}
        if tls:
            subject["cert_common_names"] = [member]
        subjects.append(subject)
        policies.append({"id": member, "rules": [r["id"] for r in own], "subjects": [member]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }
