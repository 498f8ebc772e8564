"""The scheduler's extension points, driven through the in-process backend: runs added to an experiment
(from a hook or from elsewhere), evaluation requests with a budget of their own, stop requests, hooks."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import text

from db.session import Database
from orchestrator.errors import BadInputError
from orchestrator.experiments import record_grid
from orchestrator.grid.additions import add_runs, request_evaluations, request_stop
from orchestrator.grid.spec import load_grid, parse_grid
from orchestrator.scheduler import BaseHook, EvaluationRecord, Scheduler, SchedulerControl
from orchestrator.scheduler.inprocess import InProcessBackend
from orchestrator.scheduler.registry import hooks_for
from orchestrator.settings import Settings

TRAIN = {"num_envs": 2, "horizon": 32, "batch_size": 32, "epochs": 1, "total_timesteps": 192}
GRID = """
name: ext
source: hopper
train:
  algorithm: ppo
  seed: 0
  num_envs: 2
  horizon: 32
  batch_size: 32
  epochs: 1
  total_timesteps: 192
  snapshot_every: 1
evaluate:
  episodes: 2
  steps_per_seed: 10
  targets: [hopper]
"""
ITERATIONS = 3


class Quiet:
    def __getattr__(self, name: str) -> Any:
        return lambda *args, **kwargs: None

    def run_progress(self, run_id: int, done: int) -> None:
        pass


@pytest.fixture
def setup(workdir: Path) -> tuple[Database, Settings]:
    settings = Settings.resolve()
    db = Database(settings.db_url)
    (workdir / "grid.yaml").write_text(GRID)
    record_grid(db, load_grid(workdir / "grid.yaml"))
    yield db, settings
    db.dispose()


def run(db: Database, settings: Settings, *hooks: Any, name: str = "ext") -> str:
    return Scheduler(db, settings, name, display=Quiet(), backend=InProcessBackend(), hooks=hooks).run()


def rows(db: Database, sql: str) -> list[Any]:
    with db.session() as s:
        return list(s.execute(text(sql)).all())


def test_add_runs_uses_the_grid_s_keys_and_is_idempotent(setup: tuple[Database, Settings]) -> None:
    db, _ = setup
    (first,) = [r[0] for r in rows(db, "SELECT id FROM runs")]
    ids = add_runs(db, "ext", [{**TRAIN, "snapshot_every": 1, "seed": 0}, {**TRAIN, "seed": 5}])
    assert ids[0] == first  # the grid's own run: not added again
    assert add_runs(db, "ext", [{**TRAIN, "seed": 5}]) == ids[1:]
    # the key of an added run is the key the grid gives the same config
    grid = parse_grid(
        GRID.replace("seed: 0", "seed: 5").replace("snapshot_every: 1", "snapshot_every: 10"), "g"
    )
    assert rows(db, f"SELECT key, status FROM runs WHERE id = {ids[1]}") == [(grid.runs[0].key, "pending")]
    with pytest.raises(BadInputError, match="unknown training key 'sed'"):
        add_runs(db, "ext", [{"sed": 1}])
    with pytest.raises(BadInputError, match="horizon"):
        add_runs(db, "ext", [{"horizon": 8, "batch_size": 16}])


def test_a_hook_adds_runs_and_the_scheduler_trains_them(setup: tuple[Database, Settings]) -> None:
    db, settings = setup

    class Adder(BaseHook):
        def __init__(self) -> None:
            self.added: list[int] = []
            self.ended: dict[int, str] = {}

        def on_run_ended(self, ctl: SchedulerControl, run_id: int, status: str) -> None:
            self.ended[run_id] = status
            if not self.added:  # after the grid's run: one more, with another seed
                self.added = ctl.add_runs([{**TRAIN, "snapshot_every": 1, "seed": 7}])

    hook = Adder()
    assert run(db, settings, hook) == "finished"
    assert len(hook.added) == 1 and hook.ended == {1: "finished", hook.added[0]: "finished"}
    assert rows(db, "SELECT seed, status, iterations_done FROM runs ORDER BY id") == [
        (0, "finished", ITERATIONS),
        (7, "finished", ITERATIONS),
    ]
    assert rows(db, "SELECT count(*) FROM buffer_results")[0][0] == 2 * ITERATIONS


def test_runs_added_from_elsewhere_are_picked_up_by_the_running_scheduler(
    setup: tuple[Database, Settings],
) -> None:
    db, settings = setup

    class Outsider(BaseHook):
        """Adds a run through the database, as another process would (not through the scheduler)."""

        done = False

        def on_evaluation(self, ctl: SchedulerControl, record: EvaluationRecord) -> None:
            if not self.done:
                add_runs(db, "ext", [{**TRAIN, "seed": 3}])
                self.done = True

    assert run(db, settings, Outsider()) == "finished"
    assert rows(db, "SELECT seed, status FROM runs ORDER BY id") == [(0, "finished"), (3, "finished")]


def test_evaluation_requests_have_their_own_budget_beside_the_protocol(
    setup: tuple[Database, Settings],
) -> None:
    db, settings = setup
    seen: list[EvaluationRecord] = []

    class Recorder(BaseHook):
        def on_evaluation(self, ctl: SchedulerControl, record: EvaluationRecord) -> None:
            seen.append(record)

    assert run(db, settings) == "finished"
    snaps = [r[0] for r in rows(db, "SELECT id FROM snapshots ORDER BY id")]
    n = request_evaluations(
        db, "ext", snaps[-2:], ["hopper", "hopper?torso_mass=3"], episodes=1, steps_per_seed=5
    )
    assert n == 4
    assert request_evaluations(db, "ext", snaps[-2:], ["hopper"], episodes=1, steps_per_seed=5) == 0
    with pytest.raises(BadInputError, match="not a protagonist snapshot"):
        request_evaluations(db, "ext", [10_000], ["hopper"], episodes=1, steps_per_seed=5)
    with pytest.raises(BadInputError, match="purpose"):
        request_evaluations(db, "ext", snaps, ["hopper"], episodes=1, steps_per_seed=5, purpose="protocol")

    assert run(db, settings, Recorder()) == "finished"
    assert {(r.snapshot_id, r.target, r.purpose, r.episodes, r.steps_per_seed) for r in seen} == {
        (sid, target, "validation", 1, 5)
        for sid in snaps[-2:]
        for target in ("hopper", "hopper?torso_mass=3")
    }
    assert all(r.request_id is not None and r.mean_return is not None for r in seen)
    # the protocol's results are as they were; the requests' are in their own view
    assert rows(db, "SELECT count(*), min(episodes) FROM buffer_results") == [(ITERATIONS, 2)]
    valid = rows(
        db, "SELECT snapshot_id, target, budget_episodes, steps_per_seed, episodes FROM validation_results"
    )
    assert sorted(valid) == sorted(
        (sid, target, 1, 5, 1) for sid in snaps[-2:] for target in ("hopper", "hopper?torso_mass=3")
    )
    # one snapshot, one target, two budgets
    assert rows(
        db, f"SELECT count(*) FROM evaluations WHERE snapshot_id = {snaps[-1]} AND target_env_id = 1"
    ) == [(2,)]
    # the request's new target is known, but not one of the experiment's targets
    assert rows(db, "SELECT name FROM target_envs ORDER BY id") == [("hopper",), ("hopper?torso_mass=3",)]
    assert rows(db, "SELECT count(*) FROM experiment_targets") == [(1,)]


def test_a_stop_request_kills_the_run_and_marks_it_pruned(
    setup: tuple[Database, Settings], workdir: Path
) -> None:
    db, settings = setup
    (workdir / "long.yaml").write_text(GRID.replace("name: ext", "name: long").replace("192", "512"))
    record_grid(db, load_grid(workdir / "long.yaml"))  # 8 iterations

    class Pruner(BaseHook):
        def __init__(self) -> None:
            self.ended: dict[int, str] = {}

        def on_evaluation(self, ctl: SchedulerControl, record: EvaluationRecord) -> None:
            if record.iteration == 1:
                assert ctl.request_stop(record.run_id, reason="below the median")

        def on_run_ended(self, ctl: SchedulerControl, run_id: int, status: str) -> None:
            self.ended[run_id] = status

    hook = Pruner()
    assert run(db, settings, hook, name="long") == "finished"
    assert hook.ended == {2: "pruned"}
    ((status, done, error),) = rows(db, "SELECT status, iterations_done, error FROM runs WHERE id = 2")
    assert (status, error) == ("pruned", "below the median")
    assert done < 8
    assert request_stop(db, 2) is False  # it has ended
    with pytest.raises(BadInputError, match="stopped as"):
        request_stop(db, 1, status="finished")


def test_a_stop_request_from_elsewhere_drops_a_pending_run(setup: tuple[Database, Settings]) -> None:
    db, settings = setup
    assert request_stop(db, 1, reason="not needed")
    assert run(db, settings) == "finished"
    assert rows(db, "SELECT status, iterations_done, attempts FROM runs") == [("pruned", 0, 0)]


def test_the_scheduler_keeps_running_while_a_hook_has_work(setup: tuple[Database, Settings]) -> None:
    db, settings = setup
    request_stop(db, 1)  # nothing of the grid's to train: only the hook keeps the scheduler going

    class Later(BaseHook):
        ticks = 0
        added: tuple[int, ...] = ()

        def on_tick(self, ctl: SchedulerControl) -> None:
            self.ticks += 1
            if self.ticks == 3:
                self.added = tuple(ctl.add_runs([{**TRAIN, "seed": 9}]))

        def finished(self) -> bool:
            return self.ticks >= 3

    hook = Later()
    assert run(db, settings, hook) == "finished"
    assert rows(db, f"SELECT status FROM runs WHERE id = {hook.added[0]}") == [("finished",)]


def test_a_freed_slot_is_filled_before_the_hooks_tick(setup: tuple[Database, Settings]) -> None:
    """A hook's on_tick may be slow (a tuner reads its study): the run waiting for the slot a finished
    run freed starts first, in the same pass of the loop."""
    db, settings = setup
    (second,) = add_runs(db, "ext", [{**TRAIN, "snapshot_every": 1, "seed": 3}])
    events: list[tuple[str, int]] = []

    class Shows(Quiet):
        def run_started(self, run_id: int, label: str, done: int, total: int) -> None:
            events.append(("started", run_id))

        def run_ended(self, run_id: int, status: str) -> None:
            events.append(("ended", run_id))

    class Ticks(BaseHook):
        def on_tick(self, ctl: SchedulerControl) -> None:
            events.append(("tick", 0))

    scheduler = Scheduler(
        db, settings, "ext", display=Shows(), backend=InProcessBackend(), hooks=[Ticks()], max_training_jobs=1
    )
    assert scheduler.run() == "finished"
    ended = events.index(("ended", 1))
    assert events[ended + 1] == ("started", second), events


def test_no_hooks_are_registered_yet(setup: tuple[Database, Settings]) -> None:
    assert hooks_for(setup[0], "ext") == []


def test_ctrl_c_leaves_no_run_running_and_the_experiment_interrupted(
    setup: tuple[Database, Settings],
) -> None:
    db, settings = setup

    class CtrlC(Quiet):
        def run_progress(self, run_id: int, done: int) -> None:
            raise KeyboardInterrupt  # as Ctrl-C does, after the first iteration is written

    with pytest.raises(KeyboardInterrupt):
        Scheduler(db, settings, "ext", display=CtrlC(), backend=InProcessBackend()).run()
    assert rows(db, "SELECT iterations_done FROM runs") == [(1,)]
    assert rows(db, "SELECT status FROM runs") == [("pending",)]
    with db.session() as s:
        from db.queries import experiment_summaries

        assert experiment_summaries(s, "ext")[0].to_dict()["status"] == "interrupted"
    assert run(db, settings) == "finished"  # the lease was given back: a new scheduler goes on


def test_runs_record_their_node_and_the_log_has_a_line_per_iteration(
    setup: tuple[Database, Settings], caplog: pytest.LogCaptureFixture
) -> None:
    db, settings = setup
    with caplog.at_level("INFO", logger="orch.scheduler"):
        assert run(db, settings) == "finished"
    assert rows(db, "SELECT DISTINCT node FROM runs") == [("in-process",)]
    lines = [r.getMessage() for r in caplog.records if " iteration " in r.getMessage()]
    assert [line.split(" return ")[0] for line in lines] == [
        f"run 1 iteration {i}/{ITERATIONS}" for i in range(1, ITERATIONS + 1)
    ]
    assert all("value_loss" in line and "steps/s" in line for line in lines)
