"""`--serve-web` serves the run until Ctrl-C: a real headless browser that comes after the run
has ended, and reloads, finds the run's data in the web viewer.

Needs Debian's chromium and PyPI's playwright (CI installs both); skipped without them.
"""

from __future__ import annotations

import os
import queue
import re
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import Processes, free_port

from viz import style

CHROMIUM = Path("/usr/bin/chromium")
ROBOTS = 3
SERVING = "serving the web viewer until Ctrl-C"


def lines_of(stream, into: queue.Queue) -> None:
    for line in stream:
        into.put(line)


def robot_pixels(png: bytes) -> list[int]:
    """How many pixels of the screenshot have each robot's colour (within a small tolerance)."""
    import io

    from matplotlib import image

    pixels = (image.imread(io.BytesIO(png), format="png")[..., :3] * 255).astype(int)
    return [
        int((np.abs(pixels - np.array(rgb)).max(axis=-1) <= 12).sum())
        for rgb in style.robot_colors(ROBOTS)
    ]


@pytest.mark.skipif(not CHROMIUM.exists(), reason="no /usr/bin/chromium (apt-get install chromium)")
def test_a_browser_after_the_run_and_after_a_reload_finds_the_run(
    tmp_path: Path, processes: Processes
) -> None:
    playwright = pytest.importorskip("playwright.sync_api")
    grpc_port, web_port = free_port(), free_port()
    proc = processes.start(
        "-m", "scripts.launch", "--transport", "inproc", "--robots", str(ROBOTS),
        "--duration", "4", "--out", str(tmp_path / "run.npz"), "--serve-web",
        "--grpc-port", str(grpc_port), "--web-port", str(web_port),
    )  # fmt: skip
    out: queue.Queue[str] = queue.Queue()
    for stream in (proc.stdout, proc.stderr):
        threading.Thread(target=lines_of, args=(stream, out), daemon=True).start()
    url, serving, deadline = None, False, time.monotonic() + 120
    seen: list[str] = []
    while not (url and serving):
        assert time.monotonic() < deadline, "".join(seen)[-3000:]
        assert proc.poll() is None, "".join(seen)[-3000:]
        try:
            line = out.get(timeout=1.0)
        except queue.Empty:
            continue
        seen.append(line)
        found = re.search(r"web viewer at (http://\S+)", line)
        url = found.group(1) if found else url
        serving = serving or SERVING in line
    assert (tmp_path / "run.npz").exists(), "the record is written before the serving"
    time.sleep(5.0)  # a browser that comes well after the run has ended
    try:
        with playwright.sync_playwright() as pw:
            browser = pw.chromium.launch(
                executable_path=str(CHROMIUM),
                args=["--use-angle=swiftshader", "--no-sandbox", "--disable-background-networking"],
            )
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            counts = []
            for _ in range(2):  # the first visit, then a reload
                if counts:
                    page.reload()
                else:
                    page.goto(f"{url}&renderer=webgl")
                counts.append(_wait_for_robots(page))
            browser.close()
    finally:
        os.killpg(proc.pid, signal.SIGINT)
    assert proc.wait(timeout=30) == 0
    for visit, pixels in zip(("first visit", "reload"), counts, strict=True):
        assert sum(p > 30 for p in pixels) >= 2, f"{visit}: robot colours {pixels}"


def _wait_for_robots(page, timeout_s: float = 60.0) -> list[int]:
    """Screenshots until at least two robots' colours show (the viewer loads the data)."""
    deadline = time.monotonic() + timeout_s
    while True:
        pixels = robot_pixels(page.screenshot())
        if sum(p > 30 for p in pixels) >= 2 or time.monotonic() > deadline:
            return pixels
        time.sleep(2.0)
