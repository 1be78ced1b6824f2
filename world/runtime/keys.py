"""The key space of a run: every key expression under `<prefix>/<run-id>/`, built here only.

The default prefix carries the schema version, so runs of different schemas never meet.
"""

from __future__ import annotations

import re
import secrets
import time
from dataclasses import dataclass

from world.runtime.codec import SCHEMA_VERSION, WireError

DEFAULT_PREFIX = f"ccmpc/v{SCHEMA_VERSION}"

_SEGMENT = re.compile(r"[A-Za-z0-9_.-]{1,64}")


def check_run_id(run_id: str) -> str:
    """A run id is one key segment: letters, digits, '_', '-', '.' (at most 64)."""
    if not isinstance(run_id, str) or not _SEGMENT.fullmatch(run_id):
        raise WireError(f"run id: must be 1-64 letters, digits, '_', '-' or '.', got {run_id!r}")
    return run_id


def check_prefix(prefix: str) -> str:
    """A prefix is one or more '/'-separated segments (no wildcards)."""
    if not isinstance(prefix, str) or not all(_SEGMENT.fullmatch(s) for s in prefix.split("/")):
        raise WireError(
            f"key prefix: must be '/'-separated segments of letters, digits, '_', '-' or '.', "
            f"got {prefix!r}"
        )
    return prefix


def new_run_id() -> str:
    """Unique enough for one machine and one day: time to the second plus 24 random bits."""
    return f"{time.strftime('%Y%m%d-%H%M%S')}-{secrets.token_hex(3)}"


@dataclass(frozen=True)
class KeySpace:
    """Every key expression of one run."""

    run_id: str
    prefix: str = DEFAULT_PREFIX

    def __post_init__(self) -> None:
        check_run_id(self.run_id)
        check_prefix(self.prefix)

    @property
    def root(self) -> str:
        return f"{self.prefix}/{self.run_id}"

    def state(self, robot: int) -> str:
        """World -> robot and its neighbours: the robot's true state at t_k."""
        return f"{self.root}/robot/{robot}/state"

    def best(self, robot: int) -> str:
        """Robot -> its neighbours: its opening plan (l = 0) or global best of generation l."""
        return f"{self.root}/robot/{robot}/best"

    def report(self, robot: int) -> str:
        """Robot -> world: its input for step k and what the record says about the step."""
        return f"{self.root}/robot/{robot}/input"

    def telemetry(self) -> str:
        """World -> observers: one StepTelemetry per step."""
        return f"{self.root}/telemetry"

    def scenario(self) -> str:
        """The world's queryable: the resolved scenario."""
        return f"{self.root}/scenario"

    def alive_world(self) -> str:
        return f"{self.root}/alive/world"

    def alive_robot(self, robot: int) -> str:
        """Declared once the agent subscribes to everything it needs."""
        return f"{self.root}/alive/robot/{robot}"

    def alive_viz(self) -> str:
        """The Rerun logger's token: it holds the telemetry subscription (see viz/)."""
        return f"{self.root}/alive/viz"

    def alive_launcher(self) -> str:
        """The launcher's token: declared once it has seen the world and every robot ready, so
        that a world told to wait for it starts step 0 with the launcher watching."""
        return f"{self.root}/alive/launcher"

    def ready_robot(self, robot: int) -> str:
        """Declared once the agent also sees its neighbours' alive tokens, i.e. they see its
        subscriptions: from then on nothing it publishes to them is lost."""
        return f"{self.root}/ready/robot/{robot}"

    def presence(self) -> str:
        """Every liveliness token of the run."""
        return f"{self.root}/**"

    def parse_presence(self, key: str) -> tuple[str, int | None] | None:
        """("alive", None) for the world, ("viz", None) for the Rerun logger, ("launcher", None)
        for the launcher, ("alive" | "ready", j) for robot j, None otherwise."""
        head = self.root + "/"
        if not key.startswith(head):
            return None
        parts = key[len(head) :].split("/")
        if parts == ["alive", "world"]:
            return ("alive", None)
        if parts == ["alive", "viz"]:
            return ("viz", None)
        if parts == ["alive", "launcher"]:
            return ("launcher", None)
        robot = len(parts) == 3 and parts[0] in ("alive", "ready") and parts[1] == "robot"
        if robot and re.fullmatch(r"[0-9]{1,6}", parts[2]):
            return (parts[0], int(parts[2]))
        return None
