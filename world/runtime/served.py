"""What the world serves to whoever joins: the resolved scenario and the run's options.

An agent needs nothing else to take part (the endpoint, the run id and its index aside); the
reply also says whether the steps have begun, so a late joiner knows it is a restart.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from world.model.scenario import IN_PROCESS_ONLY, Scenario, ScenarioError
from world.model.scenario_file import scenario_from_json
from world.runtime.codec import (
    Payload,
    WireError,
    check_sender,
    open_map,
    pack_message,
    read_bool,
)
from world.runtime.wire import MAX_SCENARIO_BYTES, WORLD


def encode_scenario(
    scenario: Scenario,
    run_id: str,
    options: dict[str, Any] | None = None,
    *,
    running: bool = False,
) -> bytes:
    """The queryable's reply: the resolved scenario as JSON, the run's options (a map, see
    world.runtime.options.RunOptions) and whether its steps have begun (an agent that joins
    then is a restart: it does not wait for dead neighbours)."""
    msg = {"kind": "scenario", "sender": WORLD, "run_id": run_id, "scenario": scenario.to_json()}
    if options is not None:
        msg["options"] = options
        msg["running"] = bool(running)
    return pack_message(msg)


@dataclass(frozen=True)
class ServedRun:
    """What the world's queryable serves: the scenario, the run's options map (None from a
    source that has none, e.g. a logger's pipe) and whether the steps have begun."""

    scenario: Scenario
    options: dict[str, Any] | None
    running: bool


def check_served_size(scenario: Scenario, run_id: str, options: dict[str, Any]) -> None:
    """WireError when the world cannot serve the scenario to its agents: its reply would exceed
    what a joiner accepts, or its optimiser needs every robot in one process (checked at start,
    before any process waits for it)."""
    if scenario.mpc.optimizer in IN_PROCESS_ONLY:
        raise WireError(
            f"mpc.optimizer = {scenario.mpc.optimizer!r} solves one joint problem over every "
            "robot: it runs in one process only (--transport inproc)"
        )
    size = len(encode_scenario(scenario, run_id, options))
    if size > MAX_SCENARIO_BYTES:
        raise WireError(
            f"the scenario encodes to {size:,} bytes, over the {MAX_SCENARIO_BYTES:,}-byte cap of "
            "the world's scenario reply (fewer waypoints, robots or formation phases)"
        )


def decode_served_run(payload: Payload, *, run_id: str) -> ServedRun:
    msg = open_map(
        payload,
        "scenario",
        ("sender", "run_id", "scenario"),
        MAX_SCENARIO_BYTES,
        optional=("options", "running"),
    )
    check_sender(msg, WORLD)
    if msg["run_id"] != run_id:
        raise WireError(f"run_id: expected {run_id!r}, got {msg['run_id']!r}")
    if not isinstance(msg["scenario"], str):
        raise WireError("scenario: must be a JSON string")
    if ("options" in msg) != ("running" in msg):
        raise WireError("scenario: options and running come together")
    try:
        scenario = scenario_from_json(msg["scenario"])
    except (ScenarioError, ValueError) as exc:
        raise WireError(f"scenario: {exc}") from None
    if "options" not in msg:
        return ServedRun(scenario, None, False)
    if type(msg["options"]) is not dict:
        raise WireError("options: must be a map")
    return ServedRun(scenario, msg["options"], read_bool(msg, "running"))


def decode_scenario(payload: Payload, *, run_id: str) -> Scenario:
    return decode_served_run(payload, run_id=run_id).scenario
