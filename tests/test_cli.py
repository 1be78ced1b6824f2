"""`ccmpc COMMAND` is the same as the `python -m` form of each entry point."""

from __future__ import annotations

import subprocess
import sys

import pytest
from helpers import ENV, ROOT

from scripts.ccmpc import COMMANDS, main


def test_version_and_usage(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out.startswith("ccmpc ")
    assert main(["--help"]) == 0
    usage = capsys.readouterr().out
    assert all(name in usage for name in COMMANDS)
    assert main([]) == 2
    assert main(["no-such-command"]) == 2
    assert "unknown command 'no-such-command'" in capsys.readouterr().err


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_each_command_shows_the_help_of_its_module(command: str) -> None:
    module = COMMANDS[command][0]
    via_ccmpc = subprocess.run(
        [sys.executable, "-m", "scripts.ccmpc", command, "--help"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=ENV,
        timeout=60,
    )
    direct = subprocess.run(
        [sys.executable, "-m", module, "--help"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=ENV,
        timeout=60,
    )
    assert via_ccmpc.returncode == direct.returncode == 0, via_ccmpc.stderr
    assert via_ccmpc.stdout == direct.stdout


def test_an_optimizer_whose_extra_is_missing_is_one_line_and_exit_2(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import importlib.util

    from scripts import cli

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "casadi" else real(name, *a)
    )
    with pytest.raises(SystemExit) as stop:
        cli.check_optimizer_installed("exact")
    assert stop.value.code == 2
    assert capsys.readouterr().err.strip() == (
        'error: mpc.optimizer: "exact" needs casadi, which is not installed: '
        "pip install -e '.[optimum]'"
    )
    cli.check_optimizer_installed("ccpso")  # no extra needed
