"""Tables of a learning study's curves: one row per setting, its seeds' returns at chosen points.

    python bench/readings_table.py mb8192=a.json mb512=b.json --at 1300000 2000000 3000000
    python bench/readings_table.py foot-1.25=acc.json,acc1.json --iterations 40 90 150 \\
        --targets hopper "hopper?torso_mass=3" "hopper?torso_mass=6" "hopper?torso_mass=8"

Each NAME=FILE[,FILE...] is one setting's results files of `bench/learning.py` (its seeds may be split
over files). `--at STEPS`: the return of the snapshot nearest each env-step count; `--iterations`: of
the snapshot nearest each iteration. Printed per setting: each seed's value and the mean, the env
steps at which each seed's deterministic source return first reached `--reach` (3000 by default),
the median explained variance of the critic over the first `--early` snapshots, and the best value
of each target over the snapshots at or before `--by-iteration`, with its iteration.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import runs_in, table


def load(spec: str) -> tuple[str, list[dict[str, Any]]]:
    """NAME=FILE[,FILE...] -> (NAME, its runs ordered by seed)."""
    name, sep, paths = spec.partition("=")
    if not sep or not name or not paths:
        raise SystemExit(f"error: expected NAME=FILE[,FILE...], got {spec!r}")
    runs = runs_in(paths)
    if not runs:
        raise SystemExit(f"error: {paths} holds no runs")
    return name, sorted(runs, key=lambda r: r["run"]["seed"])


def value(point: dict[str, Any], target: str | None) -> float:
    """A curve point's return on `target` (None or the run's source: the point's own)."""
    if target is None or target not in point.get("targets", {}):
        return float(point["eval_return"])
    return float(point["targets"][target])


def nearest(curve: list[dict[str, Any]], key: str, at: float) -> dict[str, Any]:
    return min(curve, key=lambda p: abs(p[key] - at))


def first_reach(curve: list[dict[str, Any]], level: float) -> int | None:
    return next((int(p["timesteps"]) for p in curve if p["eval_return"] >= level), None)


def fmt(x: float | None) -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:,.0f}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("settings", nargs="+", metavar="NAME=FILE")
    parser.add_argument("--at", nargs="*", type=float, default=[], help="env steps to read the curves at")
    parser.add_argument("--iterations", nargs="*", type=int, default=[], help="iterations to read them at")
    parser.add_argument("--targets", nargs="*", default=[None], help="targets (default: the source)")
    parser.add_argument("--reach", type=float, default=3000.0, help="source return whose first step is shown")
    parser.add_argument("--early", type=int, default=10, help="snapshots the explained variance is over")
    parser.add_argument("--by-iteration", type=int, default=300, help="best snapshot at or before it")
    args = parser.parse_args(argv)

    settings = [load(s) for s in args.settings]
    points = [("timesteps", a) for a in args.at] + [("iteration", float(i)) for i in args.iterations]
    for target in args.targets:
        shown = target or "source"
        headers = [
            "setting",
            "seed",
            *(f"{k[:2]} {fmt(a)}" for k, a in points),
            f"best ≤ it {args.by_iteration}",
        ]
        rows = []
        for name, runs in settings:
            for r in runs:
                curve = r["curve"]
                cells = [fmt(value(nearest(curve, k, a), target)) for k, a in points]
                early = [p for p in curve if p["iteration"] <= args.by_iteration]
                best = max(early, key=lambda p: value(p, target)) if early else None
                best_cell = "-" if best is None else f"{fmt(value(best, target))} (it {best['iteration']})"
                rows.append([name, r["run"]["seed"], *cells, best_cell])
            means = [
                statistics.fmean(value(nearest(r["curve"], k, a), target) for r in runs) for k, a in points
            ]
            rows.append([name, "mean", *(fmt(m) for m in means), ""])
        print(f"deterministic return on {shown}:")
        print(table(headers, rows))
        print()
    rows = []
    for name, runs in settings:
        reach = [first_reach(r["curve"], args.reach) for r in runs]
        ev = [
            statistics.median(p.get("explained_variance", math.nan) for p in r["curve"][: args.early])
            for r in runs
        ]
        rows.append(
            [
                name,
                " / ".join(fmt(x) for x in reach),
                sum(x is not None for x in reach),
                " / ".join(f"{x:.2f}" if math.isfinite(x) else "-" for x in ev),
            ]
        )
    print(f"env steps to a source return of {args.reach:,.0f}, and the critic's early explained variance:")
    print(
        table(
            ["setting", "steps to reach (per seed)", "seeds that reach", f"EV median, first {args.early}"],
            rows,
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
