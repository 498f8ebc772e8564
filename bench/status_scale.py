"""`orch status` on a big results database (targets: under 1 s with 1M episode rows, under 2 s for
`orch status EXP` on an experiment of 10^5 runs).

    python bench/status_scale.py                 # build a 1M-episode database in a temp dir, time status
    python bench/status_scale.py --quick         # 100k episodes
    python bench/status_scale.py --keep big.db   # keep the database (reused if it exists)
    python bench/status_scale.py --runs 100000 --targets 2 --eval-episodes 2 --episodes 100000
                                                 # an experiment of 100k runs: `orch status EXP` < 2 s

The database is a thesis-sized grid: 4 algorithms x 4 clips x 3 seeds = 48 runs, 14 target envs,
32 episodes per evaluation, as many snapshots per run as the episode count needs (~47 for 1M), an
adversary snapshot beside each protagonist one for the RARL family, a train_metrics row per iteration
(a snapshot every 10), plus two small finished experiments. Rows are inserted with plain sqlite3 into
the schema `db.session.Database` creates. `--runs N` makes the big experiment N runs (the same 16
configurations, N/16 seeds; each run's config_json a full resolved config, as a submit writes it), and
`--targets` / `--eval-episodes` shrink its evaluations so that 10^5 runs build in a minute.

Timed, each the median of `--repeat` runs: `experiment_summaries` in-process (all experiments, and
one with its runs), and the command itself in a fresh process (`orch status`, `orch status NAME
--json`), interpreter start-up and imports included; `orch status --help` shows what start-up alone
costs. The last line is a JSON object; `status_seconds` is the slower of the two commands.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import machine

ALGORITHMS = ("ppo", "rarl", "sc-rarl", "acc-rarl")
CLIPS = (0.01, 0.025, 0.1, 0.2)
SEEDS = (0, 1, 2)
TARGETS = 14
EPISODES = 32
SNAPSHOT_EVERY = 10
NAME = "thesis-hopper"
NOW = "2026-01-01 00:00:00.000000"


def build(
    path: Path, episodes: int, runs: int | None = None, targets: int = TARGETS, eval_episodes: int = EPISODES
) -> dict[str, int]:
    """Create the database at `path`; returns its row counts."""
    from db.session import Database

    Database(f"sqlite:///{path}").engine.dispose()
    runs = runs or len(ALGORITHMS) * len(CLIPS) * len(SEEDS)
    snapshots_per_run = math.ceil(episodes / (runs * targets * eval_episodes))
    while _protagonist_snapshots(runs, snapshots_per_run) * targets * eval_episodes < episodes:
        snapshots_per_run += 1
    conn = sqlite3.connect(path)
    conn.execute("PRAGMA journal_mode=WAL")
    conn.execute("PRAGMA synchronous=OFF")
    with conn:
        conn.executemany(
            "INSERT INTO target_envs (id, name, base, params_json) VALUES (?, ?, 'hopper', '{}')",
            [(t, f"hopper?torso_mass={t}") for t in range(1, TARGETS + 1)],
        )
        _experiment(conn, 1, NAME, "running", runs, snapshots_per_run, targets, eval_episodes)
        _experiment(conn, 2, "quickstart", "finished", 2, 5, 3)
        _experiment(conn, 3, "humanoid-pilot", "finished", 3, 4, 2)
    conn.execute("ANALYZE")
    counts = {
        t: conn.execute(f"SELECT count(*) FROM {t}").fetchone()[0]
        for t in ("experiments", "runs", "train_metrics", "snapshots", "evaluations", "episodes")
    }
    conn.close()
    return counts


def _progress(k: int, iterations: int) -> int:
    """Iterations done by the k-th run: every fifth is halfway, the rest finished."""
    return iterations if k % 5 else iterations // 2


def _protagonist_snapshots(runs: int, snapshots: int) -> int:
    iterations = snapshots * SNAPSHOT_EVERY
    return sum(_progress(k, iterations) // SNAPSHOT_EVERY for k in range(runs))


def _config(algorithm: str, clip: float, seed: int) -> str:
    from workers.config import TrainConfig

    return TrainConfig(algorithm=algorithm, clip=clip, seed=seed).to_json()


def _experiment(
    conn: sqlite3.Connection,
    exp_id: int,
    name: str,
    status: str,
    runs: int,
    snapshots: int,
    targets: int,
    eval_episodes: int = EPISODES,
) -> None:
    conn.execute(
        "INSERT INTO experiments (id, name, spec_yaml, source, evaluate_json, created_at, status) "
        "VALUES (?, ?, '', 'hopper', '{}', ?, ?)",
        (exp_id, name, NOW, status),
    )
    conn.executemany(
        "INSERT INTO experiment_targets (experiment_id, target_env_id) VALUES (?, ?)",
        [(exp_id, t) for t in range(1, targets + 1)],
    )
    iterations = snapshots * SNAPSHOT_EVERY
    grid = [(a, c, s) for a in ALGORITHMS for c in CLIPS for s in SEEDS][:runs]
    if runs > len(grid):  # --runs: as many seeds as it takes
        seeds = range(math.ceil(runs / (len(ALGORITHMS) * len(CLIPS))))
        grid = [(a, c, s) for s in seeds for a in ALGORITHMS for c in CLIPS][:runs]
    run_base = conn.execute("SELECT coalesce(max(id), 0) FROM runs").fetchone()[0]
    run_rows = []
    for k, (algorithm, clip, seed) in enumerate(grid):
        done = _progress(k, iterations)
        run_rows.append(
            (run_base + k + 1, exp_id, f"{exp_id}-{k}", algorithm, clip, seed, _config(algorithm, clip, seed),
             "finished" if done == iterations else "running", 1, done, iterations * 2,
             done * 2048, iterations * 2 * 2048, snapshots * (2 if algorithm != "ppo" else 1) * 2, NOW)
        )  # fmt: skip
    conn.executemany(
        "INSERT INTO runs (id, experiment_id, key, algorithm, clip, seed, config_json, status, attempts, "
        "iterations_done, total_iterations, timesteps_done, total_timesteps, planned_snapshots, started_at) "
        "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
        run_rows,
    )
    conn.executemany(
        "INSERT INTO train_metrics (run_id, iteration, phase, timesteps, train_return) "
        "VALUES (?, ?, 'protagonist', ?, 1.0)",
        [(r[0], i, i * 2048) for r in run_rows for i in range(1, r[9] + 1)],
    )
    snap_id = conn.execute("SELECT coalesce(max(id), 0) FROM snapshots").fetchone()[0]
    eval_id = conn.execute("SELECT coalesce(max(id), 0) FROM evaluations").fetchone()[0]
    snaps, evals, episodes = [], [], []
    for r in run_rows:
        roles = ("protagonist", "adversary") if r[3] != "ppo" else ("protagonist",)
        for j in range(1, r[9] // SNAPSHOT_EVERY + 1):
            for role in roles:
                snap_id += 1
                snaps.append((snap_id, r[0], role, j * SNAPSHOT_EVERY, j * SNAPSHOT_EVERY * 2048, NOW))
                if role != "protagonist":
                    continue
                for t in range(1, targets + 1):
                    eval_id += 1
                    evals.append((eval_id, snap_id, t, eval_episodes, NOW))
                    episodes.extend((eval_id, seed, 0, 100.0 + seed, 1000) for seed in range(eval_episodes))
    conn.executemany(
        "INSERT INTO snapshots (id, run_id, role, iteration, timesteps, train_return, uri, sha256, bytes, "
        "created_at) VALUES (?, ?, ?, ?, ?, 1.0, 'file://x', '0', 1, ?)",
        snaps,
    )
    conn.executemany(
        "INSERT INTO evaluations (id, snapshot_id, target_env_id, episodes, mean_return, std_return, "
        "mean_length, status, created_at) VALUES (?, ?, ?, ?, 100.0, 10.0, 1000.0, 'ok', ?)",
        evals,
    )
    conn.executemany(
        "INSERT INTO episodes (evaluation_id, seed, episode, return, length, complete) "
        "VALUES (?, ?, ?, ?, ?, 1)",
        episodes,
    )
    conn.execute(
        "INSERT INTO schedulers (experiment_id, host, pid, started_at, heartbeat_at) "
        "VALUES (?, 'h', 1, ?, ?)",
        (exp_id, NOW, NOW),
    )


def child_cpu_seconds(fn: Callable[[], object], repeat: int) -> float:
    """Median CPU time (user + system) of the child process `fn` runs: steadier than wall time when
    other work loads the machine."""
    times = []
    for _ in range(repeat):
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        fn()
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        times.append(after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime)
    return statistics.median(times)


def median_seconds(fn: Callable[[], object], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main(argv: list[str] | None = None) -> dict[str, object]:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--episodes", type=int, default=1_000_000, help="episode rows to build (at least)")
    parser.add_argument("--quick", action="store_true", help="100k episode rows")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--keep", type=Path, help="database file to build (or reuse if it exists)")
    parser.add_argument("--runs", type=int, help="runs of the big experiment (default 48)")
    parser.add_argument("--targets", type=int, default=TARGETS, help="its targets (at most 14)")
    parser.add_argument("--eval-episodes", type=int, default=EPISODES, help="episodes per evaluation")
    args = parser.parse_args(argv)
    if args.quick:
        args.episodes = 100_000
    info = machine()

    from db.queries import experiment_summaries
    from db.session import Database

    with tempfile.TemporaryDirectory() as tmp:
        path = args.keep or Path(tmp) / "big.db"
        build_seconds = 0.0
        if not path.exists():
            start = time.perf_counter()
            build(path, args.episodes, args.runs, min(args.targets, TARGETS), args.eval_episodes)
            build_seconds = time.perf_counter() - start
        url = f"sqlite:///{path}"
        conn = sqlite3.connect(path)
        counts = {
            t: conn.execute(f"SELECT count(*) FROM {t}").fetchone()[0]
            for t in ("runs", "snapshots", "evaluations", "episodes")
        }
        conn.close()
        print(f"database: {counts} (built in {build_seconds:.1f} s)", flush=True)

        database = Database(url, create=False)

        def summaries(name: str | None) -> Callable[[], object]:
            def run() -> object:
                with database.session() as s:
                    return experiment_summaries(s, name, with_runs=name is not None)

            return run

        in_process_all = median_seconds(summaries(None), args.repeat)
        in_process_one = median_seconds(summaries(NAME), args.repeat)
        database.dispose()

        env = {**os.environ, "ORCH_DB_URL": url}

        def cli(*extra: str) -> Callable[[], object]:
            command = [sys.executable, "-m", "orchestrator.cli", "status", *extra]
            return lambda: subprocess.run(command, env=env, check=True, capture_output=True)

        cli_all = median_seconds(cli(), args.repeat)
        cli_one = median_seconds(cli(NAME, "--json"), args.repeat)
        cli_one_cpu = child_cpu_seconds(cli(NAME, "--json"), args.repeat)
        help_command = [sys.executable, "-m", "orchestrator.cli", "status", "--help"]
        startup = median_seconds(
            lambda: subprocess.run(help_command, check=True, capture_output=True), args.repeat
        )
    print(
        f"experiment_summaries: all {in_process_all * 1e3:.0f} ms, {NAME} with runs "
        f"{in_process_one * 1e3:.0f} ms; `orch status` {cli_all:.2f} s, `orch status {NAME} --json` "
        f"{cli_one:.2f} s ({cli_one_cpu:.2f} s CPU); `orch status --help` (start-up and imports, "
        f"no database) {startup:.2f} s",
        flush=True,
    )
    result = {
        **info,
        "bench": "status_scale",
        **{f"{t}_rows": n for t, n in counts.items()},
        "build_seconds": round(build_seconds, 1),
        "summaries_all_seconds": round(in_process_all, 4),
        "summaries_one_seconds": round(in_process_one, 4),
        "cli_status_seconds": round(cli_all, 3),
        "cli_status_one_json_seconds": round(cli_one, 3),
        "cli_status_one_json_cpu_seconds": round(cli_one_cpu, 3),
        "cli_startup_seconds": round(startup, 3),
        "loadavg_at_end": [round(x, 2) for x in os.getloadavg()],
        "status_seconds": round(max(cli_all, cli_one), 3),
    }
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
