"""The environment of the processes this project starts (world, agents, logger, launcher)."""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parents[2]
# A launcher's temporary folders: ccmpc-run-<pid>-..., ccmpc-credentials-<pid>-...
FOLDER_PREFIX = "ccmpc-"


def child_environment(**extra: str) -> dict[str, str]:
    """This process's environment for a child started with `python -m`: the project root
    first on PYTHONPATH and whatever was there after it, so a checkout runs without being
    installed; `extra` set on top."""
    path = os.pathsep.join(p for p in (str(PROJECT_ROOT), os.environ.get("PYTHONPATH", "")) if p)
    return {**os.environ, "PYTHONPATH": path, **extra}


@contextlib.contextmanager
def run_folder(kind: str) -> Iterator[Path]:
    """A private temporary folder for one run's files (scenario, credentials), named with this
    process's pid, removed at the end; folders left by a launcher that was SIGKILLed (its pid
    gone) are removed first, so its private keys do not outlive the next launch."""
    remove_orphaned_folders()
    folder = Path(tempfile.mkdtemp(prefix=f"{FOLDER_PREFIX}{kind}-{os.getpid()}-"))
    try:
        yield folder
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def remove_orphaned_folders(parent: Path | None = None) -> list[Path]:
    """Remove this user's run folders whose launcher is no longer running; the removed ones."""
    removed = []
    for folder in (parent or Path(tempfile.gettempdir())).glob(f"{FOLDER_PREFIX}*-*-*"):
        match = re.fullmatch(rf"{re.escape(FOLDER_PREFIX)}[a-z]+-(\d+)-.+", folder.name)
        try:
            mine = folder.is_dir() and folder.stat().st_uid == os.getuid()
        except OSError:
            continue
        if match is None or not mine or process_running(int(match.group(1))):
            continue
        shutil.rmtree(folder, ignore_errors=True)
        removed.append(folder)
    return removed


def process_running(pid: int) -> bool:
    """Whether process `pid` is running (on Linux a zombie, dead but not yet reaped, is not)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process: it exists
        return True
    try:
        with open(f"/proc/{pid}/stat", "rb") as stat:
            return stat.read().rsplit(b")", 1)[1].split()[0] != b"Z"
    except (OSError, IndexError):  # no /proc: it exists
        return True
