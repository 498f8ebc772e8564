"""How fast the scheduler dispatches and records results when the jobs themselves cost nothing.

    python bench/dispatch_rate.py                      # SQLite and PostgreSQL, ~3 min on 2 cores
    python bench/dispatch_rate.py --db sqlite --profile
    python bench/dispatch_rate.py --runs 4 --iterations 100 --targets 4

The real event loop (`orchestrator.scheduler.Scheduler`), recorder and database, on a Ray instance
started here that claims `--cpus` CPUs (256 by default), with the jobs swapped for trivial ones: a
training actor whose iteration returns at once an `IterationResult` with every metric (and a snapshot
record every `snapshot_every` iterations), an evaluation task that returns at once one
`SnapshotEvaluation` per snapshot with `episodes` episode rows (32 under the default protocol). What
is left is the scheduler's own work: planning slots, submitting to Ray, waiting and fetching, building
rows and committing them.

Two phases per database:

- **train**: the grid's runs train (trivial iterations) while their snapshots are evaluated as they
  appear, as in an experiment: training iterations/s and evaluation results/s together.
- **evaluate**: the same experiment with its evaluations deleted and its runs finished, so the
  scheduler has only evaluations to do (as `orch resume` after training): evaluation results/s.

Rates are over the window from the scheduler's first recorded result to its last (`*_per_s`), and over
the whole `Scheduler.run` including loading and Ray set-up (`*_per_s_whole`). `--profile` runs the
evaluate phase once more under cProfile and prints where the scheduler's time goes. `*_per_cpu_s`
divide by the scheduler process's own CPU time instead: on a machine loaded by other work the wall rate
says how much CPU the scheduler got, this what a core of its own gives it (Ray's raylet and GCS run
beside it and are not counted).

PostgreSQL is a throw-away server started as the tests start theirs (`tests/services.py`, fsync off).
The last line printed is a JSON object with every figure.
"""

from __future__ import annotations

import argparse
import contextlib
import cProfile
import io
import json
import logging
import os
import pstats
import shutil
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from bench.common import machine, table

TARGET_EVALS_PER_S = 200.0

GRID = """
name: dispatch
source: hopper
train:
  algorithm: ppo
  seed: {seeds}
  num_envs: 1
  horizon: 64
  batch_size: 64
  epochs: 1
  total_timesteps: {timesteps}
  snapshot_every: {snapshot_every}
evaluate:
  episodes: {episodes}
  steps_per_seed: 100
  batch: {batch}
  targets: {targets}
"""


# --- the trivial jobs (run in Ray's workers) -------------------------------------------------------


class TrivialTrainer:
    """A training actor whose every iteration returns at once what a real one returns."""

    def __init__(self, config: Any, store_url: str, resume_uri: str | None, init: Any = None) -> None:
        self.iteration = 0
        self.per_iteration = config.num_envs * config.horizon
        self.snapshot_every = config.snapshot_every
        self.seed = config.seed

    def run_iterations(self, n: int) -> list[Any]:
        from workers.jobs import IterationResult, SnapshotRecord

        out = []
        for _ in range(n):
            self.iteration += 1
            i, steps = self.iteration, self.iteration * self.per_iteration
            metrics = {
                "train_return": 100.0 + i,
                "train_length": 50.0,
                "policy_loss": -0.01,
                "value_loss": 12.5,
                "entropy": 2.8,
                "approx_kl": 0.004,
                "clip_fraction": 0.08,
                "clip": 0.2,
                "lr": 3e-4,
                "steps_per_s": 30_000.0,
                "grad_norm": 0.7,
                "explained_variance": 0.5,
            }
            snaps: tuple[Any, ...] = ()
            if i % self.snapshot_every == 0:
                uri = f"file:///nonexistent/seed{self.seed}/it{i}.pt"
                snaps = (SnapshotRecord("protagonist", i, steps, 100.0 + i, uri, "0" * 64, 40_000),)
            out.append(IterationResult(i, steps, metrics, snaps))
        return out

    def node(self) -> str:
        return "bench/trivial"


def trivial_evaluate(
    store_url: str, snapshots: Sequence[Any], target: str, episodes: int, steps_per_seed: int, det: bool
) -> list[Any]:
    """What `workers.evaluate.evaluate` returns, at once: `episodes` episode rows per snapshot."""
    from workers.jobs import EpisodeResult, SnapshotEvaluation

    out = []
    for snap in snapshots:
        eps = tuple(
            EpisodeResult(
                seed=k, episode=0, return_=float(snap.snapshot_id % 97 + k), length=100, complete=True
            )
            for k in range(episodes)
        )
        mean = sum(e.return_ for e in eps) / len(eps)
        std = (sum((e.return_ - mean) ** 2 for e in eps) / len(eps)) ** 0.5
        out.append(SnapshotEvaluation(snap.snapshot_id, target, eps, mean, std, 100.0, node="bench/trivial"))
    return out


def warm_worker() -> int:
    """Import what the trivial jobs import (torch, through the workers' modules), then hold the worker
    a moment so that the next warm-up call starts another."""
    import workers.evaluate
    import workers.train  # noqa: F401

    time.sleep(1.0)
    return os.getpid()


def warm_up(workers: int) -> int:
    """Start `workers` Ray worker processes with their imports done, before anything is timed."""
    import ray

    fn = ray.remote(num_cpus=1)(warm_worker)
    return len(set(ray.get([fn.remote() for _ in range(workers)])))


def trivial_backend() -> Any:
    from orchestrator.scheduler.backend import RayBackend

    class TrivialBackend(RayBackend):
        """The Ray backend with the trivial jobs: same submission, waiting and fetching."""

        def start(self) -> float:
            import ray

            from workers.host import TrainerHost

            # the real actor (a warm pool's TrainerHost) around the trivial trainer
            self._actor_cls = ray.remote(num_cpus=1, max_restarts=0)(TrainerHost)
            self._trainer_factory = TrivialTrainer
            self._eval_fn = ray.remote(num_cpus=1, max_retries=2)(trivial_evaluate)
            return float(ray.cluster_resources().get("CPU", 1.0))

    return TrivialBackend(None)


# --- the scheduler's run, timed ---------------------------------------------------------------------


class Clock:
    """A display that keeps when each result was recorded."""

    def __init__(self) -> None:
        self.eval_times: list[tuple[float, int]] = []
        self.iteration_times: list[float] = []

    def run_started(self, run_id: int, label: str, done: int, total: int) -> None: ...
    def run_ended(self, run_id: int, status: str) -> None: ...
    def message(self, text: str) -> None: ...

    def run_progress(self, run_id: int, done: int) -> None:
        self.iteration_times.append(time.perf_counter())

    def evaluations(self, done: int, total: int) -> None:
        if not self.eval_times or done != self.eval_times[-1][1]:
            self.eval_times.append((time.perf_counter(), done))


def rate(times: Sequence[float], counts: Sequence[int]) -> float:
    """Results per second between the first and the last recorded (the first's results excluded)."""
    if len(times) < 2 or times[-1] <= times[0]:
        return float("nan")
    return (counts[-1] - counts[0]) / (times[-1] - times[0])


def run_scheduler(db: Any, settings: Any, args: argparse.Namespace, profile: cProfile.Profile | None) -> dict:
    from orchestrator.scheduler import Scheduler

    clock = Clock()
    sched = Scheduler(
        db,
        settings,
        "dispatch",
        display=clock,
        backend=trivial_backend(),
        max_training_jobs=args.runs,
        max_eval_jobs=args.eval_jobs,
    )
    t0, cpu0 = time.perf_counter(), time.process_time()
    if profile is not None:
        profile.enable()
    try:
        status = sched.run()
    finally:
        if profile is not None:
            profile.disable()
    wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    evals = clock.eval_times
    first_done = evals[0][1] if evals else 0
    n_evals = (evals[-1][1] - first_done) if evals else 0
    n_iters = len(clock.iteration_times)
    return {
        "status": status,
        "wall_s": round(wall, 2),
        "scheduler_cpu_s": round(cpu, 2),
        "evals_per_cpu_s": round((n_evals + first_done) / cpu, 1) if evals and cpu > 0 else float("nan"),
        "iterations_per_cpu_s": round(n_iters / cpu, 1) if cpu > 0 else float("nan"),
        "evaluations": n_evals + (first_done if evals else 0),
        "iterations": n_iters,
        "evals_per_s": round(rate([t for t, _ in evals], [d for _, d in evals]), 1),
        "evals_per_s_whole": round((n_evals + first_done) / wall, 1) if evals else float("nan"),
        "iterations_per_s": round(rate(clock.iteration_times, list(range(n_iters))), 1),
        "iterations_per_s_whole": round(n_iters / wall, 1),
    }


def count(db: Any, sql: str) -> int:
    from sqlalchemy import text

    with db.session() as s:
        return int(s.execute(text(sql)).scalar_one())


def forget_evaluations(db: Any) -> None:
    """Delete every evaluation (and its episodes): the finished runs' snapshots are to evaluate again."""
    from sqlalchemy import text

    with db.session() as s:
        s.execute(text("DELETE FROM episodes"))
        s.execute(text("DELETE FROM evaluations"))


def bench_database(url: str, root: Path, args: argparse.Namespace) -> dict:
    from db.session import Database
    from orchestrator.experiments import record_grid
    from orchestrator.grid.spec import load_grid
    from orchestrator.settings import Settings

    settings = Settings.resolve(db_url=url, store_url=f"file://{root / 'store'}", cwd=root)
    db = Database(url)
    targets = ["hopper", *[f"{{env: hopper, torso_mass: {3 + k}}}" for k in range(args.targets - 1)]]
    grid = GRID.format(
        seeds=list(range(args.runs)),
        timesteps=args.iterations * 64,
        snapshot_every=args.snapshot_every,
        episodes=args.episodes,
        batch=args.batch,
        targets="[" + ", ".join(targets) + "]",
    )
    (root / "grid.yaml").write_text(grid)
    record_grid(db, load_grid(root / "grid.yaml"))
    out: dict[str, Any] = {}
    out["train"] = run_scheduler(db, settings, args, None)
    expected = args.runs * (args.iterations // args.snapshot_every) * args.targets
    out["train"]["evaluations_in_db"] = count(db, "SELECT count(*) FROM evaluations")
    out["train"]["episodes_in_db"] = count(db, "SELECT count(*) FROM episodes")
    out["train"]["train_metrics_in_db"] = count(db, "SELECT count(*) FROM train_metrics")
    repeats = [f"evaluate#{k + 1}" if k else "evaluate" for k in range(args.repeat)]
    for phase in (*repeats, *(("evaluate_profiled",) if args.profile else ())):
        forget_evaluations(db)
        profile = cProfile.Profile() if phase == "evaluate_profiled" else None
        out[phase] = run_scheduler(db, settings, args, profile)
        out[phase]["evaluations_in_db"] = count(db, "SELECT count(*) FROM evaluations")
        out[phase]["episodes_in_db"] = count(db, "SELECT count(*) FROM episodes")
        if profile is not None:
            out[phase]["profile"] = where_time_goes(profile, out[phase]["wall_s"])
    for phase in out.values():
        want = (expected, expected * args.episodes)
        got = (phase["evaluations_in_db"], phase["episodes_in_db"])
        if got != want:
            raise SystemExit(f"the database holds {got} evaluations/episodes, expected {want}")
    db.dispose()
    return out


PROFILE_PARTS = {
    "recorder: evaluations (rows built, inserted, committed)": ("recorder.py", ("record_evaluations",)),
    "recorder: iterations": ("recorder.py", ("record_iterations",)),
    "recorder: the rest (polls, run status, load)": ("recorder.py", None),
    "  of which episode rows inserted": ("bulk_rows.py", ("insert_episodes",)),
    "  of which commit": ("session.py", ("commit",)),
    "ray.wait": ("worker.py", ("wait",)),
    "ray.get (result fetched, unpickled)": ("worker.py", ("get",)),
    "ray submit (.remote)": ("remote_function.py", ("_remote",)),
    "slot planning": ("slots.py", None),
    "evaluation queue": ("evalqueue.py", None),
}


def where_time_goes(profile: cProfile.Profile, wall_s: float) -> dict[str, float]:
    """Cumulative seconds in each part of the scheduler, counting each part's entry from outside it
    (a recorder method called by the event loop, not by another recorder method), and the top
    functions by own time."""
    stats = pstats.Stats(profile)
    parts: dict[str, float] = {}
    for name, (filename, funcs) in PROFILE_PARTS.items():
        total = 0.0
        for (file, _line, func), (_cc, _nc, _tt, ct, callers) in stats.stats.items():  # type: ignore[attr-defined]
            if not file.endswith(filename) or (funcs is not None and func not in funcs):
                continue
            if filename == "recorder.py":  # entered from the event loop, through `reconnecting`
                total += sum(v[3] for k, v in callers.items() if k[0].endswith(("session.py", "loop.py")))
            else:
                total += (
                    sum(v[3] for k, v in callers.items() if not k[0].endswith(filename)) if callers else ct
                )
        parts[name] = round(total, 3)
    rest = "recorder: the rest (polls, run status, load)"
    parts[rest] = round(
        parts[rest]
        - parts["recorder: evaluations (rows built, inserted, committed)"]
        - parts["recorder: iterations"],
        3,
    )
    parts["wall (profiled)"] = wall_s
    buf = io.StringIO()
    pstats.Stats(profile, stream=buf).sort_stats("tottime").print_stats(12)
    print(buf.getvalue())
    return parts


@contextlib.contextmanager
def ray_instance(cpus: int) -> Iterator[None]:
    import ray

    os.environ.setdefault("RAY_worker_niceness", "0")
    os.environ["RAY_prestart_worker_first_driver"] = "0"  # else Ray starts a worker per claimed CPU
    temp = tempfile.mkdtemp(prefix="orch-dr-", dir="/tmp")
    ray.init(
        num_cpus=cpus,
        include_dashboard=False,
        log_to_driver=False,
        logging_level=logging.WARNING,
        _temp_dir=temp,
        runtime_env={"env_vars": {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}},
    )
    try:
        yield
    finally:
        ray.shutdown()
        shutil.rmtree(temp, ignore_errors=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--db", choices=("sqlite", "postgres", "both"), default="both")
    p.add_argument("--cpus", type=int, default=256, help="CPUs the Ray instance claims")
    p.add_argument("--runs", type=int, default=8)
    p.add_argument("--iterations", type=int, default=100)
    p.add_argument("--snapshot-every", type=int, default=1)
    p.add_argument("--targets", type=int, default=4)
    p.add_argument("--episodes", type=int, default=32)
    p.add_argument("--batch", type=int, default=8, help="snapshots per evaluation job (evaluate.batch)")
    p.add_argument("--eval-jobs", type=int, default=16, help="evaluation jobs in flight at most")
    p.add_argument("--repeat", type=int, default=1, help="times the evaluate phase runs (unprofiled)")
    p.add_argument("--profile", action="store_true", help="also profile the evaluate phase")
    p.add_argument("--json", type=Path, help="also write the figures here")
    args = p.parse_args()
    logging.basicConfig(level=logging.WARNING)
    result: dict[str, Any] = {"machine": machine(), "args": {k: str(v) for k, v in vars(args).items()}}
    dbs = ("sqlite", "postgres") if args.db == "both" else (args.db,)
    with ray_instance(args.cpus):
        result["warm_workers"] = warm_up(args.eval_jobs + args.runs)
        for name in dbs:
            root = Path(tempfile.mkdtemp(prefix=f"orch-dr-{name}-"))
            try:
                if name == "sqlite":
                    result[name] = bench_database(f"sqlite:///{root / 'orch.db'}", root, args)
                else:
                    from services import postgres_server

                    with postgres_server() as server:
                        result[name] = bench_database(server.new_database(), root, args)
            finally:
                shutil.rmtree(root, ignore_errors=True)
    rows = []
    for name in dbs:
        for phase, r in result[name].items():
            rows.append([name, phase, r["wall_s"], r["scheduler_cpu_s"], r["evaluations"], r["evals_per_s"],
                         r["evals_per_cpu_s"], r["iterations"], r["iterations_per_s"]])  # fmt: skip
            if "profile" in r:
                print(f"{name} {phase}: cumulative seconds")
                print(table(["part", "s"], sorted(r["profile"].items(), key=lambda kv: -kv[1])))
    headers = ["db", "phase", "wall s", "cpu s", "evals", "evals/s", "evals/cpu s", "iterations", "iter/s"]
    print(table(headers, rows))
    met = {n: result[n]["evaluate"]["evals_per_s"] >= TARGET_EVALS_PER_S for n in dbs}
    result["target_evals_per_s"] = TARGET_EVALS_PER_S
    result["target_met"] = met
    result["machine"]["loadavg_at_end"] = [round(x, 2) for x in os.getloadavg()]
    if args.json:
        from bench.common import write_json

        write_json(args.json, result)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
