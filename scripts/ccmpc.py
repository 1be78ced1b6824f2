"""`ccmpc`: one command for the project's entry points, each the same as its `python -m` form.

`ccmpc run ...` is `python -m scripts.launch ...`, `ccmpc experiment` the campaign, `ccmpc
bench` the benchmarks, `ccmpc view` the Rerun logger, and so on; `ccmpc --version` prints the
installed version.
"""

from __future__ import annotations

import importlib
import sys

# command -> (module with main(argv), what it does)
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("scripts.launch", "run a scenario: world and agents over Zenoh, or in-process"),
    "experiment": ("scripts.experiment", "a Monte Carlo campaign of seeded runs (Section IV)"),
    "bench": ("scripts.bench", "CCPSO's generation cost and the paper run in one process"),
    "bench-distributed": ("scripts.bench_distributed", "the paper run over Zenoh vs in-process"),
    "bench-realtime": ("scripts.bench_realtime", "real time at 5 Hz with N robots"),
    "bench-viz": ("scripts.bench_viz", "what Rerun logging costs a run"),
    "bench-polish": ("scripts.bench_polish", "the polish against SLSQP on the same problems"),
    "view": ("viz", "log a run's telemetry or record to Rerun"),
    "world": ("world", "the world process of a hand-run distributed run"),
    "agent": ("agents", "one robot's agent process of a hand-run distributed run"),
    "router": ("world.router", "a Zenoh router for runs across hosts"),
    "compare": ("scripts.compare_records", "compare two run records field by field"),
    "docs": ("scripts.docs", "regenerate the reference pages from the code's tables"),
    "screenshot": ("scripts.screenshot", "regenerate viz/screenshot.png"),
}


def usage() -> str:
    width = max(map(len, COMMANDS))
    lines = ["usage: ccmpc COMMAND [ARGS...]   (ccmpc COMMAND --help for its options)", ""]
    lines += [f"  {name:<{width}}  {what}" for name, (_, what) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if not args or args[0] in ("-h", "--help"):
        print(usage())
        return 0 if args else 2
    if args[0] == "--version":
        args = ["run", "--version"]
    if args[0] not in COMMANDS:
        print(f"error: unknown command {args[0]!r}\n\n{usage()}", file=sys.stderr)
        return 2
    module_name, _ = COMMANDS[args[0]]
    module = importlib.import_module(
        module_name if module_name.count(".") else f"{module_name}.__main__"
    )
    sys.argv = [f"ccmpc {args[0]}", *args[1:]]
    return int(module.main(args[1:]) or 0)


if __name__ == "__main__":
    sys.exit(main())
