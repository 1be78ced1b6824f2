"""Scenarios: frozen dataclasses, the paper's default, TOML loading and validation.

Every key of a scenario file is optional and defaults to the paper's scenario (Section IV).
A bad file raises ScenarioError naming the key and the value; nothing here asserts on user input.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from world.model.reference import Reference, WaypointReference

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
    nash_gap: bool = False
    sqp_exchanges: int = 1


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
    velocity_clamp: float = 0.1
    reevaluate_bests: bool = True
    at_target_m: float = 0.01
    polish_generations: int = 10
    polish_iterations: int = 20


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


# The scenario file's tables that are config dataclasses (the others: robots, reference,
# formation).
CONFIG_TABLES: dict[str, type] = {
    "run": RunConfig,
    "model": ModelConfig,
    "mpc": MpcConfig,
    "ccpso": CcpsoConfig,
    "faults": FaultConfig,
}
# What each key means and keeps to; docs/reference/scenario.md is generated from this table
# and the dataclasses' defaults (python -m scripts.docs), and a test checks that every field
# has a line here.
KEY_DOCS: dict[str, str] = {
    "run.seed": "seeds every robot's random stream; >= 0",
    "run.duration_s": "simulated time; > 0, a whole number of steps of `dt_s`, at most "
    "1,000,000 steps",
    "run.dt_s": "control period (5 Hz); > 0",
    "model.v_max_mps": "speed bound V_max (speeds in [0, V_max]); > 0",
    "model.omega_max_radps": "turn-rate bound Omega_max; > 0",
    "model.plant": 'the world\'s integration of the unicycle: `"exact"` (arcs) or `"euler"` (the '
    "agents' prediction model)",
    "mpc.horizon_steps": "N (T = N dt); 1 to 100,000",
    "mpc.q": "Q weights of e_j = [e_x, e_y, e_theta]; each > 0",
    "mpc.r": "R weights of the input [v, omega]; each >= 0 (the paper gives none)",
    "mpc.optimizer": '`"ccpso"` (the paper\'s), `"sqp"` (the SLSQP baseline), `"central"` '
    '(the joint optimum with e_jy(t_k + T) = 0 for every robot; in one process), `"central-free"` '
    '(without it), `"exact"` or `"exact-1"` (each robot\'s exact best response, two or one '
    "exchanges a step); the last four need `pip install -e '.[optimum]'` (CasADi)",
    "mpc.sqp_exchanges": "SQP-MPC: Jacobi rounds per step, each robot solving against the "
    "neighbours' answers of the round before; 1 is the paper's baseline; 1 to 100",
    "mpc.nash_gap": "each robot also computes its Nash gap every step (the record's "
    "`nash_gap`; about 1 ms per robot-step here)",
    "ccpso.particles": "swarm size; 1 to 100,000",
    "ccpso.generations": "L, generations per step; 1 to 100,000",
    "ccpso.w_max": "inertia weight at the first generation (17); >= w_min",
    "ccpso.w_min": "inertia weight at the last generation; >= 0",
    "ccpso.c1": "cognitive acceleration coefficient (9); >= 0",
    "ccpso.c2": "social acceleration coefficient (9); >= 0",
    "ccpso.repair": "the repair (13)-(16) of every particle; `--no-repair` sets it false",
    "ccpso.warm_start": "particle 0 is the shifted previous plan ([decisions](../decisions.md"
    "#warm-start-on))",
    "ccpso.velocity_clamp": "|particle velocity| <= this x box width per input; in (0, 1] (the "
    "paper gives none; [decisions](../decisions.md#velocity-clamp-01-of-the-box-width))",
    "ccpso.reevaluate_bests": "re-cost the personal and global bests against the neighbours' "
    "current bests each generation ([decisions](../decisions.md#re-evaluating-stale-bests-on))",
    "ccpso.at_target_m": "a terminal point this close to X_jd meets e_jy = 0 (there the heading "
    "towards X_jd is ill-defined); >= 0 ([decisions](../decisions.md#at-target-tolerance-1-cm))",
    "ccpso.polish_generations": "after each of the last this many generations, each robot polishes "
    "its global best (Gauss-Newton SQP on its own problem (6), then the repair) before sending it; "
    "all of them if there are fewer; 0 is the paper's CCPSO "
    "([decisions](../decisions.md#a-local-polish-of-the-global-best))",
    "ccpso.polish_iterations": "at most this many iterations per polish; 1 to 1,000",
    "faults.drop_best_fraction": "seeded fraction of best messages dropped; in [0, 1]",
    "faults.delay_best_fraction": "seeded fraction of best messages delayed; in [0, 1]",
    "faults.delay_s": "their delay; 0 to 3600 s",
    "robots.initial": "[[x, y, theta], ...], one row per robot (M >= 1)",
    "robots.leaders": "0-based robots with mu = 1 (they see the reference); at least one, no "
    "repeats",
    "robots.neighbors": '`"ring"`, `"complete"` or one 0-based adjacency list per robot (no '
    "self-loops); every robot a leader or reaching one",
    "reference.kind": '`"waypoints"` or `"circle"`',
    "reference.points": "waypoints: [[t_s, x_m, y_m], ...], at least 2, times strictly "
    "increasing; piecewise linear in time",
    "reference.center, radius_m, omega_radps, phase_rad": "circle: centre, radius > 0, "
    "angular speed != 0, phase",
    "[[formation]] start_s, offsets": "one table per pattern, the first at 0 s, starts "
    "strictly increasing; one [px, py] per robot, summing to zero",
}
# The defaults of the keys outside the config dataclasses, in words.
OTHER_KEY_DEFAULTS: dict[str, str] = {
    "robots.initial": "the paper's five poses",
    "robots.leaders": "[1, 4] for 5 robots, else [0]",
    "robots.neighbors": '`"ring"`',
    "reference.kind": '`"waypoints"`',
    "reference.points": "[[0, 0, 0], [50, 5, 0], [100, 5, 5]]",
    "reference.center, radius_m, omega_radps, phase_rad": "[0, 0], 2.0, 0.05, 0.0",
    "[[formation]] start_s, offsets": "the paper's pentagon at 0 s, a column at 50 s (5 "
    "robots); a regular polygon otherwise",
}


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
# What a runnable scenario keeps to

# Upper bounds that keep the arrays a run allocates within memory: a run's steps, and the
# particles, generations and horizon steps of a robot.
# The optimisers a scenario may name (agents.mpc.solver.SOLVERS runs them): the paper's CCPSO,
# the SQP baseline, the centralised optimum (in one process; "-free": no terminal constraint)
# and the exact distributed reference (IPOPT best responses, two exchanges a step, or one).
OPTIMIZERS = ("ccpso", "sqp", "central", "central-free", "exact", "exact-1")
IN_PROCESS_ONLY = ("central", "central-free")
MAX_STEPS = 1_000_000
MAX_COUNT = 100_000
MAX_ROBOTS = 1_000
# A best delayed longer than this is as good as dropped, and the timer must stay in range.
MAX_DELAY_S = 3600.0
# A run may use at most this share of the machine's memory, by check_resources' estimate.
MEMORY_SHARE = 0.5


def check_robot_count(count: int, key: str = "robots.initial") -> None:
    if not 1 <= count <= MAX_ROBOTS:
        raise ScenarioError(f"{key}: needs 1 to {MAX_ROBOTS} robots, got {count}")


def memory_estimate_bytes(scenario: Scenario) -> int:
    """What a run allocates at most, roughly: the record's per-step arrays (a cost per
    generation, a plan, states and a few fields per robot-step) and every robot's swarm (about
    ten arrays of particles x horizon, with their rollouts)."""
    steps, robots = scenario.step_count, scenario.robot_count
    n, c = scenario.mpc.horizon_steps, scenario.ccpso
    record = steps * robots * (c.generations + 2 * n + 32)
    swarms = robots * c.particles * (12 * 2 * n + 15 * (n + 1))
    return 8 * (record + swarms)


def check_resources(scenario: Scenario) -> None:
    """A ScenarioError when the run would need more than MEMORY_SHARE of this machine's memory."""
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # not a POSIX system: no estimate to check
        return
    need = memory_estimate_bytes(scenario)
    if need > MEMORY_SHARE * total:
        c = scenario.ccpso
        raise ScenarioError(
            f"the run needs about {need / 2**30:.1f} GiB ({scenario.robot_count} robots, "
            f"{scenario.step_count} steps, {c.particles} particles, {c.generations} generations, "
            f"horizon {scenario.mpc.horizon_steps}), more than {MEMORY_SHARE:.0%} of this "
            f"machine's {total / 2**30:.1f} GiB"
        )


def check_positive(value: float, key: str) -> None:
    if not value > 0:
        raise ScenarioError(f"{key}: must be > 0, got {value!r}")


def check_run(run: RunConfig) -> None:
    if run.seed < 0:
        raise ScenarioError(f"run.seed: must be >= 0, got {run.seed!r}")
    check_positive(run.dt_s, "run.dt_s")
    check_positive(run.duration_s, "run.duration_s")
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


def check_model(model: ModelConfig) -> None:
    check_positive(model.v_max_mps, "model.v_max_mps")
    check_positive(model.omega_max_radps, "model.omega_max_radps")
    if model.plant not in ("exact", "euler"):
        raise ScenarioError(f'model.plant: must be "exact" or "euler", got {model.plant!r}')


def check_count(value: int, key: str) -> None:
    """A count of particles, generations or horizon steps: at least 1, at most MAX_COUNT."""
    if value < 1:
        raise ScenarioError(f"{key}: must be >= 1, got {value!r}")
    if value > MAX_COUNT:
        raise ScenarioError(f"{key}: at most {MAX_COUNT}, got {value!r}")


def check_mpc(mpc: MpcConfig) -> None:
    check_count(mpc.horizon_steps, "mpc.horizon_steps")
    if not 1 <= mpc.sqp_exchanges <= 100:
        raise ScenarioError(f"mpc.sqp_exchanges: must be in [1, 100], got {mpc.sqp_exchanges!r}")
    if not all(q > 0 for q in mpc.q):
        raise ScenarioError(f"mpc.q: every weight must be > 0, got {list(mpc.q)!r}")
    if not all(r >= 0 for r in mpc.r):
        raise ScenarioError(f"mpc.r: every weight must be >= 0, got {list(mpc.r)!r}")
    if mpc.optimizer not in OPTIMIZERS:
        known = ", ".join(f'"{name}"' for name in OPTIMIZERS)
        raise ScenarioError(f"mpc.optimizer: must be one of {known}, got {mpc.optimizer!r}")


def check_ccpso(c: CcpsoConfig) -> None:
    check_count(c.particles, "ccpso.particles")
    check_count(c.generations, "ccpso.generations")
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
    if not 0 <= c.polish_generations <= MAX_COUNT:
        raise ScenarioError(
            f"ccpso.polish_generations: must be in [0, {MAX_COUNT}], got {c.polish_generations!r}"
        )
    if not 1 <= c.polish_iterations <= 1000:
        raise ScenarioError(
            f"ccpso.polish_iterations: must be in [1, 1000], got {c.polish_iterations!r}"
        )


def check_faults(f: FaultConfig) -> None:
    """A ScenarioError naming the key if the fault fractions or the delay are impossible."""
    for key in ("drop_best_fraction", "delay_best_fraction"):
        value = getattr(f, key)
        if not 0 <= value <= 1:
            raise ScenarioError(f"faults.{key}: must be in [0, 1], got {value!r}")
    if not (math.isfinite(f.delay_s) and 0 <= f.delay_s <= MAX_DELAY_S):
        raise ScenarioError(
            f"faults.delay_s: must be finite and in [0, {MAX_DELAY_S:g}] s, got {f.delay_s!r}"
        )
