"""Scenarios: frozen dataclasses, the paper's default, TOML loading and validation.

Every key of a scenario file is optional and defaults to the paper's scenario (Section IV).
A bad file raises ScenarioError naming the key and the value; nothing here asserts on user input.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import json
import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from world.model.reference import CircleReference, Reference, WaypointReference

PAPER_SCENARIO_FILE = Path(__file__).parents[1] / "scenarios" / "paper.toml"


def _read_only(*arrays: np.ndarray) -> Any:
    for array in arrays:
        array.setflags(write=False)
    return arrays


class ScenarioError(ValueError):
    """A scenario that cannot be run; the message names the key and the value."""


@dataclass(frozen=True)
class RunConfig:
    seed: int = 0
    duration_s: float = 100.0
    dt_s: float = 0.2


@dataclass(frozen=True)
class ModelConfig:
    v_max_mps: float = 0.5
    omega_max_radps: float = math.pi / 2
    plant: str = "exact"


@dataclass(frozen=True)
class MpcConfig:
    horizon_steps: int = 10
    q: tuple[float, float, float] = (0.1, 0.1, 0.001)
    r: tuple[float, float] = (0.0, 0.0)
    optimizer: str = "ccpso"


@dataclass(frozen=True)
class CcpsoConfig:
    particles: int = 50
    generations: int = 100
    w_max: float = 0.9
    w_min: float = 0.4
    c1: float = 2.0
    c2: float = 2.0
    repair: bool = True
    warm_start: bool = True
    # |velocity| <= velocity_clamp * (box width) per dimension; the paper gives none.
    velocity_clamp: float = 0.1
    # Re-evaluate personal and global bests against the neighbours' current bests each generation.
    reevaluate_bests: bool = True
    # A plan whose terminal point is this close to X_jd counts as meeting e_jy = 0 (SPEC's
    # degenerate case: there the heading towards X_jd is ill-defined).
    at_target_m: float = 0.01


@dataclass(frozen=True)
class FormationPhase:
    start_s: float
    offsets: tuple[tuple[float, float], ...]


@dataclass(frozen=True)
class FaultConfig:
    """Seeded message faults, applied by the transport to best-particle messages."""

    drop_best_fraction: float = 0.0
    delay_best_fraction: float = 0.0
    delay_s: float = 0.0


PAPER_INITIAL = (
    (-0.5, -3.0, 0.0),
    (0.0, -3.0, math.pi / 2),
    (0.5, -3.0, math.pi / 2),
    (-0.25, -3.0, math.pi / 2),
    (0.25, -3.0, math.pi / 2),
)
PAPER_FORMATION = (
    FormationPhase(
        0.0,
        ((0.5, 0.0), (0.1545, 0.4755), (-0.4045, 0.2939), (-0.4045, -0.2939), (0.1545, -0.4755)),
    ),
    FormationPhase(50.0, ((0.0, 0.0), (0.0, 0.4), (0.0, 0.8), (0.0, -0.8), (0.0, -0.4))),
)
PAPER_REFERENCE = WaypointReference(((0.0, 0.0, 0.0), (50.0, 5.0, 0.0), (100.0, 5.0, 5.0)))


def ring_neighbors(count: int) -> tuple[tuple[int, ...], ...]:
    """Ring graph j-1, j+1 (sorted, without repeats for 2 robots, empty for 1)."""
    return tuple(tuple(sorted({(j - 1) % count, (j + 1) % count} - {j})) for j in range(count))


def complete_neighbors(count: int) -> tuple[tuple[int, ...], ...]:
    return tuple(tuple(i for i in range(count) if i != j) for j in range(count))


@dataclass(frozen=True)
class Scenario:
    run: RunConfig = field(default_factory=RunConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    mpc: MpcConfig = field(default_factory=MpcConfig)
    ccpso: CcpsoConfig = field(default_factory=CcpsoConfig)
    initial: tuple[tuple[float, float, float], ...] = PAPER_INITIAL
    leaders: tuple[int, ...] = (1, 4)
    neighbors: tuple[tuple[int, ...], ...] = ring_neighbors(5)
    reference: Reference = PAPER_REFERENCE
    formation: tuple[FormationPhase, ...] = PAPER_FORMATION
    faults: FaultConfig = field(default_factory=FaultConfig)

    @property
    def robot_count(self) -> int:
        return len(self.initial)

    @property
    def step_count(self) -> int:
        """K: control steps in the run."""
        return round(self.run.duration_s / self.run.dt_s)

    @property
    def mu(self) -> np.ndarray:
        """(M,) 1.0 for robots that see the reference, else 0.0."""
        mu = np.zeros(self.robot_count)
        mu[list(self.leaders)] = 1.0
        return mu

    def neighbor_table(self) -> tuple[np.ndarray, np.ndarray]:
        """Padded neighbour lists: index (M, K) int and weight (M, K) in {0, 1}, K = max degree.

        Built once per scenario (every control step asks for it); the arrays are read-only.
        """
        return self._neighbor_table

    def offsets_at(self, t_s: np.ndarray) -> np.ndarray:
        """Formation offsets in force at each time: (T,) -> (T, M, 2)."""
        starts, table = self._formation_table
        phase = np.clip(np.searchsorted(starts, np.asarray(t_s), side="right") - 1, 0, None)
        return table[phase]

    @functools.cached_property
    def _neighbor_table(self) -> tuple[np.ndarray, np.ndarray]:
        width = max(1, max(len(n) for n in self.neighbors))
        index = np.zeros((self.robot_count, width), dtype=np.intp)
        weight = np.zeros((self.robot_count, width))
        for j, nbrs in enumerate(self.neighbors):
            index[j, : len(nbrs)] = nbrs
            weight[j, : len(nbrs)] = 1.0
        return _read_only(index, weight)

    @functools.cached_property
    def _formation_table(self) -> tuple[np.ndarray, np.ndarray]:
        """Each phase's start time (P,) and offsets (P, M, 2)."""
        starts = np.array([p.start_s for p in self.formation])
        table = np.array([p.offsets for p in self.formation], dtype=float)
        return _read_only(starts, table)

    def horizon_times(self, k: int) -> np.ndarray:
        """(N + 1,) t_k + m dt for m = 0..N."""
        dt = self.run.dt_s
        return (k + np.arange(self.mpc.horizon_steps + 1)) * dt

    def to_dict(self) -> dict[str, Any]:
        """The fully resolved scenario as plain data, in the TOML file's shape."""
        ref = self.reference
        if isinstance(ref, WaypointReference):
            reference: dict[str, Any] = {
                "kind": "waypoints",
                "points": [list(p) for p in ref.points],
            }
        else:
            reference = {
                "kind": "circle",
                "center": list(ref.center),
                "radius_m": ref.radius_m,
                "omega_radps": ref.omega_radps,
                "phase_rad": ref.phase_rad,
            }
        return {
            "run": dataclasses.asdict(self.run),
            "model": dataclasses.asdict(self.model),
            "mpc": _lists(dataclasses.asdict(self.mpc)),
            "ccpso": dataclasses.asdict(self.ccpso),
            "robots": {
                "initial": [list(x) for x in self.initial],
                "leaders": list(self.leaders),
                "neighbors": [list(n) for n in self.neighbors],
            },
            "reference": reference,
            "formation": [
                {"start_s": p.start_s, "offsets": [list(o) for o in p.offsets]}
                for p in self.formation
            ],
            "faults": dataclasses.asdict(self.faults),
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)


def _lists(d: dict[str, Any]) -> dict[str, Any]:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


# ---------------------------------------------------------------------------------------------
# Building a scenario from plain data (TOML, JSON, overrides)

# Upper bounds that keep the arrays a run allocates within memory: a run's steps, and the
# particles, generations and horizon steps of a robot.
MAX_STEPS = 1_000_000
MAX_COUNT = 100_000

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
    run = _dataclass_from(RunConfig, _table(data, "run"), "run")
    model = _dataclass_from(ModelConfig, _table(data, "model"), "model")
    mpc = _dataclass_from(MpcConfig, _table(data, "mpc"), "mpc")
    ccpso = _dataclass_from(CcpsoConfig, _table(data, "ccpso"), "ccpso")
    faults = _dataclass_from(FaultConfig, _table(data, "faults"), "faults")
    _check_run(run)
    _check_model(model)
    _check_mpc(mpc)
    _check_ccpso(ccpso)
    _check_faults(faults)

    robots = _table(data, "robots")
    _no_unknown(robots, ("initial", "leaders", "neighbors"), "robots.")
    initial = _rows(robots.get("initial", PAPER_INITIAL), 3, "robots.initial")
    if len(initial) == 0:
        raise ScenarioError("robots.initial: needs at least one robot, got []")
    count = len(initial)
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
    return Scenario(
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


def default_scenario(robot_count: int = 5) -> Scenario:
    """The paper's scenario for 5 robots; for other counts a regular polygon on the paper's path.

    Robots start on a line 3 m below the start, heading up; every fifth robot (at least one) is
    a leader; the graph is a ring.
    """
    if robot_count == len(PAPER_INITIAL):
        return Scenario()
    if robot_count < 1:
        raise ScenarioError(f"--robots: needs at least 1 robot, got {robot_count}")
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
) -> Scenario:
    """Command-line overrides, validated like the file."""
    data = scenario.to_dict()
    if seed is not None:
        data["run"]["seed"] = seed
    if duration_s is not None:
        data["run"]["duration_s"] = duration_s
    if repair is not None:
        data["ccpso"]["repair"] = repair
    if optimizer is not None:
        data["mpc"]["optimizer"] = optimizer
    return scenario_from_dict(data)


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
    return number


def _positive(value: float, key: str) -> None:
    if not value > 0:
        raise ScenarioError(f"{key}: must be > 0, got {value!r}")


def _check_run(run: RunConfig) -> None:
    if run.seed < 0:
        raise ScenarioError(f"run.seed: must be >= 0, got {run.seed!r}")
    _positive(run.dt_s, "run.dt_s")
    _positive(run.duration_s, "run.duration_s")
    steps = run.duration_s / run.dt_s
    if not steps <= MAX_STEPS:
        raise ScenarioError(
            f"run.duration_s: at most {MAX_STEPS} steps of dt_s = {run.dt_s}, "
            f"got {run.duration_s!r} s"
        )
    if abs(steps - round(steps)) > 1e-9 * max(1.0, steps):
        raise ScenarioError(
            f"run.duration_s: must be a whole number of steps of dt_s = {run.dt_s}, "
            f"got {run.duration_s!r}"
        )


def _check_model(model: ModelConfig) -> None:
    _positive(model.v_max_mps, "model.v_max_mps")
    _positive(model.omega_max_radps, "model.omega_max_radps")
    if model.plant not in ("exact", "euler"):
        raise ScenarioError(f'model.plant: must be "exact" or "euler", got {model.plant!r}')


def _check_mpc(mpc: MpcConfig) -> None:
    if mpc.horizon_steps < 1:
        raise ScenarioError(f"mpc.horizon_steps: must be >= 1, got {mpc.horizon_steps!r}")
    if mpc.horizon_steps > MAX_COUNT:
        raise ScenarioError(f"mpc.horizon_steps: at most {MAX_COUNT}, got {mpc.horizon_steps!r}")
    if not all(q > 0 for q in mpc.q):
        raise ScenarioError(f"mpc.q: every weight must be > 0, got {list(mpc.q)!r}")
    if not all(r >= 0 for r in mpc.r):
        raise ScenarioError(f"mpc.r: every weight must be >= 0, got {list(mpc.r)!r}")
    if mpc.optimizer not in ("ccpso", "sqp"):
        raise ScenarioError(f'mpc.optimizer: must be "ccpso" or "sqp", got {mpc.optimizer!r}')


def _check_ccpso(c: CcpsoConfig) -> None:
    if c.particles < 1:
        raise ScenarioError(f"ccpso.particles: must be >= 1, got {c.particles!r}")
    if c.particles > MAX_COUNT:
        raise ScenarioError(f"ccpso.particles: at most {MAX_COUNT}, got {c.particles!r}")
    if c.generations < 1:
        raise ScenarioError(f"ccpso.generations: must be >= 1, got {c.generations!r}")
    if c.generations > MAX_COUNT:
        raise ScenarioError(f"ccpso.generations: at most {MAX_COUNT}, got {c.generations!r}")
    if c.w_min < 0 or c.w_max < 0:
        raise ScenarioError(f"ccpso.w_min, w_max: must be >= 0, got {c.w_min!r}, {c.w_max!r}")
    if c.w_min > c.w_max:
        raise ScenarioError(f"ccpso.w_min: must be <= w_max = {c.w_max!r}, got {c.w_min!r}")
    if c.c1 < 0 or c.c2 < 0:
        raise ScenarioError(f"ccpso.c1, c2: must be >= 0, got {c.c1!r}, {c.c2!r}")
    if c.at_target_m < 0:
        raise ScenarioError(f"ccpso.at_target_m: must be >= 0, got {c.at_target_m!r}")
    if not 0 < c.velocity_clamp <= 1:
        raise ScenarioError(f"ccpso.velocity_clamp: must be in (0, 1], got {c.velocity_clamp!r}")


def check_faults(f: FaultConfig) -> None:
    """A ScenarioError naming the key if the fault fractions or the delay are impossible."""
    _check_faults(f)


def _check_faults(f: FaultConfig) -> None:
    for key in ("drop_best_fraction", "delay_best_fraction"):
        value = getattr(f, key)
        if not 0 <= value <= 1:
            raise ScenarioError(f"faults.{key}: must be in [0, 1], got {value!r}")
    if f.delay_s < 0:
        raise ScenarioError(f"faults.delay_s: must be >= 0, got {f.delay_s!r}")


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
        _positive(radius, "reference.radius_m")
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
