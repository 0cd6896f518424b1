"""Navdata parsing speed: 30 minutes at 200 Hz (360,000 lines) of colon-delimited text.

Prints tofmap's reader time (best of N) beside a bare ``pandas.read_csv`` of the same
file (no checks, no unit conversion) measured in the same run, and their ratio.
Target: well under 2 s for tofmap's reader.
    python benchmarks/parse_navdata.py [--minutes 30] [--repeat 3]
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from tofmap.read.navdata_text import read_navdata_text, write_navdata_text

UNITS = {"t": "s", "state": "", "roll": "deg", "pitch": "deg", "yaw": "deg", "ax": "g", "ay": "g", "az": "g",
         "gx": "deg/s", "gy": "deg/s", "gz": "deg/s", "mx": "uT", "my": "uT", "mz": "uT",
         "vx": "mm/s", "vy": "mm/s", "vz": "mm/s", "altitude": "mm"}


def make_file(path: Path, lines: int) -> None:
    rng = np.random.default_rng(0)
    table = pd.DataFrame({"t": 1.7e9 + np.arange(lines) / 200.0})
    for name in UNITS:
        if name != "t":
            table[name] = rng.normal(0, 1, lines)
    table["state"] = 3.0
    write_navdata_text(path, table, UNITS)


def best_of(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    lines = int(args.minutes * 60 * 200)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "navdata.txt"
        make_file(path, lines)
        size_mb = path.stat().st_size / 1e6
        nav = read_navdata_text(path)
        assert len(nav.table) == lines
        ours = best_of(lambda: read_navdata_text(path), args.repeat)
        bare = best_of(lambda: pd.read_csv(path, sep=":"), args.repeat)
    print(f"navdata parsing: {lines} lines, {len(UNITS)} fields, {size_mb:.1f} MB")
    print(f"  tofmap read_navdata_text : {ours:.3f} s  ({lines / ours / 1e6:.2f} M lines/s)")
    print(f"  bare pandas.read_csv     : {bare:.3f} s  (baseline, same run)")
    print(f"  ratio tofmap / baseline  : {ours / bare:.2f}")
    print(f"  target < 2 s             : {'met' if ours < 2.0 else 'NOT met'}")


if __name__ == "__main__":
    main()
