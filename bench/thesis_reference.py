"""The thesis's Hopper reference beside orch's runs: Table 5.3 side by side, Fig. 5.3's source curves,
and the reference targets, as Markdown.

    python bench/thesis_reference.py --acc-rarl acc.json --ppo ppo.json --every 100

Each option takes `bench/learning.py` results files (comma-separated; a setting's seeds may be split
over files) whose snapshots were also evaluated on the torso-mass targets (`--targets
"hopper?torso_mass=1" ... "hopper?torso_mass=8"`). Printed:

1. Table 5.3: per torso mass, the thesis's iteration and return (mean ± std over its 32 trajectories),
   and per ACC-RARL seed orch's return at that iteration (the nearest snapshot) and orch's best
   snapshot on that target (its return and iteration).
2. Fig. 5.3: the deterministic source return every `--every` iterations, per algorithm and seed, and
   the training return (what the thesis's curves plot: the rollouts' finished episodes).
3. The targets: per ACC-RARL seed, whether one snapshot at or before `--by-iteration` scores at least
   2,500 on each of masses 1-6 and 1,500 on mass 8, and the snapshot nearest to doing so (the largest
   worst margin); per PPO seed, the first snapshot whose source return reaches 3,000.
4. Stability, per run up to `--by-iteration` (from files whose snapshots record `approx_kl_max`, the
   largest approx. KL of any iteration since the snapshot before, and `entropy`): the largest KL and
   where, how many snapshot windows hold a KL above 1, the entropy at the last snapshot, and the fall:
   the lowest source return after the first snapshot at 3,000 or more.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import runs_in

TABLE_5_3: dict[int, tuple[int, float, float]] = {
    1: (170, 2903.0, 11.74),
    2: (170, 3028.0, 9.902),
    3: (170, 3132.0, 3.32),
    4: (170, 3199.0, 5.411),
    5: (170, 3152.0, 444.4),
    6: (170, 3172.0, 489.8),
    7: (150, 2606.0, 952.3),
    8: (150, 1914.0, 531.8),
}
"""torso unit mass -> (iteration, mean return, std): the thesis's Table 5.3 (ACC-RARL)"""

ACC_TARGETS: dict[int, float] = {**dict.fromkeys(range(1, 7), 2500.0), 8: 1500.0}
"""torso mass -> the return one ACC-RARL snapshot must reach on it"""
PPO_SOURCE_TARGET = 3000.0
LARGE_KL = 1.0
"""an iteration whose approx. KL passes this moved the policy far beyond what the clip intends"""


def mass_target(mass: int) -> str:
    return f"hopper?torso_mass={mass}"


def load(paths: str) -> list[dict[str, Any]]:
    """Comma-separated results files -> their runs ordered by seed (one setting only)."""
    runs = runs_in(paths)
    if not runs:
        raise SystemExit(f"error: {paths} holds no runs")
    settings = {r["run"].get("setting") for r in runs}
    if len(settings) > 1:
        raise SystemExit(f"error: {paths} holds several settings: {sorted(map(str, settings))}")
    return sorted(runs, key=lambda r: r["run"]["seed"])


def value(point: dict[str, Any], mass: int | None) -> float:
    """A snapshot's return on the source (None) or on a torso mass; NaN where it was not evaluated."""
    if mass is None:
        return float(point["eval_return"])
    return float(point.get("targets", {}).get(mass_target(mass), math.nan))


def nearest(curve: list[dict[str, Any]], iteration: int) -> dict[str, Any]:
    return min(curve, key=lambda p: abs(p["iteration"] - iteration))


def best(curve: list[dict[str, Any]], mass: int | None) -> dict[str, Any] | None:
    points = [p for p in curve if math.isfinite(value(p, mass))]
    return max(points, key=lambda p: value(p, mass)) if points else None


def worst_margin(point: dict[str, Any]) -> tuple[float, int]:
    """The smallest (return − required) over the ACC-RARL targets, and the mass it is on (−inf on a
    mass the snapshot was not evaluated on)."""
    margins = [(value(point, m) - need, m) for m, need in ACC_TARGETS.items()]
    return min(((-math.inf if math.isnan(x) else x), m) for x, m in margins)


def fmt(x: float) -> str:
    return "–" if not math.isfinite(x) else f"{x:,.0f}"


def markdown(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def table_5_3(acc: list[dict[str, Any]]) -> str:
    seeds = [r["run"]["seed"] for r in acc]
    headers = ["torso mass", "thesis: iteration, return"]
    headers += [f"orch seed {s}: same iteration" for s in seeds]
    headers += [f"orch seed {s}: best (iteration)" for s in seeds]
    rows = []
    for mass, (it, mean, std) in TABLE_5_3.items():
        same = [fmt(value(nearest(r["curve"], it), mass)) for r in acc]
        tops = []
        for r in acc:
            top = best(r["curve"], mass)
            tops.append("–" if top is None else f"{fmt(value(top, mass))} ({top['iteration']})")
        rows.append([mass, f"{it}: {mean:,.0f} ± {std:,.0f}", *same, *tops])
    return markdown(headers, rows)


def curves(named: list[tuple[str, list[dict[str, Any]]]], every: int, key: str) -> str:
    """Each run's `key` (a curve point's eval_return or train_return) every `every` iterations."""
    last = max(p["iteration"] for _, runs in named for r in runs for p in r["curve"])
    marks = list(range(every, last + 1, every))
    if not marks or marks[-1] != last:
        marks.append(last)
    headers = ["algorithm, seed", *(f"it {m}" for m in marks), "best (iteration)"]
    rows = []
    for name, runs in named:
        for r in runs:
            curve = r["curve"]
            if not curve:
                raise SystemExit(f"error: {name} seed {r['run']['seed']} has no snapshots")

            def at(p: dict[str, Any]) -> float:
                return float(p.get(key, math.nan))

            cells = [fmt(at(nearest(curve, m))) if m <= curve[-1]["iteration"] else "–" for m in marks]
            top = max(curve, key=lambda p: -math.inf if math.isnan(at(p)) else at(p))
            rows.append([f"{name}, {r['run']['seed']}", *cells, f"{fmt(at(top))} ({top['iteration']})"])
    return markdown(headers, rows)


def targets(acc: list[dict[str, Any]], ppo: list[dict[str, Any]], by: int) -> str:
    rows = []
    for r in acc:
        early = [p for p in r["curve"] if p["iteration"] <= by]
        met = [p["iteration"] for p in early if worst_margin(p)[0] >= 0]
        nearest_point = max(early, key=lambda p: worst_margin(p)[0]) if early else None
        if nearest_point is None:
            closest = "no snapshot"
        else:
            margin, mass = worst_margin(nearest_point)
            closest = f"it {nearest_point['iteration']}: mass {mass} short by {fmt(-margin)}"
            if margin == -math.inf:
                closest = f"it {nearest_point['iteration']}: mass {mass} not evaluated"
            elif margin >= 0:
                closest = f"it {nearest_point['iteration']}: every mass met (least margin {fmt(margin)})"
        rows.append(
            [
                f"ACC-RARL, seed {r['run']['seed']}",
                "yes" if met else "no",
                ", ".join(map(str, met)) or "–",
                closest,
            ]
        )
    for r in ppo:
        reached = next((p for p in r["curve"] if value(p, None) >= PPO_SOURCE_TARGET), None)
        top = best(r["curve"], None)
        rows.append(
            [
                f"PPO, seed {r['run']['seed']}",
                "yes" if reached else "no",
                "–"
                if reached is None
                else f"it {reached['iteration']} ({reached['timesteps'] / 1e6:.1f}M steps)",
                "no snapshots" if top is None else f"best {fmt(value(top, None))} (it {top['iteration']})",
            ]
        )
    headers = ["run", "target met", "where", "nearest"]
    return markdown(headers, rows)


def stability(named: list[tuple[str, list[dict[str, Any]]]], by: int) -> str:
    rows = []
    for name, runs in named:
        for r in runs:
            early = [p for p in r["curve"] if p["iteration"] <= by]
            kls = [(float(p.get("approx_kl_max", math.nan)), p["iteration"]) for p in early]
            kls = [(kl, it) for kl, it in kls if math.isfinite(kl)]
            if kls:
                top, where = max(kls)
                largest = f"{top:.3g} (window ending {where})"
                windows = f"{sum(kl > LARGE_KL for kl, _ in kls)} of {len(kls)}"
            else:
                largest = windows = "not recorded"
            entropy = float(early[-1].get("entropy", math.nan)) if early else math.nan
            first = next((i for i, p in enumerate(early) if value(p, None) >= PPO_SOURCE_TARGET), None)
            if first is None:
                fall = "never at 3,000"
            else:
                low = min(early[first:], key=lambda p: value(p, None))
                fall = f"{fmt(value(low, None))} (it {low['iteration']})"
            at_end = f"{fmt(value(early[-1], None))} (it {early[-1]['iteration']})" if early else "–"
            rows.append(
                [
                    f"{name}, {r['run']['seed']}",
                    largest,
                    windows,
                    "–" if not math.isfinite(entropy) else f"{entropy:.2f}",
                    fall,
                    at_end,
                ]
            )
    headers = [
        "run",
        "largest KL",
        f"windows with KL > {LARGE_KL:g}",
        "entropy, last",
        "lowest source after 3,000",
        "source, last",
    ]
    return markdown(headers, rows)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--acc-rarl", required=True, metavar="FILE[,FILE...]", help="ACC-RARL results")
    parser.add_argument("--ppo", metavar="FILE[,FILE...]", help="PPO results (Fig. 5.3 and its target)")
    parser.add_argument("--every", type=int, default=100, help="iterations between the curves' columns")
    parser.add_argument("--by-iteration", type=int, default=300, help="the ACC-RARL target's last iteration")
    args = parser.parse_args(argv)
    if args.every < 1:
        raise SystemExit("error: --every must be at least 1")

    acc = load(args.acc_rarl)
    ppo = load(args.ppo) if args.ppo else []
    print("Table 5.3 (ACC-RARL; returns on each torso mass):\n")
    print(table_5_3(acc))
    named = [("PPO", ppo), ("ACC-RARL", acc)] if ppo else [("ACC-RARL", acc)]
    print("\nFig. 5.3 (the deterministic source return by iteration):\n")
    print(curves(named, args.every, "eval_return"))
    print("\nFig. 5.3 (the training return, the mean over the rollout's finished episodes):\n")
    print(curves(named, args.every, "train_return"))
    print(
        f"\nTargets (ACC-RARL: one snapshot at or before iteration {args.by_iteration};"
        " PPO: source ≥ 3,000):\n"
    )
    print(targets(acc, ppo, args.by_iteration))
    print(f"\nStability (up to iteration {args.by_iteration}):\n")
    print(stability(named, args.by_iteration))
    return 0


if __name__ == "__main__":
    sys.exit(main())
