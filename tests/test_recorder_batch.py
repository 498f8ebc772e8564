"""The recorder's batched writes and their retries: evaluations of many finished jobs written in one
transaction give the rows that one job per transaction gives, and a write whose connection drops before
or after its commit is retried (`db.session.reconnecting`) without losing or duplicating a row."""

from __future__ import annotations

import math
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import text

from db.errors import DatabaseUnavailable
from db.models import PROTOCOL
from db.session import Database, reconnecting
from orchestrator.experiments import record_grid
from orchestrator.grid.spec import Budget, load_grid
from orchestrator.scheduler import Scheduler
from orchestrator.scheduler.bulk_rows import FinishedBatch
from orchestrator.scheduler.inprocess import InProcessBackend
from orchestrator.scheduler.recorder import Recorder
from orchestrator.settings import Settings
from workers.jobs import EpisodeResult, IterationResult, SnapshotEvaluation, SnapshotRecord

GRID = """
name: batched
source: hopper
train:
  algorithm: ppo
  seed: [0, 1]
  num_envs: 2
  horizon: 32
  batch_size: 32
  epochs: 1
  total_timesteps: {timesteps}
  snapshot_every: 1
evaluate:
  episodes: 3
  steps_per_seed: 10
  batch: 2
  targets: [hopper, {{env: hopper, torso_mass: 6}}]
"""
ITERATIONS = 6
PROTOCOL_BUDGET = Budget(3, 10, True, PROTOCOL)
VALIDATION = Budget(2, 5, False, "validation")


class Flaky:
    """A database whose next session opened by the armed thread fails with a dropped connection:
    before its commit (rolled back) or after it (committed, the acknowledgement lost)."""

    def __init__(self, db: Database) -> None:
        self.db = db
        self.url = db.url
        self.armed: tuple[int, str] | None = None
        self.injected: list[str] = []

    def arm(self, when: str) -> None:
        self.armed = (threading.get_ident(), when)

    @contextmanager
    def session(self) -> Iterator[Any]:
        when = None
        if self.armed is not None and self.armed[0] == threading.get_ident():
            when, self.armed = self.armed[1], None
        with self.db.session() as s:
            yield s
            if when == "before":
                self.injected.append(when)
                raise DatabaseUnavailable("injected: the connection dropped before the commit")
        if when == "after":
            self.injected.append(when)
            raise DatabaseUnavailable("injected: the connection dropped after the commit")

    def __getattr__(self, name: str) -> Any:
        return getattr(self.db, name)


def episodes(n: int, base: float) -> tuple[EpisodeResult, ...]:
    return tuple(
        EpisodeResult(seed=k, episode=0, return_=base + k, length=10 + k, complete=k > 0) for k in range(n)
    )


def result(
    sid: int, target: str, n: int = 3, *, base: float = 1.0, error: str | None = None
) -> SnapshotEvaluation:
    if error is not None:
        return SnapshotEvaluation(sid, target, (), math.nan, math.nan, math.nan, error=error, node="n1")
    eps = episodes(n, base)
    mean = sum(e.return_ for e in eps) / n
    return SnapshotEvaluation(sid, target, eps, mean, 0.5, 11.0, node="n1")


def make_recorder(
    tmp_path: Path, name: str, url: str | None = None
) -> tuple[Database, Recorder, list[tuple[int, str]], list[tuple[int, str]]]:
    """A recorder that holds a fresh experiment with snapshots of two runs: (db, recorder, snapshots,
    targets)."""
    db = Database(url or f"sqlite:///{tmp_path / f'{name}.db'}")
    (tmp_path / "grid.yaml").write_text(GRID.format(timesteps=64 * ITERATIONS))
    record_grid(db, load_grid(tmp_path / "grid.yaml"))
    rec = Recorder(db, "batched")
    loaded = rec.load()
    snaps = []
    for run_id in loaded.pending_runs:
        rec.start_run(run_id)
        for i in (1, 2, 3):
            snap = SnapshotRecord("protagonist", i, 64 * i, 1.0, f"file:///s/{run_id}/{i}", "0" * 64, 10)
            snaps += rec.record_iterations(
                run_id, [IterationResult(i, 64 * i, {"train_return": 1.0}, (snap,))], "n"
            )
    return db, rec, snaps, list(loaded.targets)


def batches(snaps: list[tuple[int, str]], targets: list[tuple[int, str]]) -> list[FinishedBatch]:
    """Finished jobs of every kind: ok, non-finite, failed, repeated, on a snapshot that is gone, and
    a request's budget beside the protocol."""
    (t1, n1), (t2, n2) = targets
    s = [sid for sid, _ in snaps]
    return [
        FinishedBatch(t1, n1, PROTOCOL_BUDGET, [result(s[0], n1), result(s[1], n1, base=2.0)], {}),
        FinishedBatch(
            t2, n2, PROTOCOL_BUDGET, [result(s[0], n2, base=math.nan), result(s[2], n2, error="gone")], {}
        ),
        FinishedBatch(
            t1, n1, PROTOCOL_BUDGET, [result(s[0], n1, base=9.0), result(999, n1)], {}
        ),  # s[0] again
        FinishedBatch(t1, n1, VALIDATION, [result(s[3], n1, 2, base=5.0)], {s[3]: None}),
        FinishedBatch(t2, n2, PROTOCOL_BUDGET, [result(sid, n2, base=float(sid)) for sid in s[3:]], {}),
    ]


EVAL_COLUMNS = (
    "snapshot_id, target_env_id, episodes, mean_return, std_return, mean_length, status, error, purpose, "
    "budget, request_id, node"
)


def table_rows(db: Database) -> tuple[list[tuple], list[tuple]]:
    """Every evaluation and episode row, by natural key (ids and times left out)."""
    with db.session() as s:
        evals = [
            tuple(r)
            for r in s.execute(
                text(f"SELECT {EVAL_COLUMNS} FROM evaluations ORDER BY snapshot_id, target_env_id, purpose")
            )
        ]
        eps = [
            tuple(r)
            for r in s.execute(
                text(
                    'SELECT v.snapshot_id, v.target_env_id, v.purpose, e.seed, e.episode, e."return", '
                    "e.length, e.complete "
                    "FROM episodes e JOIN evaluations v ON v.id = e.evaluation_id "
                    "ORDER BY v.snapshot_id, v.target_env_id, v.purpose, e.seed, e.episode"
                )
            )
        ]
    return evals, eps


@pytest.mark.parametrize("dialect", ["sqlite", "postgresql"])
def test_batches_written_together_give_the_rows_of_one_batch_per_transaction(
    tmp_path: Path, request: pytest.FixtureRequest, dialect: str
) -> None:
    urls: list[str | None] = [None, None]
    if dialect == "postgresql":
        server = request.getfixturevalue("postgres")
        urls = [server.new_database(), server.new_database()]
    one_db, one, snaps, targets = make_recorder(tmp_path, "one", urls[0])
    all_db, together, snaps2, _ = make_recorder(tmp_path, "all", urls[1])
    assert snaps == snaps2
    singly = [one.record_evaluations([b]) for b in batches(snaps, targets)]
    at_once = together.record_evaluations(batches(snaps, targets))
    assert table_rows(one_db) == table_rows(all_db)
    evals, eps = table_rows(all_db)
    # 2 + 2 on the second target (a NaN return, a failed load) + the request + the later snapshots
    assert len(evals) == 2 + 2 + 1 + 3
    assert len(eps) == 3 + 3 + 3 + 0 + 2 + 3 * 3  # the failed evaluation has none
    first = next(e for e in evals if e[0] == snaps[0][0] and e[1] == targets[0][0])
    assert first[3] == pytest.approx(2.0) and first[6] == "ok"  # the first result for it, not the repeat
    statuses = sorted(e[6] for e in evals)
    assert statuses == ["failed", "non_finite", "ok", "ok", "ok", "ok", "ok", "ok"]
    failed = next(e for e in evals if e[6] == "failed")
    assert failed[7].startswith("gone; `orch resume batched --run ")
    assert sum(r.written for r in singly) == at_once.written == 8
    assert sum(r.failed for r in singly) == at_once.failed == 1
    assert sorted(f for r in singly for f in r.faults) == sorted(at_once.faults)
    key = lambda r: (r.snapshot_id, r.target, r.purpose)  # noqa: E731
    assert sorted((key(r), r.run_id, r.iteration, r.mean_return) for r in at_once.records) == sorted(
        (key(r), r.run_id, r.iteration, r.mean_return) for x in singly for r in x.records
    )
    with all_db.session() as s:
        ids = {r.evaluation_id for r in at_once.records}
        assert ids == set(s.execute(text("SELECT id FROM evaluations")).scalars())
    # recording the same jobs again writes and reports nothing
    again = together.record_evaluations(batches(snaps, targets))
    assert (again.written, again.records) == (0, ())
    assert table_rows(all_db) == (evals, eps)


@pytest.mark.parametrize("when", ["before", "after"])
def test_an_evaluation_write_cut_at_its_commit_is_retried_once_and_reported_once(
    tmp_path: Path, when: str
) -> None:
    db, plain, snaps, targets = make_recorder(tmp_path, "flaky")
    want_db, want, _, _ = make_recorder(tmp_path, "want")
    want.record_evaluations(batches(snaps, targets))
    flaky = Flaky(db)
    rec = Recorder(flaky, "batched")  # type: ignore[arg-type]
    rec.experiment_id, rec.token = plain.experiment_id, plain.token
    flaky.arm(when)
    recorded = reconnecting(rec, patience_s=30).record_evaluations(batches(snaps, targets))
    assert flaky.injected == [when]
    assert table_rows(db) == table_rows(want_db)
    assert recorded.written == 8 and recorded.failed == 1
    assert len({r.evaluation_id for r in recorded.records}) == 8


@pytest.mark.parametrize("when", ["before", "after"])
def test_an_iteration_write_cut_at_its_commit_still_hands_back_its_snapshot(
    tmp_path: Path, when: str
) -> None:
    db, plain, _, _ = make_recorder(tmp_path, "flaky")
    flaky = Flaky(db)
    rec = Recorder(flaky, "batched")  # type: ignore[arg-type]
    rec.experiment_id, rec.token = plain.experiment_id, plain.token
    run_id = 1
    snap = SnapshotRecord("protagonist", 4, 256, 1.0, "file:///s/1/4", "0" * 64, 10)
    adversary = SnapshotRecord("adversary", 4, 256, 1.0, "file:///s/1/4a", "0" * 64, 10)
    flaky.arm(when)
    new = reconnecting(rec, patience_s=30).record_iterations(
        run_id, [IterationResult(4, 256, {"train_return": 2.0, "kl_extra": 1.0}, (snap, adversary))], "n"
    )
    assert flaky.injected == [when]
    with db.session() as s:
        rows = s.execute(
            text("SELECT role, uri FROM snapshots WHERE run_id = 1 AND iteration = 4 ORDER BY role")
        ).all()
        metrics = s.execute(
            text("SELECT count(*), max(extra_json) FROM train_metrics WHERE run_id = 1 AND iteration = 4")
        ).one()
        done = s.execute(text("SELECT iterations_done FROM runs WHERE id = 1")).scalar_one()
    assert [tuple(r) for r in rows] == [("adversary", "file:///s/1/4a"), ("protagonist", "file:///s/1/4")]
    assert tuple(metrics) == (1, '{"kl_extra": 1.0}') and done == 4
    assert [uri for _, uri in new] == ["file:///s/1/4"]  # to be evaluated: exactly once
    assert rec.record_iterations(run_id, [IterationResult(4, 256, {}, (snap,))], "n") == []


class Trivial:
    """A training job whose iterations are instant, with a snapshot each."""

    def __init__(self, config: Any, store_url: str, resume_uri: str | None) -> None:
        self.i = 0

    def run_iterations(self, n: int) -> list[IterationResult]:
        self.i += 1
        snap = SnapshotRecord(
            "protagonist", self.i, 64 * self.i, 1.0, f"file:///s/{id(self)}/{self.i}", "0" * 64, 1
        )
        return [IterationResult(self.i, 64 * self.i, {"train_return": float(self.i)}, (snap,))]


def instant_evaluate(store_url: str, snaps: Any, target: str, n: int, steps: int, det: bool) -> list[Any]:
    return [result(x.snapshot_id, target, n, base=float(x.snapshot_id)) for x in snaps]


class Quiet:
    def __getattr__(self, name: str) -> Any:
        return lambda *args, **kwargs: None


def test_a_scheduler_whose_writes_drop_at_every_other_commit_records_every_row_once(
    workdir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Through the event loop: every other evaluation and iteration write loses its connection, half
    of them after their commit; the experiment ends with each row once and every snapshot evaluated."""
    settings = Settings.resolve()
    db = Database(settings.db_url)
    (workdir / "grid.yaml").write_text(GRID.format(timesteps=64 * ITERATIONS))
    record_grid(db, load_grid(workdir / "grid.yaml"))
    flaky = Flaky(db)
    calls = {"n": 0}
    for name in ("record_evaluations", "record_iterations"):
        original = getattr(Recorder, name)

        def cut(self: Recorder, *args: Any, _original: Any = original, **kwargs: Any) -> Any:
            calls["n"] += 1
            if calls["n"] % 2:  # the retry of a cut call goes through
                flaky.arm("after" if calls["n"] % 4 == 1 else "before")
            return _original(self, *args, **kwargs)

        monkeypatch.setattr(Recorder, name, cut)
    backend = InProcessBackend(cpus=3, trainer_factory=Trivial, evaluate_fn=instant_evaluate)
    status = Scheduler(flaky, settings, "batched", display=Quiet(), backend=backend).run()  # type: ignore[arg-type]
    assert status == "finished"
    assert "after" in flaky.injected and "before" in flaky.injected
    with db.session() as s:
        counts = {
            table: s.execute(text(f"SELECT count(*) FROM {table}")).scalar_one()
            for table in ("train_metrics", "snapshots", "evaluations", "episodes")
        }
        pending = s.execute(
            text(
                "SELECT count(*) FROM snapshots p WHERE NOT EXISTS "
                "(SELECT 1 FROM evaluations v WHERE v.snapshot_id = p.id)"
            )
        ).scalar_one()
    snapshots = 2 * ITERATIONS
    assert counts == {
        "train_metrics": snapshots,
        "snapshots": snapshots,
        "evaluations": snapshots * 2,
        "episodes": snapshots * 2 * 3,
    }, (counts, flaky.injected)
    assert pending == 0
    db.dispose()
