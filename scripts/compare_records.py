"""Compare run records field by field, apart from the fields that measure the machine.

`python -m scripts.compare_records A.npz B.npz` exits 0 when the two records are bit-identical
in every field that describes the run, 1 (naming the fields) when they differ, and 2 when a
file is not a record. A refactoring's promise ("every record as before") is checked with it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from world.model.record import MACHINE_FIELDS, read_npz


def load_arrays(path: Path) -> dict[str, np.ndarray]:
    """Every array of an .npz record; ValueError naming the problem when it is not one."""
    try:
        return read_npz(path)
    except ValueError as exc:
        raise ValueError(f"{path}: not a run record ({exc})") from None


def differing_fields(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> list[str]:
    """Names of the run fields that are absent from one side or not bit-identical."""
    names = sorted((set(a) | set(b)) - MACHINE_FIELDS)
    return [
        name
        for name in names
        if name not in a
        or name not in b
        or a[name].dtype != b[name].dtype
        or a[name].shape != b[name].shape
        or a[name].tobytes() != b[name].tobytes()
    ]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m scripts.compare_records", description=__doc__)
    parser.add_argument("first", type=Path)
    parser.add_argument("second", type=Path)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        first, second = load_arrays(args.first), load_arrays(args.second)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    differ = differing_fields(first, second)
    if differ:
        print(f"differ in {len(differ)} fields: {', '.join(differ)}")
        return 1
    print(f"identical in {len(set(first) - MACHINE_FIELDS)} run fields")
    return 0


if __name__ == "__main__":
    sys.exit(main())
