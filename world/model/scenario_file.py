"""Scenario files: TOML (or JSON, or plain data) read, validated and built into a Scenario.

Every key of a scenario file is optional and defaults to the paper's scenario (Section IV).
A bad file raises ScenarioError naming the key and the value; nothing here asserts on user input.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from world.model.reference import CircleReference, Reference, WaypointReference
from world.model.scenario import (
    CONFIG_TABLES,
    PAPER_FORMATION,
    PAPER_INITIAL,
    PAPER_REFERENCE,
    FormationPhase,
    Scenario,
    ScenarioError,
    check_ccpso,
    check_faults,
    check_model,
    check_mpc,
    check_positive,
    check_resources,
    check_robot_count,
    check_run,
    complete_neighbors,
    ring_neighbors,
)

_TABLES = ("run", "model", "mpc", "ccpso", "robots", "reference", "formation", "faults")


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a TOML scenario file."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ScenarioError(f"cannot read scenario file {str(path)!r}: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise ScenarioError(f"{path}: not a text file (not UTF-8)") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    try:
        return scenario_from_dict(data)
    except ScenarioError as exc:
        raise ScenarioError(f"{path}: {exc}") from None


def scenario_from_json(text: str) -> Scenario:
    try:
        data = json.loads(text)
    except (ValueError, RecursionError) as exc:  # JSONDecodeError is a ValueError
        raise ScenarioError(f"not valid JSON: {type(exc).__name__}") from None
    return scenario_from_dict(data)


def scenario_from_dict(data: Mapping[str, Any]) -> Scenario:
    """Validate plain data in the TOML file's shape and build a Scenario."""
    if not isinstance(data, Mapping):
        raise ScenarioError(f"a scenario must be a table of tables, got {type(data).__name__}")
    _no_unknown(data, _TABLES, "")
    configs = {
        name: _dataclass_from(cls, _table(data, name), name) for name, cls in CONFIG_TABLES.items()
    }
    run, model, mpc = configs["run"], configs["model"], configs["mpc"]
    ccpso, faults = configs["ccpso"], configs["faults"]
    check_run(run)
    check_model(model)
    check_mpc(mpc)
    check_ccpso(ccpso)
    check_faults(faults)
    if mpc.sqp_exchanges > ccpso.generations:  # exchanges are numbered like generations
        raise ScenarioError(
            f"mpc.sqp_exchanges: at most ccpso.generations = {ccpso.generations}, "
            f"got {mpc.sqp_exchanges!r}"
        )

    robots = _table(data, "robots")
    _no_unknown(robots, ("initial", "leaders", "neighbors"), "robots.")
    initial = _rows(robots.get("initial", PAPER_INITIAL), 3, "robots.initial")
    count = len(initial)
    check_robot_count(count)
    default_leaders = (1, 4) if count == len(PAPER_INITIAL) else (0,)
    leaders = _indices(robots.get("leaders", list(default_leaders)), count, "robots.leaders")
    if not leaders:
        raise ScenarioError("robots.leaders: needs at least one leader (mu = 1), got []")
    neighbors = _neighbors(robots.get("neighbors", "ring"), count)
    _check_reachable(neighbors, leaders)

    reference = _reference(_table(data, "reference"))
    default_formation = (
        [{"start_s": p.start_s, "offsets": p.offsets} for p in PAPER_FORMATION]
        if count == len(PAPER_INITIAL)
        else [{"start_s": 0.0, "offsets": polygon_offsets(count)}]
    )
    formation = _formation(data.get("formation", default_formation), count)
    scenario = Scenario(
        run=run,
        model=model,
        mpc=mpc,
        ccpso=ccpso,
        initial=initial,
        leaders=leaders,
        neighbors=neighbors,
        reference=reference,
        formation=formation,
        faults=faults,
    )
    check_resources(scenario)
    return scenario


def default_scenario(robot_count: int = 5) -> Scenario:
    """The paper's scenario for 5 robots; for other counts a regular polygon on the paper's path.

    Robots start on a line 3 m below the start, heading up; every fifth robot (at least one) is
    a leader; the graph is a ring.
    """
    if robot_count == len(PAPER_INITIAL):
        return Scenario()
    check_robot_count(robot_count, "--robots")
    spacing = 0.25
    initial = [
        [(j - (robot_count - 1) / 2) * spacing, -3.0, math.pi / 2] for j in range(robot_count)
    ]
    leaders = list(range(0, robot_count, 5))
    return scenario_from_dict(
        {
            "robots": {"initial": initial, "leaders": leaders},
            "formation": [{"start_s": 0.0, "offsets": polygon_offsets(robot_count)}],
        }
    )


def polygon_offsets(count: int) -> list[list[float]]:
    """Regular count-gon centred at the origin, vertices 0.1 m * count / pi apart-ish."""
    if count == 1:
        return [[0.0, 0.0]]
    radius_m = max(0.5, 0.3 * count / (2 * math.pi))
    angles = 2 * math.pi * np.arange(count) / count
    pts = np.stack([radius_m * np.cos(angles), radius_m * np.sin(angles)], axis=-1)
    pts -= pts.mean(axis=0)
    return pts.tolist()


def with_overrides(
    scenario: Scenario,
    *,
    seed: int | None = None,
    duration_s: float | None = None,
    repair: bool | None = None,
    optimizer: str | None = None,
    settings: Sequence[str] = (),
) -> Scenario:
    """Command-line overrides, validated like the file; settings: "table.key=VALUE" strings,
    VALUE in TOML (e.g. ccpso.polish_generations=0, mpc.nash_gap=true), applied last."""
    data = scenario.to_dict()
    for setting in settings:
        _apply_setting(data, setting)
    if seed is not None:
        data["run"]["seed"] = seed
    if duration_s is not None:
        data["run"]["duration_s"] = duration_s
    if repair is not None:
        data["ccpso"]["repair"] = repair
    if optimizer is not None:
        data["mpc"]["optimizer"] = optimizer
    return scenario_from_dict(data)


def _apply_setting(data: dict[str, Any], setting: str) -> None:
    dotted, sep, text = setting.partition("=")
    table, dot, key = dotted.strip().partition(".")
    if not sep or not dot or table not in CONFIG_TABLES or not key:
        known = ", ".join(CONFIG_TABLES)
        raise ScenarioError(
            f"--set {setting}: give table.key=VALUE with a table of {known}, "
            "e.g. --set ccpso.polish_generations=0"
        )
    try:
        value = tomllib.loads(f"value = {text.strip()}")["value"]
    except tomllib.TOMLDecodeError:
        raise ScenarioError(
            f"--set {setting}: {text.strip()!r} is not a TOML value (a number, true, false, "
            '"text" or [a, list])'
        ) from None
    data.setdefault(table, {})[key.strip()] = value


def _table(data: Mapping[str, Any], key: str) -> Mapping[str, Any]:
    value = data.get(key, {})
    if key == "formation":
        return value
    if not isinstance(value, Mapping):
        raise ScenarioError(f"[{key}]: must be a table, got {value!r}")
    return value


def _no_unknown(data: Mapping[str, Any], known: Sequence[str], prefix: str) -> None:
    for key in data:
        if key not in known:
            raise ScenarioError(f"{prefix}{key}: unknown key (known: {', '.join(known)})")


def _dataclass_from(cls: type, table: Mapping[str, Any], name: str) -> Any:
    fields = {f.name: f for f in dataclasses.fields(cls)}
    _no_unknown(table, tuple(fields), f"{name}.")
    defaults = cls()
    values = {}
    for key, value in table.items():
        default = getattr(defaults, key)
        values[key] = _coerce(value, default, f"{name}.{key}")
    return cls(**values)


def _coerce(value: Any, default: Any, key: str) -> Any:
    """Check value against the type of the default; ints are accepted for floats."""
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ScenarioError(f"{key}: must be true or false, got {value!r}")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f"{key}: must be an integer, got {value!r}")
        return value
    if isinstance(default, float):
        return _number(value, key)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ScenarioError(f"{key}: must be a string, got {value!r}")
        return value
    if isinstance(default, tuple):
        if not isinstance(value, (list, tuple)) or len(value) != len(default):
            raise ScenarioError(f"{key}: must be a list of {len(default)} numbers, got {value!r}")
        return tuple(_number(v, key) for v in value)
    raise TypeError(f"no coercion for {key}")  # an invariant of this module, not user input


# No scenario number is larger; squared and weighted in the costs it stays far from overflow.
MAX_MAGNITUDE = 1e9


def _number(value: Any, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(f"{key}: must be a number, got {value!r}")
    try:
        number = float(value)
    except OverflowError:
        raise ScenarioError(
            f"{key}: must be finite, got an integer of {len(str(value))} digits"
        ) from None
    if not math.isfinite(number):
        raise ScenarioError(f"{key}: must be finite, got {value!r}")
    if abs(number) > MAX_MAGNITUDE:
        raise ScenarioError(f"{key}: must be within ±{MAX_MAGNITUDE:g}, got {value!r}")
    return number


def _rows(value: Any, width: int, key: str) -> tuple[tuple[float, ...], ...]:
    if not isinstance(value, (list, tuple)):
        raise ScenarioError(f"{key}: must be a list of [{width} numbers] rows, got {value!r}")
    rows = []
    for i, row in enumerate(value):
        if not isinstance(row, (list, tuple)) or len(row) != width:
            raise ScenarioError(f"{key}[{i}]: must be a list of {width} numbers, got {row!r}")
        rows.append(tuple(_number(v, f"{key}[{i}]") for v in row))
    return tuple(rows)


def _indices(value: Any, count: int, key: str) -> tuple[int, ...]:
    if not isinstance(value, (list, tuple)):
        raise ScenarioError(f"{key}: must be a list of robot indices, got {value!r}")
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v < count:
            raise ScenarioError(f"{key}: {v!r} is not a robot index (0-based, fewer than {count})")
        out.append(v)
    if len(set(out)) != len(out):
        raise ScenarioError(f"{key}: repeated index in {value!r}")
    return tuple(sorted(out))


def _neighbors(value: Any, count: int) -> tuple[tuple[int, ...], ...]:
    key = "robots.neighbors"
    if value == "ring":
        return ring_neighbors(count)
    if value == "complete":
        return complete_neighbors(count)
    if isinstance(value, str) or not isinstance(value, (list, tuple)):
        raise ScenarioError(f'{key}: must be "ring", "complete" or adjacency lists, got {value!r}')
    if len(value) != count:
        raise ScenarioError(f"{key}: needs one list per robot ({count}), got {len(value)} lists")
    lists = []
    for j, nbrs in enumerate(value):
        idx = _indices(nbrs, count, f"{key}[{j}]")
        if j in idx:
            raise ScenarioError(
                f"{key}[{j}]: a robot cannot be its own neighbour, got {list(nbrs)!r}"
            )
        lists.append(idx)
    return tuple(lists)


def _check_reachable(neighbors: tuple[tuple[int, ...], ...], leaders: tuple[int, ...]) -> None:
    """Every robot must have mu = 1 or a path (along whom it listens to) to a robot that has."""
    count = len(neighbors)
    # Robot j listens to its neighbours; information flows i -> j for i in N_j.
    informed = set(leaders)
    changed = True
    while changed:
        changed = False
        for j in range(count):
            if j not in informed and any(i in informed for i in neighbors[j]):
                informed.add(j)
                changed = True
    missing = sorted(set(range(count)) - informed)
    if missing:
        raise ScenarioError(
            f"robots.neighbors: robots {missing} have no path to a leader "
            f"(robots.leaders = {list(leaders)})"
        )


def _reference(table: Mapping[str, Any]) -> Reference:
    if not table:
        return PAPER_REFERENCE
    kind = table.get("kind", "waypoints")
    if kind == "waypoints":
        _no_unknown(table, ("kind", "points"), "reference.")
        points = _rows(table.get("points", PAPER_REFERENCE.points), 3, "reference.points")
        if len(points) < 2:
            raise ScenarioError(f"reference.points: needs at least 2 points, got {len(points)}")
        times = [p[0] for p in points]
        if any(b <= a for a, b in itertools.pairwise(times)):
            raise ScenarioError(f"reference.points: times must increase strictly, got {times!r}")
        return WaypointReference(points)
    if kind == "circle":
        _no_unknown(table, ("kind", "center", "radius_m", "omega_radps", "phase_rad"), "reference.")
        center = table.get("center", [0.0, 0.0])
        if not isinstance(center, (list, tuple)) or len(center) != 2:
            raise ScenarioError(f"reference.center: must be [x, y], got {center!r}")
        radius = _number(table.get("radius_m", 2.0), "reference.radius_m")
        check_positive(radius, "reference.radius_m")
        omega = _number(table.get("omega_radps", 0.05), "reference.omega_radps")
        if omega == 0:
            raise ScenarioError("reference.omega_radps: must be non-zero, got 0")
        phase = _number(table.get("phase_rad", 0.0), "reference.phase_rad")
        return CircleReference(
            (_number(center[0], "reference.center"), _number(center[1], "reference.center")),
            radius,
            omega,
            phase,
        )
    raise ScenarioError(f'reference.kind: must be "waypoints" or "circle", got {kind!r}')


def _formation(value: Any, count: int) -> tuple[FormationPhase, ...]:
    if not isinstance(value, (list, tuple)) or not value:
        raise ScenarioError(f"formation: must be one or more [[formation]] tables, got {value!r}")
    phases = []
    for i, table in enumerate(value):
        key = f"formation[{i}]"
        if not isinstance(table, Mapping):
            raise ScenarioError(f"{key}: must be a table, got {table!r}")
        _no_unknown(table, ("start_s", "offsets"), f"{key}.")
        start = _number(table.get("start_s", 0.0), f"{key}.start_s")
        offsets = _rows(table.get("offsets", []), 2, f"{key}.offsets")
        if len(offsets) != count:
            raise ScenarioError(
                f"{key}.offsets: needs one offset per robot ({count}), got {len(offsets)}"
            )
        centre = np.asarray(offsets).sum(axis=0)
        if np.abs(centre).max() > 1e-3:
            raise ScenarioError(
                f"{key}.offsets: must sum to zero (pattern centred), "
                f"got sum {centre.round(6).tolist()}"
            )
        phases.append(FormationPhase(start, offsets))
    starts = [p.start_s for p in phases]
    if starts[0] != 0.0:
        raise ScenarioError(
            f"formation[0].start_s: the first pattern must start at 0, got {starts[0]!r}"
        )
    if any(b <= a for a, b in itertools.pairwise(starts)):
        raise ScenarioError(f"formation: start_s must increase strictly, got {starts!r}")
    return tuple(phases)
