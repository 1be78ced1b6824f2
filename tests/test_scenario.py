"""Scenario files: the paper's default, and a table of broken files with their messages."""

from __future__ import annotations

from pathlib import Path

import pytest
from helpers import Processes

from world.model.scenario import PAPER_SCENARIO_FILE, Scenario, ScenarioError
from world.model.scenario_file import default_scenario, load_scenario, scenario_from_json


def test_the_shipped_paper_file_is_the_default() -> None:
    assert load_scenario(PAPER_SCENARIO_FILE) == Scenario()


def test_an_empty_file_is_the_paper_scenario(tmp_path: Path) -> None:
    path = tmp_path / "empty.toml"
    path.write_text("")
    assert load_scenario(path) == Scenario()


def test_json_round_trip_is_exact() -> None:
    scenario = default_scenario()
    assert scenario_from_json(scenario.to_json()) == scenario


@pytest.mark.parametrize("count", [1, 2, 3, 7, 12])
def test_default_n_robot_scenarios_are_valid(count: int) -> None:
    scenario = default_scenario(count)
    assert scenario.robot_count == count
    assert scenario_from_json(scenario.to_json()) == scenario


BROKEN = [
    ("[run]\ndt_s = 0\n", "run.dt_s: must be > 0, got 0.0"),
    ("[run]\ndt_s = -0.1\n", "run.dt_s: must be > 0, got -0.1"),
    ("[run]\nduration_s = 10.1\n", "run.duration_s: must be a whole number of steps"),
    ("[run]\nseed = 1.5\n", "run.seed: must be an integer, got 1.5"),
    ("[run]\nspeed = 1\n", "run.speed: unknown key"),
    ("[model]\nv_max_mps = 0\n", "model.v_max_mps: must be > 0, got 0.0"),
    ('[model]\nplant = "rk4"\n', 'model.plant: must be "exact" or "euler", got \'rk4\''),
    ("[mpc]\nhorizon_steps = 0\n", "mpc.horizon_steps: must be >= 1, got 0"),
    ("[mpc]\nq = [0.1, 0.1]\n", "mpc.q: must be a list of 3 numbers"),
    ("[mpc]\nr = [-1.0, 0.0]\n", "mpc.r: every weight must be >= 0"),
    ('[mpc]\noptimizer = "ga"\n', 'mpc.optimizer: must be one of "ccpso", "sqp", "central"'),
    ("[ccpso]\nparticles = 0\n", "ccpso.particles: must be >= 1, got 0"),
    ("[ccpso]\nrepair = 1\n", "ccpso.repair: must be true or false, got 1"),
    ("[ccpso]\nw_min = 0.95\n", "ccpso.w_min: must be <= w_max = 0.9, got 0.95"),
    ("[ccpso]\nvelocity_clamp = 0\n", "ccpso.velocity_clamp: must be in (0, 1]"),
    ("[robots]\ninitial = []\n", "robots.initial: needs 1 to 1000 robots, got 0"),
    ("[robots]\ninitial = [[0, 0]]\n", "robots.initial[0]: must be a list of 3 numbers"),
    ("[robots]\nleaders = [5]\n", "robots.leaders: 5 is not a robot index"),
    ("[robots]\nleaders = []\n", "robots.leaders: needs at least one leader"),
    (
        "[robots]\nneighbors = [[1], [0], [4], [4], [2, 3]]\nleaders = [0]\n",
        "robots.neighbors: robots [2, 3, 4] have no path to a leader",
    ),
    ("[robots]\nneighbors = [[1], [0]]\n", "robots.neighbors: needs one list per robot (5)"),
    ('[robots]\nneighbors = "star"\n', 'robots.neighbors: must be "ring", "complete"'),
    ("[robots]\nneighbors = [[0], [0], [1], [2], [3]]\n", "robots.neighbors[0]: a robot cannot"),
    (
        "[[formation]]\nstart_s = 0.0\noffsets = [[0, 0], [1, 0]]\n",
        "formation[0].offsets: needs one offset per robot (5), got 2",
    ),
    (
        "[[formation]]\nstart_s = 0.0\noffsets = [[1, 0], [0, 0], [0, 0], [0, 0], [0, 0]]\n",
        "formation[0].offsets: must sum to zero (pattern centred)",
    ),
    (
        "[[formation]]\nstart_s = 5.0\noffsets = [[0, 0], [0, 0], [0, 0], [0, 0], [0, 0]]\n",
        "formation[0].start_s: the first pattern must start at 0",
    ),
    ('[reference]\nkind = "spline"\n', 'reference.kind: must be "waypoints" or "circle"'),
    ("[reference]\npoints = [[0, 0, 0]]\n", "reference.points: needs at least 2 points"),
    (
        "[reference]\npoints = [[0, 0, 0], [0, 1, 1]]\n",
        "reference.points: times must increase strictly",
    ),
    ('[reference]\nkind = "circle"\nradius_m = -1\n', "reference.radius_m: must be > 0"),
    ("[faults]\ndrop_best_fraction = 1.5\n", "faults.drop_best_fraction: must be in [0, 1]"),
    ("[run]\ndt_s = nan\n", "run.dt_s: must be finite, got nan"),
    ("run = 3\n", "[run]: must be a table, got 3"),
    ("[run\n", "not valid TOML"),
]


@pytest.mark.parametrize(("text", "message"), BROKEN)
def test_broken_files_name_the_key_and_value(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert message in str(info.value)
    assert str(path) in str(info.value)


def test_launcher_exits_2_with_one_line_and_no_traceback(
    tmp_path: Path, processes: Processes
) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("[run]\ndt_s = 0\n")
    for args in (
        ["--scenario", str(path)],
        ["--scenario", str(tmp_path / "missing.toml")],
        ["--robots", "0"],
        ["--duration", "-3"],
    ):
        code, _, stderr = processes.run_launcher(
            "--transport", "inproc", *args, listen=False, timeout_s=60
        )
        assert code == 2, (args, stderr)
        assert "Traceback" not in stderr
        assert stderr.startswith("error: "), stderr
        assert len(stderr.strip().splitlines()) == 1, stderr
