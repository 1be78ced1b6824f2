"""Regenerate viz/screenshot.png: the paper's run, as the Rerun viewer shows it at its end.

    python -m scripts.screenshot                   # run the paper scenario in-process (~1 min)
    python -m scripts.screenshot --record run.npz  # or replay a record you already have

    python -m scripts.screenshot --record run.npz --web  # in the web viewer, in Chromium

Needs the `rerun` command on PATH (activate the virtual environment) and the headless
screenshot tool (default: ../shared/tools/screenshot-rrd beside the repository, or $SCREENSHOT_RRD).
The recording is compacted (`rerun rrd optimize`) first, so the headless viewer has it loaded
before it takes the picture; of three pictures the one with the most drawn on it is kept. The
headless native viewer takes its picture after a fixed few frames, and a long recording may not
be drawn by then: `--web` serves the record to the web viewer instead, opens it in Debian's
Chromium (playwright, `pip install playwright`) and waits until the picture stops changing.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from world.model.scenario_file import default_scenario, with_overrides
from world.runtime.cli import fail
from world.runtime.spawn import PROJECT_ROOT as ROOT
from world.runtime.spawn import child_environment

DEFAULT_OUT = ROOT / "viz" / "screenshot.png"
DEFAULT_TOOL = ROOT.parent / "shared" / "tools" / "screenshot-rrd"
SIZE = "1600x1000"
TRIES = 3
CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--use-angle=swiftshader", "--no-sandbox", "--disable-background-networking"]
WEB_WAIT_S = 120.0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m scripts.screenshot", description=__doc__)
    parser.add_argument("--record", type=Path, help="replay this record instead of running")
    parser.add_argument("--duration", type=float, help="override run.duration_s (seconds)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="PNG (default: %(default)s)")
    parser.add_argument("--keep-rrd", type=Path, help="also keep the recording here")
    parser.add_argument("--size", default=SIZE, help="viewer window (default: %(default)s)")
    parser.add_argument(
        "--web", action="store_true", help="in the web viewer, in Chromium (see above)"
    )
    return parser


def web_screenshot(record: Path, out: Path, size: str, env: dict[str, str]) -> None:
    """The record served to the web viewer (`python -m viz --serve-web`) and photographed in
    Chromium once two pictures 3 s apart are the same (at most WEB_WAIT_S)."""
    from playwright.sync_api import sync_playwright

    from scripts.network import free_port

    grpc, web = free_port(), free_port()
    serve = [sys.executable, "-m", "viz", "--record", str(record), "--serve-web"]
    serve += ["--grpc-port", str(grpc), "--web-port", str(web)]
    server = subprocess.Popen(
        serve, env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    try:
        url = None
        assert server.stdout is not None
        for line in server.stdout:
            if "web viewer at " in line:
                url = line.split("web viewer at ", 1)[1].strip()
                break
        if url is None:
            fail("the web viewer did not start")
        width, height = (int(v) for v in size.split("x"))
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": width, "height": height})
            page.goto(f"{url}&renderer=webgl")
            previous, deadline = b"", time.monotonic() + WEB_WAIT_S
            while time.monotonic() < deadline:
                time.sleep(3.0)
                picture = page.screenshot()
                if picture == previous:
                    break
                previous = picture
            browser.close()
        out.write_bytes(previous)
    finally:
        server.send_signal(signal.SIGINT)
        try:
            server.wait(timeout=10)
        except subprocess.TimeoutExpired:
            server.kill()


def check_web() -> None:
    """--web's browser, before any work: one line and exit 2 if it is missing."""
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        fail("--web needs playwright: pip install playwright")
    if not CHROMIUM.exists():
        fail(f"--web needs Debian's Chromium at {CHROMIUM}: apt-get install chromium")


def drawn_fraction(png: Path) -> float:
    """Share of pixels brighter than the viewer's dark background: more means more loaded."""
    from PIL import Image  # matplotlib's dependency; only this script needs it

    with Image.open(png) as image:
        grey = np.asarray(image.convert("L"), dtype=float)
    return float((grey > 60).mean())


def save_at_window_size(png: Path, out: Path, size: str) -> None:
    """The viewer renders at twice the window size (HiDPI); the README needs no more than it."""
    from PIL import Image

    width, height = (int(v) for v in size.split("x"))
    with Image.open(png) as image:
        image.convert("RGB").resize((width, height), Image.Resampling.LANCZOS).save(
            out, optimize=True
        )


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.web:
        check_web()
    tool = Path(os.environ.get("SCREENSHOT_RRD", DEFAULT_TOOL))
    if not tool.exists():
        fail(f"no screenshot tool at {tool} (set SCREENSHOT_RRD)")
    rerun = shutil.which("rerun")
    if rerun is None:
        fail("no `rerun` on PATH: activate the virtual environment")
    env = child_environment(RUST_LOG="error")  # no log toasts over the views
    with tempfile.TemporaryDirectory(prefix="ccmpc-shot-") as tmp:
        record = args.record
        if record is None:
            from agents.inprocess import run_inprocess

            record = Path(tmp) / "run.npz"
            scenario = with_overrides(default_scenario(), duration_s=args.duration)
            print(f"running the paper scenario ({scenario.step_count} steps) ...", file=sys.stderr)
            run_inprocess(scenario).save(record)
        raw, compact = Path(tmp) / "raw.rrd", Path(tmp) / "compact.rrd"
        viz = [sys.executable, "-m", "viz", "--record", str(record), "--save", str(raw)]
        subprocess.run(viz, check=True, env=env, cwd=ROOT)
        with compact.open("wb") as out:
            subprocess.run(
                [rerun, "rrd", "optimize", str(raw)],
                check=True,
                stdout=out,
                stderr=subprocess.DEVNULL,
            )
        if args.keep_rrd is not None:
            shutil.copyfile(compact, args.keep_rrd)
        if args.web:
            web_screenshot(record, args.out, args.size, env)
            print(args.out)
            return 0
        best: tuple[float, Path] | None = None
        for i in range(TRIES):
            shot = Path(tmp) / f"shot{i}.png"
            done = subprocess.run([str(tool), str(compact), str(shot), args.size], env=env)
            if done.returncode == 0 and shot.exists():
                score = drawn_fraction(shot)
                if best is None or score > best[0]:
                    best = (score, shot)
        if best is None:
            print("error: the viewer took no screenshot", file=sys.stderr)
            return 1
        save_at_window_size(best[1], args.out, args.size)
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
