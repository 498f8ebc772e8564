"""A fresh process to a trainer's first finished iteration: what every new training worker pays.

    python bench/trainer_startup.py                          # this tree, 3 times
    python bench/trainer_startup.py --against 50418d5        # alternating with another commit
    python bench/trainer_startup.py --repeat 5 --json startup.json

Each measurement is a fresh interpreter (one torch thread, as a worker runs) that imports
`workers.train`, builds a `Trainer` (16 Hopper envs in two env groups, so one env process is forked
and runs the critic's update, as on 2 cores), and trains one iteration of 16 × 64 steps, one epoch.
Printed per run: the imports, the build, the first iteration, the total, and whether `torch._dynamo`
was imported. With `--against` the other commit is checked out in a temporary worktree and the two
alternate run by run, so both see the same minutes of the machine.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import commit_of, machine, table, worktree, write_json

ROOT = Path(__file__).resolve().parents[1]
PHASES = ("imports_s", "build_s", "first_iteration_s", "total_s")

PROBE = """
import json, sys, tempfile, time
t0 = time.perf_counter()
from workers.config import TrainConfig
from workers.train import Trainer
t1 = time.perf_counter()
config = TrainConfig(num_envs=16, horizon=64, batch_size=32, epochs=1, total_timesteps=2048)
with tempfile.TemporaryDirectory() as store:
    trainer = Trainer(config, "file://" + store)
    t2 = time.perf_counter()
    trainer.run_iterations(1)
    t3 = time.perf_counter()
    trainer.close()
print(json.dumps({"imports_s": t1 - t0, "build_s": t2 - t1, "first_iteration_s": t3 - t2,
                  "total_s": t3 - t0, "dynamo": "torch._dynamo" in sys.modules}))
"""


def probe(tree: Path) -> dict[str, Any]:
    """One fresh interpreter running `PROBE` on the code of `tree`."""
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    with tempfile.TemporaryDirectory() as cwd:
        out = subprocess.run(
            [sys.executable, "-c", PROBE], env=env, cwd=cwd, capture_output=True, text=True, check=True
        )
    result: dict[str, Any] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


def summary(runs: list[dict[str, Any]]) -> dict[str, Any]:
    return {
        **{f"median_{k}": statistics.median(r[k] for r in runs) for k in PHASES},
        **{f"range_{k}": [min(r[k] for r in runs), max(r[k] for r in runs)] for k in PHASES},
        "dynamo": any(r["dynamo"] for r in runs),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--against", default=None, help="another commit, run alternately with this tree")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    if args.repeat < 1:
        print("error: --repeat must be at least 1", file=sys.stderr)
        return 2
    trees: dict[str, Path] = {"this tree": ROOT}
    commit = None
    if args.against is not None:
        commit = commit_of(args.against)
        if commit is None:
            print(f"error: {args.against!r} is not a commit of this repository", file=sys.stderr)
            return 2
    runs: dict[str, list[dict[str, Any]]] = {}
    with tempfile.TemporaryDirectory(prefix="orch-startup-") as tmp, contextlib.ExitStack() as stack:
        if commit is not None:
            trees = {args.against: stack.enter_context(worktree(commit, Path(tmp) / "other")), **trees}
        runs = {name: [] for name in trees}
        for _ in range(args.repeat):
            for name, tree in trees.items():
                r = probe(tree)
                runs[name].append(r)
                phases = "  ".join(f"{k} {r[k]:.2f}" for k in PHASES)
                print(f"{name}: {phases}  dynamo {r['dynamo']}", flush=True)
    summaries = {name: summary(r) for name, r in runs.items()}
    print(
        table(
            ["code", *(f"median {k}" for k in PHASES), "dynamo"],
            [
                [name, *(f"{s[f'median_{k}']:.2f}" for k in PHASES), s["dynamo"]]
                for name, s in summaries.items()
            ],
        )
    )
    if args.json is not None:
        record = {"machine": machine(), "argv": sys.argv[1:], "runs": runs, "summary": summaries}
        write_json(args.json, record)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
