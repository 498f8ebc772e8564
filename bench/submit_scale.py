"""`orch submit` of a 10,000-run grid: validated and recorded in under 10 s.

    python bench/submit_scale.py                # 10,000 runs
    python bench/submit_scale.py --runs 3000    # any multiple of 100

The grid is 10 clips x 10 learning rates x runs/100 seeds of a tiny PPO budget with two targets.
Timed, each the median of `--repeat` runs:
- `load_grid`: parse and validate the file, expand it into runs (in-process);
- `record_grid`: the same grid recorded into a fresh SQLite database, and again into that database
  (a resubmit that adds nothing), what `orch submit` does before it starts the scheduler;
- `orch submit GRID --dry-run --json` in a fresh process: start-up, imports, validation and the
  cost estimate (which steps an env for 0.5 s to measure its rate) included.
`labels_seconds` times `configuration_labels` over the runs' configs (what `orch status EXP` labels).
The last line is a JSON object; `submit_seconds` is load + first record.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import machine


def grid_text(runs: int) -> str:
    if runs % 100:
        raise SystemExit("--runs must be a multiple of 100")
    clips = ", ".join(f"{0.01 * (i + 1):.2f}" for i in range(10))
    lrs = ", ".join(f"{1e-4 * (i + 1):.1e}" for i in range(10))
    seeds = ", ".join(str(i) for i in range(runs // 100))
    return f"""name: submit-scale
source: hopper
train:
  algorithm: ppo
  clip: [{clips}]
  lr: [{lrs}]
  seed: [{seeds}]
  num_envs: 1
  horizon: 64
  batch_size: 64
  total_timesteps: 128
  snapshot_every: 1
evaluate:
  episodes: 2
  steps_per_seed: 100
  targets: [hopper, "hopper?torso_mass=2"]
"""


def timed(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> tuple[float, Any]:
    start = time.perf_counter()
    result = fn(*args, **kwargs)
    return time.perf_counter() - start, result


def main(argv: list[str] | None = None) -> dict[str, object]:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--runs", type=int, default=10_000)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args(argv)
    info = machine()

    from db.session import Database
    from orchestrator.experiments import record_grid
    from orchestrator.grid.labels import configuration_labels
    from orchestrator.grid.spec import load_grid

    load_times, record_times, again_times, label_times = [], [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        grid_path = Path(tmp) / "scale.yaml"
        grid_path.write_text(grid_text(args.runs))
        for i in range(args.repeat):
            seconds, grid = timed(load_grid, grid_path)
            load_times.append(seconds)
            assert len(grid.runs) == args.runs
            database = Database(f"sqlite:///{tmp}/orch-{i}.db")
            seconds, outcome = timed(record_grid, database, grid)
            record_times.append(seconds)
            assert outcome.new_runs == args.runs
            seconds, outcome = timed(record_grid, database, grid)
            again_times.append(seconds)
            assert outcome.new_runs == 0
            database.dispose()
            seconds, labels = timed(configuration_labels, [r.config for r in grid.runs])
            label_times.append(seconds)
            assert len(set(labels)) == 100

        env = {
            **os.environ,
            "ORCH_DB_URL": f"sqlite:///{tmp}/dry.db",
            "ORCH_STORE_URL": f"file://{tmp}/store",
        }
        command = [sys.executable, "-m", "orchestrator.cli", "submit", str(grid_path), "--dry-run", "--json"]
        dry_times = []
        for _ in range(args.repeat):
            seconds, done = timed(subprocess.run, command, env=env, check=True, capture_output=True)
            dry_times.append(seconds)
        dry = json.loads(done.stdout)
        assert dry["runs"] == args.runs

    load_s, record_s = statistics.median(load_times), statistics.median(record_times)
    result = {
        **info,
        "bench": "submit_scale",
        "runs": args.runs,
        "load_grid_seconds": round(load_s, 3),
        "record_grid_seconds": round(record_s, 3),
        "record_again_seconds": round(statistics.median(again_times), 3),
        "labels_seconds": round(statistics.median(label_times), 3),
        "cli_dry_run_seconds": round(statistics.median(dry_times), 3),
        "submit_seconds": round(load_s + record_s, 3),
        "loadavg_at_end": [round(x, 2) for x in os.getloadavg()],
    }
    print(
        f"{args.runs:,} runs: load_grid {load_s:.2f} s, record_grid {record_s:.2f} s "
        f"(again {result['record_again_seconds']} s), labels {result['labels_seconds']} s, "
        f"`orch submit --dry-run --json` {result['cli_dry_run_seconds']} s",
        flush=True,
    )
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
