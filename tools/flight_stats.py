#!/usr/bin/env python3
"""How policies fly: lateral drift, heading and where they crash, from `evpilot eval` output directories.

Reads each directory's `eval.json` and `runNN.csv` trajectories (written by `evpilot eval --out DIR`)
and prints, per directory, over the steps after the first half second of every flight (the test
command points along world +x): quantiles (5th / 25th / 50th / 75th / 95th percentile) of the
lateral velocity v_y and of the yaw, the median lateral acceleration, and a histogram of the
progress at which the failed flights ended. A policy that flies straight ahead has v_y near 0; one
that imitates its teacher's dodges without seeing the trees weaves, and one with a bias drifts to
one side for seconds at a time.

    python3 tools/flight_stats.py runs/quick/heldout/teacher runs/quick/heldout/bc
"""

import argparse
import csv
import json
import math
from pathlib import Path

SKIP_STEPS = 25  # 0.5 s at 50 Hz: the take-off
PROGRESS_EDGES_M = [0, 4, 8, 12, 16, 20, 25, 30, 35, 40]


def quantiles(xs, qs=(0.05, 0.25, 0.5, 0.75, 0.95)):
    """Nearest-rank quantiles of a non-empty list."""
    s = sorted(xs)
    return [s[min(len(s) - 1, int(q * len(s)))] for q in qs]


def yaw_deg(r):
    """Yaw of the attitude quaternion in a trajectory row, degrees (counter-clockwise from +x)."""
    w, x, y, z = (float(r[k]) for k in ("qw", "qx", "qy", "qz"))
    return math.degrees(math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def stats(directory: Path):
    runs = json.loads((directory / "eval.json").read_text())["runs"]
    vy, yaw, lateral_acc = [], [], []
    for run in runs:
        rows = list(csv.DictReader((directory / f"run{run['index']:02d}.csv").open()))[SKIP_STEPS:]
        for prev, r in zip(rows, rows[1:]):
            vy.append(float(r["vy_mps"]))
            yaw.append(yaw_deg(r))
            dt = float(r["t_s"]) - float(prev["t_s"])
            lateral_acc.append(abs(float(r["vy_mps"]) - float(prev["vy_mps"])) / dt)
    failed = [run["progress_m"] for run in runs if not run["success"]]
    histogram = [sum(lo <= p < hi for p in failed) for lo, hi in zip(PROGRESS_EDGES_M, PROGRESS_EDGES_M[1:])]
    return len(runs), vy, yaw, lateral_acc, failed, histogram


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dirs", nargs="+", type=Path, help="`evpilot eval --out` directories")
    args = parser.parse_args()
    fmt = lambda xs: " / ".join(f"{x:+.2f}" for x in xs)
    for d in args.dirs:
        if not (d / "eval.json").exists():
            parser.error(f"{d}: no eval.json (an `evpilot eval --out` directory expected)")
        n, vy, yaw, acc, failed, hist = stats(d)
        print(f"{d}: {n} flights, {n - len(failed)} successful")
        print(f"  v_y [m/s]      {fmt(quantiles(vy))}")
        print(f"  yaw [deg]      {fmt(quantiles(yaw))}")
        print(f"  |a_y| median   {quantiles(acc, (0.5,))[0]:.2f} m/s²")
        edges = PROGRESS_EDGES_M
        print("  failed at      " + ", ".join(f"{lo}-{hi} m: {c}" for lo, hi, c in zip(edges, edges[1:], hist)))


if __name__ == "__main__":
    main()
