"""What every thesis recipe costs, priced as `orch submit --dry-run` prices it, and what the full
thesis takes on a cluster of N nodes of C cores.

    python bench/recipe_costs.py                          # every configs/thesis-*.yaml, this machine
    python bench/recipe_costs.py --nodes 1 4 16 64 --cores 16 --json costs.json

Each recipe is priced from this machine's measured rates (`orchestrator.grid.calibration`: the
calibration cache, else a short calibration of each layout; a recipe that starts from another's
snapshots, `init_from`, is priced without checking that its source exists). Figures per recipe:
runs, env steps, core-hours, the wall time here and the evaluation results it records.

Then the full recipes (not the minis) on N nodes x C cores, all submitted at once, one scheduler per
experiment (`orch submit` starts one for each). A cluster's core is taken to do what one of this
machine's cores does with every core busy (the calibrated parallel speed-up over the cores here):
a cluster of faster or slower cores scales every figure by their speed. Per cluster size:

- **wall**: the larger of the work over the cores and the longest run's chain (its training job,
  then its last snapshot's evaluation, after the chain of the experiment it starts from, if any:
  more cores do not shorten it; `--train-cpus` does as far as its env stepping scales), plus the
  start-up measured here;
- **results/s**: what each experiment's scheduler must record, on average, to finish within that
  wall time (evaluation results and training iterations), against `--dispatch-rate`, one scheduler's
  measured rate (`bench/dispatch_rate.py`); an experiment that needs more is bound by its scheduler,
  not by the cores, and the table says so. Per recipe, "one scheduler's cores" is where that happens:
  the dispatch rate times the core-seconds of one result.

No cluster is run: the figures are arithmetic on this machine's measurements, and leave out what only
a cluster shows (the network, the store's and the database's latency).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import machine, table, write_json

DISPATCH_RATE = 290.0
"""results/s one scheduler records (bench/dispatch_rate.py: 313 on SQLite, 292 on PostgreSQL)"""


@dataclasses.dataclass(frozen=True)
class RecipeCost:
    name: str
    runs: int
    train_steps: int
    snapshots: int
    eval_steps: int
    train_core_h: float
    eval_core_h: float
    wall_here_s: float
    wall_low_s: float
    wall_high_s: float
    bound: str
    results: int
    """evaluation results (a snapshot on a target) and training iterations: the scheduler's writes"""
    longest_run_s: float
    """its longest run's training job alone, on one job's CPUs here"""
    last_eval_s: float
    """one evaluation of a snapshot on one target, after which the longest run is done"""
    scheduler_cores: float
    """the cores at which its results come faster than one scheduler records them (were no run
    longer than its share of the work): the dispatch rate x the core-seconds per result"""


def price(path: Path, train_cpus: int, dispatch: float) -> tuple[RecipeCost, Any, Any]:
    """A recipe's cost here, with its grid and rates (for pricing it on a cluster)."""
    from orchestrator.grid.calibration import usable_cpus
    from orchestrator.grid.estimate import estimate_at, grid_rates, wall_plan
    from orchestrator.grid.spec import load_grid
    from orchestrator.settings import Settings

    grid = load_grid(path)
    rates = grid_rates(grid, Settings.resolve(), train_cpus, usable_cpus())
    plan = wall_plan(grid, rates, usable_cpus(), train_cpus)
    data = estimate_at(grid, rates, plan)  # what `orch submit --dry-run --json` prints
    wall = data["wall_time"]
    iterations = sum(r.total_iterations for r in grid.runs)
    cost = RecipeCost(
        name=grid.name,
        runs=len(grid.runs),
        train_steps=grid.train_timesteps,
        snapshots=grid.snapshots,
        eval_steps=grid.eval_timesteps,
        train_core_h=float(data["train_core_hours"]),
        eval_core_h=float(data["eval_core_hours"]),
        wall_here_s=float(wall["seconds"]),
        wall_low_s=float(wall["low_s"]),
        wall_high_s=float(wall["high_s"]),
        bound=str(wall["bound"]),
        results=grid.snapshots * len(grid.evaluate.targets) + iterations,
        longest_run_s=max(r.train_s for r in plan.runs),
        last_eval_s=max(r.last_eval_s for r in plan.runs),
        scheduler_cores=dispatch
        * (plan.eval_core_s + sum(r.train_s for r in plan.runs) * train_cpus)
        / max(1, grid.snapshots * len(grid.evaluate.targets) + iterations),
    )
    return cost, grid, rates


def on_cluster(
    recipes: list[tuple[RecipeCost, Any, Any]], nodes: int, cores: int, dispatch: float
) -> dict[str, Any]:
    """The full recipes, submitted at once, on `nodes` x `cores` cores like this machine's: the larger
    of their work over the cores and the longest run's chain (its training job, then its last
    snapshot's evaluation: no number of cores shortens it), plus the start-up."""
    from orchestrator.grid.calibration import usable_cpus

    here = usable_cpus()
    total = nodes * cores
    # what a core does, all busy, as a multiple of one alone (measured per source env)
    per_core = {c.name: rates.speedup / here for c, _, rates in recipes}
    work_s = sum((c.train_core_h + c.eval_core_h) * 3600 / per_core[c.name] for c, _, _ in recipes) / total
    chains = {c.name: c.longest_run_s + c.last_eval_s for c, _, _ in recipes}
    # a recipe that starts from another's snapshots (init_from) runs after it
    after = {c.name: starts_from(grid) & chains.keys() for c, grid, _ in recipes}
    for _ in recipes:
        chains = {
            name: own_chain(name, recipes) + max((chains[a] for a in after[name]), default=0.0)
            for name in chains
        }
    longest = max(chains, key=lambda k: chains[k])
    wall_s = recipes[0][2].startup_s + max(work_s, chains[longest])
    # every experiment's scheduler records its results within the wall time: their mean rate
    needed = {c.name: c.results / max(wall_s, 1e-9) for c, _, _ in recipes}
    return {
        "nodes": nodes,
        "cores_per_node": cores,
        "cores": total,
        "wall_s": wall_s,
        "work_s": work_s,
        "longest_run_recipe": longest,
        "longest_run_s": chains[longest],
        "bound": "work" if work_s >= chains[longest] else "longest run",
        "max_results_per_s": max(needed.values()),
        "scheduler_bound": sorted(name for name, rate in needed.items() if rate > dispatch),
    }


def starts_from(grid: Any) -> set[str]:
    """The experiments whose snapshots `grid`'s runs start from."""
    return {r.init_from.experiment for r in grid.runs if r.init_from is not None}


def own_chain(name: str, recipes: list[tuple[RecipeCost, Any, Any]]) -> float:
    cost = next(c for c, _, _ in recipes if c.name == name)
    return cost.longest_run_s + cost.last_eval_s


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--configs", nargs="*", default=None, help="recipe files (default configs/thesis-*.yaml)"
    )
    parser.add_argument("--train-cpus", type=int, default=1)
    parser.add_argument("--nodes", type=int, nargs="*", default=[1, 4, 16, 64])
    parser.add_argument("--cores", type=int, default=16, help="cores per node")
    parser.add_argument("--dispatch-rate", type=float, default=DISPATCH_RATE)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    root = Path(__file__).resolve().parents[1]
    paths = (
        [Path(p) for p in args.configs] if args.configs else sorted((root / "configs").glob("thesis-*.yaml"))
    )
    priced = [price(p, args.train_cpus, args.dispatch_rate) for p in paths]
    rows = [
        [
            c.name,
            c.runs,
            f"{c.train_steps:,}",
            f"{c.snapshots:,}",
            f"{c.eval_steps:,}",
            f"{c.train_core_h:.2f} + {c.eval_core_h:.2f}",
            f"{c.wall_here_s / 3600:.2f} h ({c.wall_low_s / 3600:.2f}-{c.wall_high_s / 3600:.2f})",
            c.bound,
            f"{c.scheduler_cores:,.0f}",
        ]
        for c, _, _ in priced
    ]
    headers = ["recipe", "runs", "train steps", "snapshots", "eval steps", "core-h", "wall here", "bound"]
    print(table([*headers, "one scheduler's cores"], rows))
    full = [p for p in priced if not p[0].name.endswith("-mini")]
    clusters = [on_cluster(full, n, args.cores, args.dispatch_rate) for n in args.nodes]
    if full:
        core_h = sum(c.train_core_h + c.eval_core_h for c, _, _ in full)
        print(f"\nthe full recipes: {len(full)} experiments, {core_h:,.1f} core-hours here")
        print(
            table(
                ["nodes x cores", "wall", "bound", "longest run", "results/s (most)", "scheduler-bound"],
                [
                    [
                        f"{c['nodes']} x {c['cores_per_node']}",
                        f"{c['wall_s'] / 3600:.2f} h",
                        c["bound"],
                        f"{c['longest_run_recipe']} {c['longest_run_s'] / 3600:.2f} h",
                        f"{c['max_results_per_s']:.2f}",
                        ", ".join(c["scheduler_bound"]) or "none",
                    ]
                    for c in clusters
                ],
            )
        )
    doc = {
        "machine": machine(),
        "train_cpus": args.train_cpus,
        "dispatch_rate": args.dispatch_rate,
        "parallel_speedup_here": priced[0][2].speedup if priced else None,
        "startup_s": priced[0][2].startup_s if priced else None,
        "recipes": [dataclasses.asdict(c) for c, _, _ in priced],
        "clusters": clusters,
    }
    if args.json:
        write_json(args.json, doc)
    print(json.dumps(doc))


if __name__ == "__main__":
    main()
