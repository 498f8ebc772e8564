"""The scheduler: keeps training and evaluation jobs in flight on Ray and is the only database writer.

One scheduler serves one experiment. Results are written as each job finishes (``ray.wait``), so a crash
loses at most the work in flight; ``orch resume`` restarts unfinished runs from their last snapshot.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import socket
import sys
import time
from collections import defaultdict, deque
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any, Protocol

from sqlalchemy import delete, select

from db.models import (
    TRAIN_METRIC_COLUMNS,
    Episode,
    Evaluation,
    Experiment,
    ExperimentStatus,
    Role,
    Run,
    RunStatus,
    SchedulerProcess,
    Snapshot,
    TrainMetric,
    utcnow,
)
from db.queries import experiment_targets, pending_evaluations
from db.session import Database
from orchestrator.settings import Settings
from orchestrator.spec import EvaluateSpec, configuration_labels

log = logging.getLogger("orch.scheduler")

HEARTBEAT_EVERY_S = 2.0
MAX_ATTEMPTS = 3


class Display(Protocol):
    """What the scheduler reports as it goes; the attached CLI draws progress bars from it."""

    def run_started(self, run_id: int, label: str, done: int, total: int) -> None: ...
    def run_progress(self, run_id: int, done: int) -> None: ...
    def run_ended(self, run_id: int, status: str) -> None: ...
    def evaluations(self, done: int, total: int) -> None: ...
    def message(self, text: str) -> None: ...


class LogDisplay:
    """Progress as log lines, for a detached scheduler."""

    def run_started(self, run_id: int, label: str, done: int, total: int) -> None:
        log.info("run %d (%s) started at iteration %d/%d", run_id, label, done, total)

    def run_progress(self, run_id: int, done: int) -> None:
        log.debug("run %d iteration %d", run_id, done)

    def run_ended(self, run_id: int, status: str) -> None:
        log.info("run %d %s", run_id, status)

    def evaluations(self, done: int, total: int) -> None:
        log.debug("evaluations %d/%d", done, total)

    def message(self, text: str) -> None:
        log.info("%s", text)


@dataclass
class TrainingJob:
    run_id: int
    actor: Any
    future: Any
    """the actor's call whose result is awaited: one iteration"""
    total_iterations: int
    node_ref: Any = None
    ahead: Any = None
    """the next iteration's call, already queued on the actor behind `future` (None at the last)"""


@dataclass
class EvalJob:
    future: Any
    target_env_id: int
    snapshot_ids: list[int]


@dataclass
class Queue:
    """(snapshot_id, uri) waiting for evaluation, per target env."""

    by_target: dict[int, deque[tuple[int, str]]] = field(default_factory=lambda: defaultdict(deque))
    names: dict[int, str] = field(default_factory=dict)

    def add(self, snapshot_id: int, uri: str, target_id: int, target_name: str) -> None:
        self.by_target[target_id].append((snapshot_id, uri))
        self.names[target_id] = target_name

    def __len__(self) -> int:
        return sum(len(q) for q in self.by_target.values())

    def take(self, batch: int) -> tuple[int, list[tuple[int, str]]] | None:
        """The longest queue's first ``batch`` snapshots: fuller batches amortise env and model set-up."""
        if not len(self):
            return None
        target_id = max(self.by_target, key=lambda t: len(self.by_target[t]))
        q = self.by_target[target_id]
        items = [q.popleft() for _ in range(min(batch, len(q)))]
        return target_id, items


def _ray_remote_classes(train_cpus: int, eval_cpus: int) -> tuple[Any, Any]:
    import ray

    from workers.evaluate import evaluate
    from workers.train import Trainer

    class TrainerActor(Trainer):  # type: ignore[misc]
        def node(self) -> str:
            return socket.gethostname()

        def pid(self) -> int:
            return os.getpid()

    # a training job steps its envs in as many processes as it has CPUs (workers.envgroups)
    actor_cls = ray.remote(
        num_cpus=train_cpus,
        max_restarts=0,
        runtime_env={"env_vars": {"ORCH_ENV_THREADS": str(train_cpus)}},
    )(TrainerActor)
    eval_fn = ray.remote(num_cpus=eval_cpus, max_retries=2)(evaluate)
    return actor_cls, eval_fn


class Scheduler:
    def __init__(
        self,
        db: Database,
        settings: Settings,
        experiment: str,
        *,
        display: Display | None = None,
        max_training_jobs: int | None = None,
        max_eval_jobs: int | None = None,
        train_cpus: int = 1,
        log_path: str | None = None,
    ) -> None:
        self.db = db
        self.settings = settings
        self.name = experiment
        self.display: Display = display or LogDisplay()
        self.max_training_jobs = max_training_jobs
        self.max_eval_jobs = max_eval_jobs
        self.train_cpus = train_cpus
        self.log_path = log_path
        self.training: dict[Any, TrainingJob] = {}
        self.evaluating: dict[Any, EvalJob] = {}
        self.queue = Queue()
        self.pending_runs: deque[int] = deque()
        self._last_beat = 0.0
        self._sched_id = 0
        self.labels: dict[int, str] = {}
        self.targets: list[tuple[int, str]] = []
        self._evals_done = 0
        self._evals_total = 0
        self._evals_expected = 0
        self._evals_failed = 0
        self._owns_ray = False

    # --- set-up ---------------------------------------------------------------------------------
    def _start_ray(self) -> float:
        import ray

        if not ray.is_initialized():
            self._owns_ray = True
            # Ray starts its workers at niceness 15; on a busy machine that starves the jobs
            os.environ.setdefault("RAY_worker_niceness", "0")
            ray.init(
                address=self.settings.ray_address,
                include_dashboard=False,
                log_to_driver=False,
                logging_level=logging.WARNING,
                runtime_env={"env_vars": {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}},
            )
        return float(ray.cluster_resources().get("CPU", 1.0))

    def _load(self) -> None:
        with self.db.session() as s:
            exp = s.scalar(select(Experiment).where(Experiment.name == self.name))
            if exp is None:
                raise RuntimeError(f"no experiment named {self.name!r}")
            self.experiment_id = exp.id
            self.evaluate = EvaluateSpec.from_json(exp.evaluate_json)
            if exp.status == ExperimentStatus.CANCELLED:
                self.cancelled = True
                return
            self.cancelled = False
            exp.status = ExperimentStatus.RUNNING
            # runs left "running" by a scheduler that died are ours to restart
            for run in s.scalars(
                select(Run)
                .where(Run.experiment_id == exp.id, Run.status.in_((RunStatus.PENDING, RunStatus.RUNNING)))
                .order_by(Run.id)
            ):
                run.status = RunStatus.PENDING
                self.pending_runs.append(run.id)
            proc = SchedulerProcess(
                experiment_id=exp.id, host=socket.gethostname(), pid=os.getpid(), log_path=self.log_path
            )
            s.add(proc)
            s.flush()
            self._sched_id = proc.id
            runs = list(s.scalars(select(Run).where(Run.experiment_id == exp.id).order_by(Run.id)))
            labels = configuration_labels([json.loads(r.config_json) for r in runs])
            self.labels = {r.id: f"{label} seed={r.seed}" for r, label in zip(runs, labels, strict=True)}
            self.targets = experiment_targets(s, exp.id)
            for sid, uri, tid, tname in pending_evaluations(s, exp.id):
                self.queue.add(sid, uri, tid, tname)
        self._refresh_eval_counts()

    # --- main loop ------------------------------------------------------------------------------
    def run(self) -> str:
        """Work until every run and evaluation is done (or the experiment is cancelled)."""
        self._load()
        if self.cancelled:
            return ExperimentStatus.CANCELLED.value
        import ray

        cpus = self._start_ray()
        actor_cls, eval_fn = _ray_remote_classes(self.train_cpus, 1)
        slots = max(1, int(cpus))
        train_slots = max(1, slots // self.train_cpus)
        default_train = max(1, train_slots - 1) if self.targets and train_slots > 1 else train_slots
        max_train = self.max_training_jobs or default_train
        max_eval = self.max_eval_jobs or slots
        self.display.message(
            f"scheduler pid {os.getpid()} on {socket.gethostname()}: {len(self.pending_runs)} runs to train, "
            f"{len(self.queue)} evaluations queued, {cpus:g} CPUs"
        )
        try:
            while True:
                self._heartbeat()
                if self._cancel_requested():
                    self._stop_all(ray, RunStatus.CANCELLED)
                    return self._finish(ExperimentStatus.CANCELLED)
                # training fills its slots first (an actor holds its CPUs for the whole run); evaluation
                # takes the rest, with one extra job queued so no CPU waits on a round trip
                busy = len(self.training) * self.train_cpus + len(self.evaluating)
                while (
                    self.pending_runs
                    and len(self.training) < max_train
                    and (busy + self.train_cpus <= slots or not self.training)
                ):
                    if self._start_run(actor_cls, self.pending_runs.popleft()):
                        busy += self.train_cpus
                while len(self.evaluating) < max_eval and busy < slots + 1 and len(self.queue):
                    self._submit_eval(eval_fn)
                    busy += 1
                futures = list(self.training) + list(self.evaluating)
                if not futures:
                    break
                ready, _ = ray.wait(futures, num_returns=1, timeout=1.0)
                for fut in ready:
                    if fut in self.training:
                        self._on_training_result(ray, actor_cls, self.training.pop(fut), fut)
                    else:
                        self._on_eval_result(ray, self.evaluating.pop(fut), fut)
        except KeyboardInterrupt:
            self._stop_all(ray, None)
            self._mark_stopped()
            raise
        finally:
            if self._owns_ray:
                ray.shutdown()
        return self._finish(self._final_status())

    def _start_run(self, actor_cls: Any, run_id: int) -> bool:
        """Start (or restart from its last snapshot) one run's training actor; False if nothing to do."""
        with self.db.session() as s:
            run = s.get(Run, run_id)
            assert run is not None
            if run.status == RunStatus.CANCELLED:
                return False
            last = s.scalar(
                select(Snapshot)
                .where(Snapshot.run_id == run_id, Snapshot.role == Role.PROTAGONIST)
                .order_by(Snapshot.iteration.desc())
                .limit(1)
            )
            resume_uri = last.uri if last is not None else None
            resumed_at = last.iteration if last is not None else 0
            # iterations after the snapshot are trained again; their old metrics go
            s.execute(
                delete(TrainMetric).where(TrainMetric.run_id == run_id, TrainMetric.iteration > resumed_at)
            )
            run.iterations_done = resumed_at
            run.timesteps_done = last.timesteps if last is not None else 0
            run.status = RunStatus.RUNNING
            run.attempts += 1
            run.started_at = run.started_at or utcnow()
            config = json.loads(run.config_json)
            label = self.labels.get(run_id, f"{run.algorithm} seed={run.seed}")
            total = run.total_iterations
            if resumed_at >= total:
                run.status = RunStatus.FINISHED
                run.finished_at = utcnow()
                self.display.run_ended(run_id, "finished")
                return False
        from workers.train import TrainConfig

        actor = actor_cls.remote(TrainConfig.from_dict(config), self.settings.store_url, resume_uri)
        future = actor.run_iterations.remote(1)
        # an actor runs its calls in order: ask for the node before queueing the second iteration
        node_ref = actor.node.remote()
        ahead = actor.run_iterations.remote(1) if resumed_at + 2 <= total else None
        self.training[future] = TrainingJob(run_id, actor, future, total, node_ref=node_ref, ahead=ahead)
        self.display.run_started(run_id, label, resumed_at, total)
        return True

    def _on_training_result(self, ray: Any, actor_cls: Any, job: TrainingJob, fut: Any) -> None:
        try:
            results = ray.get(fut)
        except Exception as exc:  # a crashed worker or a bug in the job: retry from the last snapshot
            self._on_training_failure(ray, actor_cls, job, exc)
            return
        last_iter = results[-1].iteration if results else 0
        finished = last_iter >= job.total_iterations or not results
        if not finished:
            # The actor is already running the call queued behind this one; queue the call after it
            # before the writes below, so that the actor never waits on this process.
            current = job.ahead if job.ahead is not None else job.actor.run_iterations.remote(1)
            ahead = job.actor.run_iterations.remote(1) if last_iter + 2 <= job.total_iterations else None
            self.training[current] = TrainingJob(
                job.run_id, job.actor, current, job.total_iterations, ahead=ahead
            )
        node = _get_quietly(ray, job.node_ref)
        new_snaps = self._record_iterations(job.run_id, results, node)
        for sid, uri in new_snaps:
            for tid, tname in self.targets:
                self.queue.add(sid, uri, tid, tname)
        self._evals_total += len(new_snaps) * len(self.targets)
        self.display.evaluations(self._evals_done, max(self._evals_total, self._evals_expected))
        if finished:
            self._end_run(ray, job, RunStatus.FINISHED)
        self.display.run_progress(job.run_id, last_iter)

    def _record_iterations(self, run_id: int, results: list[Any], node: str | None) -> list[tuple[int, str]]:
        new_snaps: list[tuple[int, str]] = []
        with self.db.session() as s:
            run = s.get(Run, run_id)
            assert run is not None
            if node is not None:
                run.node = node
            for r in results:
                phase = Role(r.phase)
                s.execute(
                    delete(TrainMetric).where(
                        TrainMetric.run_id == run_id,
                        TrainMetric.iteration == r.iteration,
                        TrainMetric.phase == phase,
                    )
                )
                known = {k: _finite(r.metrics.get(k)) for k in TRAIN_METRIC_COLUMNS}
                extra = {k: v for k, v in r.metrics.items() if k not in TRAIN_METRIC_COLUMNS and k != "phase"}
                s.add(
                    TrainMetric(
                        run_id=run_id,
                        iteration=r.iteration,
                        phase=phase,
                        timesteps=r.timesteps,
                        extra_json=json.dumps({k: _finite(v) for k, v in extra.items()}) if extra else None,
                        **known,
                    )
                )
                for snap in r.snapshots:
                    exists = s.scalar(
                        select(Snapshot.id).where(
                            Snapshot.run_id == run_id,
                            Snapshot.role == Role(snap.role),
                            Snapshot.iteration == snap.iteration,
                        )
                    )
                    if exists is not None:
                        continue
                    row = Snapshot(
                        run_id=run_id,
                        role=Role(snap.role),
                        iteration=snap.iteration,
                        timesteps=snap.timesteps,
                        train_return=_finite(snap.train_return),
                        uri=snap.uri,
                        sha256=snap.sha256,
                        bytes=snap.bytes,
                    )
                    s.add(row)
                    s.flush()
                    if row.role == Role.PROTAGONIST:
                        new_snaps.append((row.id, row.uri))
                run.iterations_done = max(run.iterations_done, r.iteration)
                run.timesteps_done = max(run.timesteps_done, r.timesteps)
        return new_snaps

    def _on_training_failure(self, ray: Any, actor_cls: Any, job: TrainingJob, exc: Exception) -> None:
        message = _one_line_error(exc)
        with self.db.session() as s:
            run = s.get(Run, job.run_id)
            assert run is not None
            attempts = run.attempts
            run.error = message[:2000]
        _kill(ray, job.actor)
        if attempts < MAX_ATTEMPTS:
            self.display.message(f"run {job.run_id} failed ({message}); retrying from its last snapshot")
            if not self._start_run(actor_cls, job.run_id):
                self.display.run_ended(job.run_id, "not restarted")
        else:
            self.display.message(f"run {job.run_id} failed {attempts} times; giving up: {message}")
            self._end_run(ray, job, RunStatus.FAILED, kill=False)

    def _end_run(self, ray: Any, job: TrainingJob, status: RunStatus, *, kill: bool = True) -> None:
        if kill:
            _kill(ray, job.actor)
        with self.db.session() as s:
            run = s.get(Run, job.run_id)
            assert run is not None
            if status == RunStatus.FINISHED:
                run.error = None
            run.status = status
            run.finished_at = utcnow()
        self.display.run_ended(job.run_id, status.value)

    def _submit_eval(self, eval_fn: Any) -> None:
        taken = self.queue.take(self.evaluate.batch)
        if taken is None:
            return
        target_id, items = taken
        from workers.evaluate import SnapshotToEvaluate

        snaps = [SnapshotToEvaluate(snapshot_id=sid, uri=uri) for sid, uri in items]
        future = eval_fn.remote(
            self.settings.store_url,
            snaps,
            self.queue.names[target_id],
            self.evaluate.episodes,
            self.evaluate.steps_per_seed,
            self.evaluate.deterministic,
        )
        self.evaluating[future] = EvalJob(future, target_id, [sid for sid, _ in items])

    def _on_eval_result(self, ray: Any, job: EvalJob, fut: Any) -> None:
        try:
            results = ray.get(fut)
        except Exception as exc:
            target = self.queue.names[job.target_env_id]
            self.display.message(
                f"evaluation of snapshots {job.snapshot_ids} on {target} failed: {_one_line_error(exc)}"
            )
            self._evals_failed += len(job.snapshot_ids)
            return
        with self.db.session() as s:
            for res in results:
                exists = s.scalar(
                    select(Evaluation.id).where(
                        Evaluation.snapshot_id == res.snapshot_id,
                        Evaluation.target_env_id == job.target_env_id,
                    )
                )
                if exists is not None:
                    continue
                ev = Evaluation(
                    snapshot_id=res.snapshot_id,
                    target_env_id=job.target_env_id,
                    episodes=len(res.episodes),
                    mean_return=float(res.mean_return),
                    std_return=float(res.std_return),
                    mean_length=float(res.mean_length),
                )
                s.add(ev)
                s.flush()
                s.add_all(
                    Episode(
                        evaluation_id=ev.id,
                        seed=e.seed,
                        episode=e.episode,
                        return_=float(e.return_),
                        length=int(e.length),
                        complete=bool(e.complete),
                    )
                    for e in res.episodes
                )
                self._evals_done += 1
        self.display.evaluations(self._evals_done, max(self._evals_total, self._evals_expected))

    # --- bookkeeping ----------------------------------------------------------------------------
    def _refresh_eval_counts(self) -> None:
        from db.queries import experiment_summaries

        with self.db.session() as s:
            summary = experiment_summaries(s, self.name)[0]
        self._evals_done = summary.evaluations_done
        self._evals_total = summary.evaluations_done + len(self.queue)
        self._evals_expected = summary.evaluations_expected
        self.display.evaluations(self._evals_done, max(self._evals_total, self._evals_expected))

    def _heartbeat(self) -> None:
        now = time.monotonic()
        if now - self._last_beat < HEARTBEAT_EVERY_S:
            return
        self._last_beat = now
        with self.db.session() as s:
            proc = s.get(SchedulerProcess, self._sched_id)
            if proc is not None:
                proc.heartbeat_at = utcnow()

    def _cancel_requested(self) -> bool:
        with self.db.session() as s:
            status = s.scalar(select(Experiment.status).where(Experiment.id == self.experiment_id))
        return status == ExperimentStatus.CANCELLED

    def _stop_all(self, ray: Any, status: RunStatus | None) -> None:
        for job in self.training.values():
            _kill(ray, job.actor)
            if status is not None:
                with self.db.session() as s:
                    run = s.get(Run, job.run_id)
                    if run is not None and run.status != RunStatus.FINISHED:
                        run.status = status
        for fut in self.evaluating:
            try:
                ray.cancel(fut, force=True)
            except Exception:
                pass
        self.training.clear()
        self.evaluating.clear()

    def _final_status(self) -> ExperimentStatus:
        with self.db.session() as s:
            statuses = set(s.scalars(select(Run.status).where(Run.experiment_id == self.experiment_id)))
        if self._evals_failed:
            self.display.message(
                f"{self._evals_failed} evaluations failed (see above); `orch resume {self.name}` retries them"
            )
        if RunStatus.FAILED in statuses or self._evals_failed:
            return ExperimentStatus.FAILED
        if RunStatus.CANCELLED in statuses:
            return ExperimentStatus.CANCELLED
        return ExperimentStatus.FINISHED

    def _finish(self, status: ExperimentStatus) -> str:
        with self.db.session() as s:
            exp = s.get(Experiment, self.experiment_id)
            assert exp is not None
            exp.status = status
        self._mark_stopped()
        self.display.message(f"experiment {self.name} {status.value}")
        return status.value

    def _mark_stopped(self) -> None:
        with self.db.session() as s:
            proc = s.get(SchedulerProcess, self._sched_id)
            if proc is not None:
                proc.stopped_at = utcnow()
                proc.heartbeat_at = utcnow()


def _kill(ray: Any, actor: Any) -> None:
    try:
        ray.kill(actor, no_restart=True)
    except Exception:
        pass


def _one_line_error(exc: BaseException) -> str:
    """The last line of an error (Ray wraps the worker's traceback above it)."""
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[-1] if text else ''}"


def _get_quietly(ray: Any, ref: Any) -> Any:
    if ref is None:
        return None
    try:
        return ray.get(ref, timeout=5)
    except Exception:
        return None


def _finite(value: Any) -> float | None:
    if value is None:
        return None
    try:
        x = float(value)
    except (TypeError, ValueError):
        return None
    return x if x == x and x not in (float("inf"), float("-inf")) else None


def log_file_for(settings: Settings, experiment: str) -> Path:
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    settings.log_dir.mkdir(parents=True, exist_ok=True)
    return settings.log_dir / f"{experiment}-{stamp}.log"


def spawn_detached(settings: Settings, experiment: str, *, train_cpus: int = 1) -> Path:
    """Start a scheduler that outlives this terminal; its output goes to a log file."""
    import subprocess

    log_path = log_file_for(settings, experiment)
    env = dict(os.environ, ORCH_DB_URL=settings.db_url, ORCH_STORE_URL=settings.store_url)
    if settings.ray_address:
        env["RAY_ADDRESS"] = settings.ray_address
    with open(log_path, "ab") as out:
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "orchestrator.scheduler",
                experiment,
                "--log-path",
                str(log_path),
                "--train-cpus",
                str(train_cpus),
            ],
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            env=env,
            cwd=os.getcwd(),
        )
    return log_path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m orchestrator.scheduler")
    parser.add_argument("experiment")
    parser.add_argument("--log-path", default=None)
    parser.add_argument("--train-cpus", type=int, default=1)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s", stream=sys.stdout)
    settings = Settings.resolve()
    db = Database(settings.db_url)
    status = Scheduler(
        db, settings, args.experiment, log_path=args.log_path, train_cpus=args.train_cpus
    ).run()
    return 0 if status == ExperimentStatus.FINISHED.value else 1


if __name__ == "__main__":
    sys.exit(main())
