"""Direction of imports: the math imports no transport and no viewer; world imports no agents."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from helpers import ROOT

from world.runtime.spawn import child_environment

MATH_MODULES = [
    "world.model.unicycle",
    "world.model.errors",
    "world.model.scenario",
    "world.model.scenario_file",
    "world.model.steps",
    "world.model.convergence",
    "world.model.reference",
    "world.model.record",
    "world.model.plant",
    "agents.mpc.problem",
    "agents.mpc.repair",
    "agents.mpc.ccpso",
    "agents.mpc.solver",
    "agents.mpc.sqp",
    "agents.inprocess",
]


@pytest.mark.parametrize("module", MATH_MODULES)
def test_math_modules_import_no_zenoh_no_rerun(module: str) -> None:
    code = (
        f"import sys, {module}; "
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in "
        "('zenoh', 'rerun', 'rerun_bindings', 'viz', 'msgpack')); "
        "bad += sorted(m for m in sys.modules if m.split('.')[0] == 'agents') "
        f"if '{module}'.startswith('world') else []; "
        "print(','.join(bad))"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True
    )
    assert done.stdout.strip() == "", f"{module} pulls in {done.stdout.strip()}"


def test_children_find_this_checkout_first_and_keep_the_callers_path(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("PYTHONPATH", "/elsewhere")
    env = child_environment(RUST_LOG="error")
    assert env["PYTHONPATH"].split(os.pathsep) == [str(ROOT), "/elsewhere"]
    assert env["RUST_LOG"] == "error"
    monkeypatch.delenv("PYTHONPATH")
    assert child_environment()["PYTHONPATH"] == str(ROOT)
