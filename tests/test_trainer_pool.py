"""The warm pool of training actors and the work-conserving slots, through the whole event loop.

An actor whose run finished trains the next run (its process and imports kept); a failed one is
replaced; an idle one gives its CPUs back as soon as an evaluation needs them; a run trained in a
reused actor is bit-identical to one trained in a fresh process. In process for the loop's logic, and
once through Ray for the real actor.
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
from pathlib import Path
from typing import Any

import pytest
from factories import Quiet
from sqlalchemy import text

from db.session import Database
from orchestrator.experiments import record_grid
from orchestrator.grid.spec import load_grid
from orchestrator.scheduler import Scheduler
from orchestrator.scheduler.inprocess import InProcessBackend
from orchestrator.settings import Settings
from workers.config import TrainConfig
from workers.evaluate import evaluate
from workers.host import TrainerHost
from workers.jobs import SnapshotToEvaluate
from workers.train import Trainer

GRID = """
name: pool
source: hopper
train:
  algorithm: ppo
  seed: {seeds}
  num_envs: 2
  horizon: 32
  batch_size: 32
  epochs: 1
  total_timesteps: 128
  snapshot_every: 1
evaluate:
  episodes: 1
  steps_per_seed: 10
  targets: {targets}
"""


def grid(workdir: Path, seeds: list[int], targets: str = "[hopper]") -> tuple[Database, Settings]:
    settings = Settings.resolve()
    db = Database(settings.db_url)
    (workdir / "grid.yaml").write_text(GRID.format(seeds=seeds, targets=targets))
    record_grid(db, load_grid(workdir / "grid.yaml"))
    return db, settings


def rows(db: Database, sql: str) -> list[tuple[Any, ...]]:
    with db.session() as s:
        return [tuple(r) for r in s.execute(text(sql)).all()]


class Spy(InProcessBackend):
    """The in-process backend, noting what the loop asked of it, in order."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.events: list[str] = []
        self.most_training = 0
        self._training = 0

    def start_trainer(self, *args: Any, **kwargs: Any) -> Any:
        reused = bool(self.idle)
        actor = super().start_trainer(*args, **kwargs)
        self._training += 1
        self.most_training = max(self.most_training, self._training)
        self.events.append("reuse" if reused else "new")
        return actor

    def release(self, trainer: Any) -> None:
        self._training -= 1
        self.events.append("release")
        super().release(trainer)

    def kill(self, trainer: Any) -> None:
        if trainer in self.idle:
            self.events.append("retire")
        elif not trainer.killed and trainer.idle_since is None:
            self._training -= 1
            self.events.append("kill")
        super().kill(trainer)

    def submit_evaluation(self, *args: Any, on_idle_trainer: bool = False, **kwargs: Any) -> Any:
        self.events.append("lend" if on_idle_trainer and self.idle else "evaluate")
        return super().submit_evaluation(*args, on_idle_trainer=on_idle_trainer, **kwargs)


def test_an_actor_that_finished_a_run_trains_the_next(workdir: Path) -> None:
    db, settings = grid(workdir, [0, 1, 2])
    backend = Spy(cpus=1)
    assert Scheduler(db, settings, "pool", display=Quiet(), backend=backend).run() == "finished"
    (actor,) = backend.trainers  # one process for the three runs
    assert actor.runs == 3
    assert actor.calls.count("begin") == 2
    assert backend.events.count("new") == 1 and backend.events.count("reuse") == 2
    assert rows(db, "SELECT count(*) FROM runs WHERE status = 'finished' AND attempts = 1") == [(3,)]
    assert rows(db, "SELECT count(*) FROM evaluations") == [(6,)]
    assert actor.killed, "the pool is emptied when the scheduler stops"


def test_a_fresh_actor_per_run_without_the_pool(workdir: Path) -> None:
    db, settings = grid(workdir, [0, 1])
    backend = Spy(cpus=1, reuse_trainers=False)
    assert Scheduler(db, settings, "pool", display=Quiet(), backend=backend).run() == "finished"
    assert len(backend.trainers) == 2 and all(a.runs == 1 for a in backend.trainers)
    assert "reuse" not in backend.events


class FailsOnceOnSeedOne(Trainer):
    """Seed 1's first attempt fails in its first iteration, as a crashed job does."""

    failed = False

    def run_iterations(self, n: int) -> list[Any]:
        if self.config.seed == 1 and not FailsOnceOnSeedOne.failed:
            FailsOnceOnSeedOne.failed = True
            raise RuntimeError("the job crashed")
        return super().run_iterations(n)


def test_a_failed_actor_is_replaced_and_never_reused(workdir: Path) -> None:
    db, settings = grid(workdir, [0, 1, 2])
    FailsOnceOnSeedOne.failed = False
    backend = Spy(cpus=1, trainer_factory=FailsOnceOnSeedOne)
    assert Scheduler(db, settings, "pool", display=Quiet(), backend=backend).run() == "finished"
    first, second = backend.trainers
    # seed 0 on the first actor, seed 1 reuses it and fails: it is killed, its retry gets a new actor,
    # which then trains seed 2
    assert first.runs == 2 and second.runs == 2
    trainer_events = [e for e in backend.events if e != "evaluate"]
    assert trainer_events[:5] == ["new", "release", "reuse", "kill", "new"]
    assert backend.events.count("new") == 2
    assert rows(db, "SELECT seed, status, attempts FROM runs ORDER BY seed") == [
        (0, "finished", 1),
        (1, "finished", 2),
        (2, "finished", 1),
    ]


def test_an_idle_machine_trains_on_every_cpu(workdir: Path) -> None:
    db, settings = grid(workdir, [0, 1], targets="[hopper, {env: hopper, torso_mass: 6}]")
    backend = Spy(cpus=2)
    assert Scheduler(db, settings, "pool", display=Quiet(), backend=backend).run() == "finished"
    assert backend.events[:2] == ["new", "new"], "both runs start at once: nothing waits to be evaluated"
    assert backend.most_training == 2
    assert rows(db, "SELECT count(*) FROM evaluations") == [(8,)]


def test_an_idle_actor_evaluates_what_waits_instead_of_idling(workdir: Path) -> None:
    """Two runs on two CPUs: when the first ends, nothing is left to train and its snapshots wait to be
    evaluated, so its actor evaluates them (no new process, none retired while work waits); the
    results are those of evaluation jobs of their own."""
    db, settings = grid(workdir, [0, 1], targets="[hopper, {env: hopper, torso_mass: 6}]")
    backend = Spy(cpus=2)
    assert Scheduler(db, settings, "pool", display=Quiet(), backend=backend).run() == "finished"
    released = backend.events.index("release")
    after = backend.events[released + 1 :]
    assert after[0] == "lend", backend.events
    assert "retire" not in backend.events[: len(backend.events) - 2], "only the end empties the pool"
    assert len(backend.trainers) == 2
    lent = sum(actor.calls.count("evaluate") for actor in backend.trainers)
    assert lent == backend.events.count("lend") >= 2
    recorded = rows(
        db,
        "SELECT s.uri, t.name, e.mean_return FROM evaluations e JOIN snapshots s ON s.id = e.snapshot_id "
        "JOIN target_envs t ON t.id = e.target_env_id ORDER BY s.id, t.id",
    )
    assert len(recorded) == 8
    settings_eval = load_grid(workdir / "grid.yaml").evaluate
    for uri, target, mean_return in recorded:  # each alone, in a job of its own
        (alone,) = evaluate(
            settings.store_url, [SnapshotToEvaluate(0, uri)], target, settings_eval.episodes, 10
        )
        assert alone.mean_return == mean_return, (uri, target)


# --- bit-identical in a reused actor ---------------------------------------------------------------

SHORT = {"num_envs": 16, "horizon": 64, "batch_size": 16, "epochs": 2, "snapshot_every": 3}
"""as tests/test_bit_identical.py: 16 envs (two groups, two env processes) x 64 steps, 3 iterations"""
RUN = TrainConfig(**SHORT, total_timesteps=3 * 16 * 64, lr_schedule="linear", seed=7)
BEFORE = (
    TrainConfig(**SHORT, total_timesteps=2 * 2 * 16 * 64, algorithm="rarl", seed=3),
    TrainConfig(num_envs=2, horizon=32, batch_size=32, epochs=1, total_timesteps=64, source="humanoid"),
)
"""runs the reused actor trains first: another algorithm, another env, other seeds"""


def _fingerprint(results: list[Any], store_url: str) -> list[tuple[Any, ...]]:
    """Every iteration's metrics but times, and every snapshot's bytes (sha256), of one run."""
    times = ("steps_per_s", "rollout_s", "update_s")
    kept = [
        (r.iteration, r.phase, sorted((k, v) for k, v in r.metrics.items() if k not in times))
        for r in results
    ]
    snaps = [(s.role, s.iteration, s.sha256) for r in results for s in r.snapshots]
    return [*kept, *snaps]


def _train_to_the_end(host: TrainerHost) -> list[Any]:
    results: list[Any] = []
    while batch := host.run_iterations(1):
        results += batch
    return results


def train_in_a_fresh_process(config: TrainConfig, store_url: str) -> list[tuple[Any, ...]]:
    """The run in a new process that has trained nothing before (the pool's first run)."""
    host = TrainerHost(None, config, store_url)
    try:
        return _fingerprint(_train_to_the_end(host), store_url)
    finally:
        host.end()


def test_a_run_in_a_reused_actor_is_bit_identical_to_one_in_a_fresh_process(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("ORCH_ENV_THREADS", "2")
    reused_store, fresh_store = f"file://{tmp_path / 'reused'}", f"file://{tmp_path / 'fresh'}"
    host = TrainerHost(None, BEFORE[0], reused_store)
    try:
        _train_to_the_end(host)
        for before in BEFORE[1:]:
            host.begin(before, reused_store)
            _train_to_the_end(host)
        host.begin(RUN, reused_store)
        assert host.runs == 3
        reused = _fingerprint(_train_to_the_end(host), reused_store)
    finally:
        host.end()
    ctx = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(1, mp_context=ctx) as fresh_process:
        fresh = fresh_process.submit(train_in_a_fresh_process, RUN, fresh_store).result(timeout=300)
    assert len(reused) == 3 + 1  # three iterations' metrics, one snapshot
    assert reused == fresh


def test_an_error_starting_the_next_run_is_raised_by_its_first_iteration(tmp_path: Path) -> None:
    store = f"file://{tmp_path / 'store'}"
    host = TrainerHost(
        None, TrainConfig(num_envs=1, horizon=32, batch_size=32, epochs=1, total_timesteps=32), store
    )
    _train_to_the_end(host)
    host.begin(
        TrainConfig(num_envs=1, horizon=32, total_timesteps=32, batch_size=32), store, "file:///nowhere/x"
    )
    with pytest.raises(Exception, match="nowhere"):
        host.run_iterations(1)
    host.end()
    with pytest.raises(RuntimeError, match="no run on this training actor"):
        host.run_iterations(1)


# --- through Ray ----------------------------------------------------------------------------------


class Pids(Quiet):
    """A display that asks each running run's actor for its process id after each iteration."""

    def __init__(self) -> None:
        self.scheduler: Scheduler | None = None
        self.pids: dict[int, set[int]] = {}

    def run_progress(self, run_id: int, done: int) -> None:
        import ray

        assert self.scheduler is not None
        for job in self.scheduler.jobs.training.values():
            if job.run_id == run_id:
                self.pids.setdefault(run_id, set()).add(ray.get(job.actor.pid.remote()))  # type: ignore[attr-defined]


def snapshot_uri(db: Database) -> str:
    ((uri,),) = rows(db, "SELECT uri FROM snapshots ORDER BY id LIMIT 1")
    return str(uri)


def lent_failure_kills_the_actor(store_url: str, uri: str) -> None:
    """Through Ray: an evaluation lent to an idle actor that raises (an unknown target) kills the
    actor, which the pool never hands out again; the next run gets a new actor."""
    import ray

    from orchestrator.scheduler.backend import RayBackend

    backend = RayBackend(None)
    backend.start()
    config = TrainConfig(num_envs=1, horizon=32, batch_size=32, epochs=1, total_timesteps=64)
    actor = backend.start_trainer(config, store_url, None)
    backend.result(backend.run_iteration(actor))
    first_pid = ray.get(actor.pid.remote(), timeout=60)  # type: ignore[attr-defined]
    backend.release(actor)
    failing = backend.submit_evaluation(
        store_url, [SnapshotToEvaluate(0, uri)], "no-such-env", 1, 10, True, on_idle_trainer=True
    )
    assert backend.idle_trainers() == 0 and failing.lent, "lent: busy"
    with pytest.raises(Exception, match="no-such-env"):
        backend.result(failing)
    assert backend.idle_trainers() == 0
    alone = backend.submit_evaluation(store_url, [], "hopper", 1, 10, True, on_idle_trainer=True)
    assert not alone.lent and backend.result(alone, timeout=120) == [], "no idle actor: a job of its own"
    replacement = backend.start_trainer(config, store_url, None)
    backend.result(backend.run_iteration(replacement))
    assert ray.get(replacement.pid.remote(), timeout=60) != first_pid  # type: ignore[attr-defined]
    backend.shutdown()


def test_through_ray_runs_share_one_actor_and_train_and_evaluate_as_jobs_alone_do(workdir: Path) -> None:
    """One CPU: both runs train in one actor, which then evaluates their snapshots (no evaluation job
    of its own starts); the snapshots and the evaluations are those of a trainer and an evaluation
    run directly in this process."""
    import ray

    from bench.scaling import is_evaluation, job_spans, run_chains, runs_per_actor

    db, settings = grid(workdir, [0, 1])
    display = Pids()
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        scheduler = Scheduler(db, settings, "pool", display=display)
        display.scheduler = scheduler
        assert scheduler.run() == "finished"
        spans = job_spans(evaluations=4, timeout_s=30)
        lent_failure_kills_the_actor(settings.store_url, snapshot_uri(db))
    finally:
        ray.shutdown()
    (first,), (second,) = display.pids.values()
    assert first == second, "the second run trained in the first run's actor"
    # the scaling bench cuts an actor's calls into runs at its constructor and each `begin`
    assert runs_per_actor(spans) == [2]
    assert len(run_chains(spans)) == 2
    evaluations = {str(ev["cat"]) for ev in spans if is_evaluation(ev)}
    assert evaluations == {"task::TrainerHost.evaluate"}, "evaluated by the idle actor, not a task"
    evaluated = rows(
        db,
        "SELECT s.uri, t.name, e.mean_return, e.std_return FROM evaluations e "
        "JOIN snapshots s ON s.id = e.snapshot_id JOIN target_envs t ON t.id = e.target_env_id",
    )
    assert len(evaluated) == 4
    for uri, target, mean_return, std_return in evaluated:
        (here,) = evaluate(settings.store_url, [SnapshotToEvaluate(0, uri)], target, 1, 10)
        assert (here.mean_return, here.std_return) == (mean_return, std_return), (uri, target)
    recorded = dict(
        rows(
            db,
            "SELECT r.seed, s.sha256 FROM snapshots s JOIN runs r ON r.id = s.run_id WHERE s.iteration = 2",
        )
    )
    spec = load_grid(workdir / "grid.yaml")
    for run in spec.runs:
        with Trainer(run.train_config(), f"file://{workdir / 'direct'}") as trainer:
            results = trainer.run_iterations(2)
        direct = next(s.sha256 for s in results[-1].snapshots)
        assert recorded[run.seed] == direct, f"seed {run.seed}"


def test_a_lent_actor_is_idle_again_after_its_result_and_killed_if_its_evaluation_failed() -> None:
    outcomes = iter([RuntimeError("the evaluation crashed"), None, None])

    def scripted(store_url: str, snapshots: Any, target: str, *args: Any) -> list[Any]:
        outcome = next(outcomes)
        if outcome is not None:
            raise outcome
        return []

    class Idle:
        def run_iterations(self, n: int) -> list[Any]:
            return []

    backend = InProcessBackend(cpus=2, trainer_factory=lambda *a: Idle(), evaluate_fn=scripted)
    config = TrainConfig(num_envs=1, horizon=32, batch_size=32, epochs=1, total_timesteps=32)
    first, second = (backend.start_trainer(config, "file:///unused", None) for _ in range(2))
    backend.release(first)
    backend.release(second)
    failing = backend.submit_evaluation("file:///unused", [], "hopper", 1, 10, True, on_idle_trainer=True)
    assert backend.idle_trainers() == 1, "the lent actor is busy"
    with pytest.raises(RuntimeError, match="crashed"):
        backend.result(failing)
    assert second.killed and second.calls[-1] == "evaluate"  # the most recently released was lent
    assert backend.idle_trainers() == 1, "a failed lent actor never goes back to the pool"
    ok = backend.submit_evaluation("file:///unused", [], "hopper", 1, 10, True, on_idle_trainer=True)
    assert ok.lent and failing.lent
    assert backend.idle_trainers() == 0
    assert backend.result(ok) == []
    assert backend.idle_trainers() == 1 and not first.killed
    # with no idle actor, a lent batch runs as a job of its own
    backend.start_trainer(config, "file:///unused", None)
    alone = backend.submit_evaluation("file:///unused", [], "hopper", 1, 10, True, on_idle_trainer=True)
    assert backend.lent == {} and not alone.lent, "not counted as lent: it holds a CPU of its own"
    assert backend.result(alone) == []
