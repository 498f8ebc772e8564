"""How well does choosing a snapshot on a surrogate validation task do? `orch select` on a real buffer.

    python bench/select_regret.py select-hopper-buffer                      # the default pairs
    python bench/select_regret.py EXP --pair 6:8 --sweep 5:6,7,8 --episodes 1 4 16   # --episodes 4: no sweep
    python bench/select_regret.py EXP --sweep 5:6,7,8 --json /tmp/select_regret.json

Runs `orch select EXP --validation V --targets T --episodes E --json` (in a subprocess, against the
experiment's database and store: `--db`/`--store` or $ORCH_DB_URL/$ORCH_STORE_URL) for every pair V:T
(hopper torso masses by default; `--env` and `--param` name other ones) at the reference budget
(`--reference`, default 4 episodes), and for the `--sweep` pairs at every `--episodes` budget. The
validation evaluations are the scheduler's and stay in the database, so a second run of this script
costs only the selects (each ~80 s on a loaded 2-core box: the scheduler and Ray start).

Printed: per pair, the regret (the oracle's held-out return minus the pick's) of the validation-chosen,
last and source-best snapshots of each configuration (its curve averaged over seeds) and the mean over
runs of the per-run regrets; Spearman's ρ of validation vs held-out return over all snapshots; and per
swept pair, the validation-chosen iteration of each configuration and run at each budget, with the
smallest budget from which the pick no longer changes. The held-out figure of a pair with several
targets is their mean (`orch select`'s "mean" row). `--json` writes all of it with each select's full
output, after every select; `--load FILE` prints the tables of such a file again (of the selects it
holds).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import machine, table, write_json

DEFAULT_PAIRS = ("5:6,7,8", "2:1", "6:8", "4:1,2,3,5,6,7,8", "3:1,2", "7:8")
DEFAULT_SWEEP = ("5:6,7,8", "2:1", "4:1,2,3,5,6,7,8")
RULES = ("validation", "last", "source")


def target_name(env: str, param: str, value: str) -> str:
    return f"{env}?{param}={value}"


def parse_pair(text: str, env: str, param: str) -> tuple[list[str], list[str]]:
    """ "5:6,7,8" -> ([hopper?torso_mass=5], [hopper?torso_mass=6, ...])."""
    if ":" not in text:
        raise SystemExit(f"bad pair {text!r}: expected VALIDATION:TARGET[,TARGET...], e.g. 5:6,7,8")
    left, right = text.split(":", 1)
    validation = [target_name(env, param, v.strip()) for v in left.split(",") if v.strip()]
    targets = [target_name(env, param, t.strip()) for t in right.split(",") if t.strip()]
    if not validation or not targets:
        raise SystemExit(f"bad pair {text!r}: give at least one validation and one held-out value")
    return validation, targets


def run_select(
    experiment: str, validation: list[str], targets: list[str], episodes: int, db_args: list[str]
) -> tuple[dict[str, Any], float]:
    """One `orch select ... --json`: (its JSON, wall seconds)."""
    cmd = [
        sys.executable,
        "-m",
        "orchestrator.cli",
        "select",
        experiment,
        "--validation",
        ",".join(validation),
        "--targets",
        ",".join(targets),
        "--episodes",
        str(episodes),
        "--json",
        *db_args,
    ]
    started = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, env=os.environ.copy())
    seconds = time.perf_counter() - started
    if done.returncode != 0:
        raise SystemExit(f"`{' '.join(cmd)}` failed ({done.returncode}): {done.stderr.strip()[-2000:]}")
    return json.loads(done.stdout), seconds


def headline(report: dict[str, Any]) -> str:
    """The held-out row a pair is judged on: the single target, or the mean over several."""
    return report["targets"][0] if len(report["targets"]) == 1 else "mean"


def summarise(report: dict[str, Any]) -> dict[str, Any]:
    """Per configuration (mean over seeds) and over runs: each rule's pick, return and regret."""
    row_target = headline(report)
    configurations = [r for r in report["configurations"] if r["target"] == row_target]
    runs = [r for r in report["runs"] if r["target"] == row_target]

    def rule_of(row: dict[str, Any], rule: str) -> dict[str, Any]:
        return row["picks"].get(rule, {})

    out_configs = []
    for row in configurations:
        out_configs.append(
            {
                "label": row["label"],
                "oracle": rule_of(row, "oracle"),
                **{rule: rule_of(row, rule) for rule in RULES},
                "validation_vs_target_rho": row["validation_vs_target_rho"],
                "source_vs_target_rho": row["source_vs_target_rho"],
            }
        )
    run_regret: dict[str, float | None] = {}
    for rule in RULES:
        values = [rule_of(r, rule).get("regret") for r in runs]
        finite = [v for v in values if v is not None]
        run_regret[rule] = sum(finite) / len(finite) if finite else None
    return {
        "target_row": row_target,
        "configurations": out_configs,
        "runs": [
            {
                "label": r["label"],
                **{rule: rule_of(r, rule) for rule in (*RULES, "oracle")},
                "validation_vs_target_rho": r["validation_vs_target_rho"],
            }
            for r in runs
        ],
        "mean_run_regret": run_regret,
        "rho_all_snapshots": report["correlation"].get(row_target, {}),
    }


def stable_from(picks: list[tuple[int, int | None]]) -> int | None:
    """[(episodes, picked iteration)] sorted by episodes -> the smallest budget from which it stays put."""
    if not picks:
        return None
    last = picks[-1][1]
    stable = picks[-1][0]
    for episodes, iteration in reversed(picks):
        if iteration != last:
            break
        stable = episodes
    return stable


def fmt_pick(p: dict[str, Any]) -> str:
    if not p:
        return "–"
    ret = p.get("target_return")
    reg = p.get("regret")
    ret_s = "–" if ret is None else f"{ret:,.0f}"
    reg_s = "–" if reg is None else f"{reg:,.0f}"
    return f"{p['iteration']}: {ret_s} ({reg_s})"


def fmt_num(x: float | None, digits: int = 0) -> str:
    return "–" if x is None else f"{x:,.{digits}f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("experiment")
    ap.add_argument("--pair", action="append", help=f"V:TARGETS (default: {' '.join(DEFAULT_PAIRS)})")
    ap.add_argument(
        "--sweep", action="append", help=f"pairs run at every --episodes (default: {' '.join(DEFAULT_SWEEP)})"
    )
    ap.add_argument("--episodes", type=int, nargs="+", default=[1, 2, 4, 8, 16])
    ap.add_argument("--reference", type=int, default=4, help="the budget every pair runs at")
    ap.add_argument("--env", default="hopper")
    ap.add_argument("--param", default="torso_mass")
    ap.add_argument("--db")
    ap.add_argument("--store")
    ap.add_argument("--json", type=Path, help="write the results here")
    ap.add_argument("--load", type=Path, help="print the tables of an earlier --json file; runs nothing")
    args = ap.parse_args(argv)
    if args.reference < 1 or any(e < 1 for e in args.episodes):
        raise SystemExit("episodes must be >= 1")
    if args.load is not None:
        results = json.loads(args.load.read_text())
        print_tables(results, args.reference)
        return 0

    db_args = [*(["--db", args.db] if args.db else []), *(["--store", args.store] if args.store else [])]
    pair_texts = list(dict.fromkeys(args.pair or DEFAULT_PAIRS))
    sweep_texts = list(dict.fromkeys(args.sweep if args.sweep is not None else DEFAULT_SWEEP))
    results: dict[str, Any] = {"machine": machine(), "experiment": args.experiment, "pairs": {}}

    def record(pair: str, episodes: int) -> None:
        slot = results["pairs"].setdefault(pair, {"by_episodes": {}})
        key = str(episodes)
        if key in slot["by_episodes"]:
            return
        validation, targets = parse_pair(pair, args.env, args.param)
        report, seconds = run_select(args.experiment, validation, targets, episodes, db_args)
        slot["validation"], slot["targets"] = validation, targets
        slot["by_episodes"][key] = {
            "seconds": round(seconds, 1),
            "summary": summarise(report),
            "report": report,
        }
        print(f"  {pair} at {episodes} episodes: {seconds:.0f} s", file=sys.stderr, flush=True)
        if args.json:
            write_json(args.json, results)

    for pair in pair_texts:
        record(pair, args.reference)
    for pair in sweep_texts:
        for episodes in sorted(set(args.episodes)):
            record(pair, episodes)
    print_tables(results, args.reference)
    if args.json:
        write_json(args.json, results)
    return 0


def print_tables(results: dict[str, Any], reference: int) -> None:
    """The regret table at the reference budget and the stability table of every pair with several
    budgets; the stability verdicts are stored in `results` too."""
    rows = []
    for pair, slot in results["pairs"].items():
        if str(reference) not in slot["by_episodes"]:
            continue
        summary = slot["by_episodes"][str(reference)]["summary"]
        for c in summary["configurations"]:
            rows.append(
                [
                    pair,
                    c["label"],
                    fmt_pick(c["oracle"]).split(" (")[0],
                    *(fmt_pick(c[rule]) for rule in RULES),
                    *(fmt_num(summary["mean_run_regret"][rule]) for rule in RULES),
                    fmt_num(summary["rho_all_snapshots"].get("rho"), 2),
                    fmt_num(c["source_vs_target_rho"], 2),
                ]
            )
    print(f"# {results['experiment']}: regret at {reference} validation episodes (several targets: mean)")
    print("# picks are `iteration: held-out return (regret)`; run regret: the mean over runs of each run's")
    headers = [
        "val:targets",
        "configuration",
        "oracle",
        "validation-best",
        "last",
        "source-best",
        "run regret val",
        "run regret last",
        "run regret src",
        "rho val/tgt",
        "rho src/tgt",
    ]
    print(table(headers, rows))

    stab_rows = []
    for pair, slot in results["pairs"].items():
        budgets = sorted(int(e) for e in slot["by_episodes"])
        if len(budgets) < 2:
            continue
        per_candidate: dict[str, list[tuple[int, int | None, float | None]]] = {}
        for episodes in budgets:
            summary = slot["by_episodes"][str(episodes)]["summary"]
            for c in [*summary["configurations"], *summary["runs"]]:
                p = c["validation"]
                per_candidate.setdefault(c["label"], []).append(
                    (episodes, p.get("iteration"), p.get("regret"))
                )
        for label, picks in per_candidate.items():
            stable = stable_from([(e, it) for e, it, _ in picks])
            slot.setdefault("stable_from_episodes", {})[label] = stable
            stab_rows.append(
                [
                    pair,
                    label,
                    "  ".join(f"{e}: {it} ({fmt_num(r)})" for e, it, r in picks),
                    "–" if stable is None else stable,
                ]
            )
    if stab_rows:
        print()
        print("# validation-chosen iteration (regret) by validation episodes; stable from: the smallest")
        print("# budget from which the pick equals the largest budget's")
        print(table(["val:targets", "candidates", "episodes: iteration (regret)", "stable from"], stab_rows))


if __name__ == "__main__":
    raise SystemExit(main())
