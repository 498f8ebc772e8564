"""Compare learning results of several codes on one configuration: per seed, IQM with intervals, tests.

    python bench/learning_compare.py current=current.json earliest=early.json sb3=sb3.json
    python bench/learning_compare.py current=a.json earliest=b.json --config thesis --json cmp.json
    python bench/learning_compare.py orch=h1.json,h2.json sb3=s1.json,s2.json --config humanoid
    python bench/learning_compare.py orch=both.json:orch sb3=both.json:sb3   # a --sb3 run's file

Each NAME=FILE is a results file of `bench/learning.py` (runs of other configurations are ignored),
or several, comma-separated, holding different seeds of one code; FILE...:IMPL takes only the runs of
one implementation (orch or sb3), as a file written with `--sb3` holds both. For
the last snapshot's return and each run's best snapshot: every seed's value, the mean, and the IQM
with a 95% stratified-bootstrap interval (`orchestrator.analysis`, the report's own functions; one
task, the seeds as its runs). Then for every pair of codes a two-sided
permutation test of the difference in mean and in IQM: exact (every relabelling of the seeds) up to
200,000 relabellings, else over 100,000 random ones (`orchestrator.analysis.permutation_test`); the
table says which.
"""

from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import table, write_json

ANY = "*"
"""`--config *`: each file's one setting, whatever it is (comparing settings rather than codes)"""
MEASURES = {"last_return": "last snapshot", "best_return": "best snapshot"}


def load(spec: str, config: str) -> tuple[str, dict[int, dict[str, Any]]]:
    """NAME=FILE[,FILE...][:IMPL] → (NAME, {seed: run}) for the runs of `config` (and of IMPL, if
    given) in the files: runs of one code may be split over several invocations of bench/learning.py,
    e.g. seeds run in separate sessions."""
    import json

    name, sep, paths = spec.partition("=")
    paths, colon, impl = paths.partition(":")
    if not sep or not name or not paths or (colon and not impl):
        raise SystemExit(f"error: expected NAME=FILE[,FILE...][:IMPL], got {spec!r}")
    by_seed: dict[int, dict[str, Any]] = {}
    for path in paths.split(","):
        every = json.loads(Path(path).read_text())["runs"]
        settings = sorted({r["run"].get("setting", r["run"]["config"]) for r in every})
        if config == ANY:
            if len(settings) > 1:
                raise SystemExit(f"error: {path} holds several settings ({', '.join(settings)}): name one")
            runs = every
        else:
            runs = [r for r in every if r["run"].get("setting", r["run"]["config"]) == config]
        impls = sorted({r["run"]["impl"] for r in runs})
        if not impl and len(impls) > 1:
            raise SystemExit(
                f"error: {path} holds runs of {' and '.join(impls)}; say which, e.g. {name}={path}:{impls[0]}"
            )
        for r in runs:
            if impl and r["run"]["impl"] != impl:
                continue
            if r["run"]["seed"] in by_seed:
                raise SystemExit(f"error: {name} has seed {r['run']['seed']} twice ({paths})")
            by_seed[r["run"]["seed"]] = r
    if not by_seed:
        of = f" by {impl}" if impl else ""
        raise SystemExit(f"error: {paths} has no run of config {config!r}{of}")
    return name, by_seed


def compare(codes: dict[str, dict[int, dict[str, Any]]], reps: int) -> dict[str, Any]:
    from orchestrator import analysis as an

    summary: dict[str, Any] = {"codes": {}, "tests": []}
    for name, runs in codes.items():
        entry: dict[str, Any] = {"seeds": sorted(runs)}
        for measure in MEASURES:
            values = [runs[s][measure] for s in sorted(runs)]
            interval = an.iqm_interval([values], reps=reps)
            entry[measure] = {
                "values": values,
                "mean": sum(values) / len(values),
                "iqm": interval.point,
                "iqm_low": interval.low,
                "iqm_high": interval.high,
            }
        entry["train_s"] = sum(r["train_s"] for r in runs.values()) / len(runs)
        summary["codes"][name] = entry
    for a, b in itertools.combinations(codes, 2):
        for measure in MEASURES:
            x, y = summary["codes"][a][measure]["values"], summary["codes"][b][measure]["values"]
            for statistic in ("mean", "iqm"):
                t = an.permutation_test(x, y, statistic=statistic)
                summary["tests"].append(
                    {
                        "a": a,
                        "b": b,
                        "measure": measure,
                        "statistic": statistic,
                        "difference": t.difference,
                        "pvalue": t.pvalue,
                        "permutations": t.permutations,
                        "exact": t.exact,
                    }
                )
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("files", nargs="+", metavar="NAME=FILE")
    parser.add_argument(
        "--config",
        default="thesis",
        help="the configuration compared, with its --set overrides as bench/learning.py labels it "
        '(e.g. "thesis16 batch_size=32 reward_scale=0.1"), or * for each file\'s one setting, to '
        "compare settings with each other",
    )
    parser.add_argument("--bootstrap-reps", type=int, default=10_000)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    codes = dict(load(spec, args.config) for spec in args.files)
    summary = compare(codes, args.bootstrap_reps)

    seeds = sorted(set().union(*(runs.keys() for runs in codes.values())))
    for measure, title in MEASURES.items():
        print(f"{title} return, deterministic evaluation, config {args.config}:")
        rows = []
        for name, runs in codes.items():
            e = summary["codes"][name][measure]
            per_seed = [f"{runs[s][measure]:.0f}" if s in runs else "-" for s in seeds]
            ci = f"{e['iqm']:.0f} [{e['iqm_low']:.0f}, {e['iqm_high']:.0f}]"
            rows.append([name, *per_seed, f"{e['mean']:.0f}", ci])
        print(table(["code", *(f"s{s}" for s in seeds), "mean", "IQM [95% CI]"], rows))
        print()
    print("two-sided permutation tests:")
    print(
        table(
            ["a", "b", "measure", "statistic", "a - b", "p", "relabellings"],
            [
                [
                    t["a"],
                    t["b"],
                    MEASURES[t["measure"]],
                    t["statistic"],
                    f"{t['difference']:.0f}",
                    f"{t['pvalue']:.4f}",
                    f"{'all' if t['exact'] else 'random'} {t['permutations']:,}",
                ]
                for t in summary["tests"]
            ],
        )
    )
    if args.json is not None:
        write_json(args.json, {"argv": sys.argv[1:], "config": args.config, **summary})
    return 0


if __name__ == "__main__":
    sys.exit(main())
