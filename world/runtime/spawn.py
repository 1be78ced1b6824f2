"""The environment of the processes this project starts (world, agents, logger, launcher)."""

from __future__ import annotations

import os
from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parents[2]


def child_environment(**extra: str) -> dict[str, str]:
    """This process's environment for a child started with `python -m`: the project root
    first on PYTHONPATH and whatever was there after it, so a checkout runs without being
    installed; `extra` set on top."""
    path = os.pathsep.join(p for p in (str(PROJECT_ROOT), os.environ.get("PYTHONPATH", "")) if p)
    return {**os.environ, "PYTHONPATH": path, **extra}
