"""One write path: every write to an experiment goes through `db.writes`, fenced by the lease where a
scheduler may be running; a tuner or hook whose scheduler lost the lease writes nothing."""

from __future__ import annotations

import ast
import os
from pathlib import Path
from typing import Any

import optuna
import pytest
from factories import Quiet
from sqlalchemy import text

from db import writes
from db.lease import LeaseHeldError, LeaseLostError
from db.session import Database
from db.store import SnapshotStore
from orchestrator.experiments import (
    delete_experiment,
    plan_delete,
    prepare_resume,
    record_grid,
    request_cancel,
)
from orchestrator.grid.spec import load_grid
from orchestrator.scheduler.control import Control
from orchestrator.scheduler.hooks import BaseHook
from orchestrator.scheduler.inprocess import InProcessBackend
from orchestrator.scheduler.loop import Scheduler
from orchestrator.scheduler.recorder import Recorder
from orchestrator.settings import Settings
from orchestrator.tune.spec import parse_tune
from orchestrator.tune.tuner import Tuner, record_tune
from workers.jobs import IterationResult

ROOT = Path(__file__).resolve().parents[1]

TUNE = """
name: fenced
source: hopper
train: {algorithm: ppo, seed: 0, num_envs: 2, horizon: 32, batch_size: 32, epochs: 1, total_timesteps: 64,
        snapshot_every: 1}
search:
  clip: [0.1, 0.2, 0.3]
validation: [{env: hopper, torso_mass: 5}]
targets: [{env: hopper, torso_mass: 7}]
objective: {metric: best_snapshot, episodes: 1, steps_per_seed: 10}
evaluate: {episodes: 1, steps_per_seed: 10}
n_trials: 3
parallel: 1
sampler: {type: random, seed: 0}
pruner: none
"""

GRID = """
name: plain
source: hopper
train: {algorithm: ppo, seed: [0, 1], num_envs: 2, horizon: 32, batch_size: 32, total_timesteps: 64}
evaluate: {episodes: 1, steps_per_seed: 10, targets: [hopper]}
"""


def rows(db: Database, sql: str) -> list[Any]:
    with db.session() as s:
        return list(s.execute(text(sql)).all())


def take_over(db: Database) -> None:
    """What another scheduler's take-over does to the lease: the fencing token goes up."""
    with db.session() as s:
        s.execute(text("UPDATE experiment_leases SET token = token + 1, pid = 1, host = 'elsewhere'"))


def loaded(db: Database, name: str) -> tuple[Recorder, Control]:
    recorder = Recorder(db, name)
    recorder.load()
    return recorder, Control(recorder, picked_up=lambda: None, stop_due=lambda: None)


def what_the_study_holds(db: Database) -> list[Any]:
    return [
        rows(db, "SELECT count(*) FROM runs"),
        rows(db, "SELECT trial_number, run_id FROM tuning_trials ORDER BY trial_number"),
        rows(db, "SELECT chosen_run_id, finished_at FROM tuning_studies"),
        rows(db, "SELECT number, state FROM trials ORDER BY number"),
        rows(db, "SELECT count(*) FROM trial_values"),
        rows(db, "SELECT count(*) FROM trial_user_attributes"),
    ]


# --- the lease holder's writes --------------------------------------------------------------------


def test_a_tuner_whose_scheduler_lost_the_lease_writes_nothing(workdir: Path) -> None:
    db = Database(Settings.resolve().db_url)
    record_tune(db, parse_tune(TUNE, "fenced.yaml"))
    tuner = Tuner(db, "fenced", parse_tune(TUNE, "fenced.yaml"))
    recorder, ctl = loaded(db, "fenced")
    tuner.on_start(ctl)  # asks its first trial and adds its run, under the lease
    before = what_the_study_holds(db)
    assert before[0] == [(1,)] and len(before[1]) == 1 and before[3][0][1] == "RUNNING"

    # the trial's run finishes: the tuner would tell the study and ask the next trial
    with db.session() as s:
        s.execute(text("UPDATE runs SET status = 'finished'"))
    take_over(db)
    with pytest.raises(LeaseLostError):
        tuner.sync(ctl)
    assert what_the_study_holds(db) == before
    # and stays refused: Optuna's writes confirm the lease first, whoever makes them
    with pytest.raises(LeaseLostError):
        tuner.study.ask()
    with pytest.raises(LeaseLostError):
        tuner._mark_finished(ctl, None, None)
    assert what_the_study_holds(db) == before
    assert recorder.lost is not None


def test_the_same_tuner_with_its_lease_writes(workdir: Path) -> None:
    db = Database(Settings.resolve().db_url)
    record_tune(db, parse_tune(TUNE, "fenced.yaml"))
    tuner = Tuner(db, "fenced", parse_tune(TUNE, "fenced.yaml"))
    _, ctl = loaded(db, "fenced")
    tuner.on_start(ctl)
    with db.session() as s:
        s.execute(text("UPDATE runs SET status = 'finished'"))
    tuner.sync(ctl)  # asks the next trial: its run is added
    assert rows(db, "SELECT count(*) FROM tuning_trials") == [(2,)]
    tuner._mark_finished(ctl, None, None)
    assert rows(db, "SELECT finished_at IS NOT NULL FROM tuning_studies") == [(1,)]


class Writer(BaseHook):
    """A hook that writes a note of its own at every tick."""

    def on_tick(self, ctl: Any) -> None:
        from db.models import Experiment, Note
        from db.queries import get_experiment

        with ctl.write() as s:
            exp: Experiment = get_experiment(s, ctl.experiment)
            s.add(Note(experiment_id=exp.id, text="from a hook"))


def test_a_hook_writes_under_the_lease_and_not_after_a_take_over(workdir: Path) -> None:
    (workdir / "grid.yaml").write_text(GRID)
    db = Database(os.environ["ORCH_DB_URL"])
    record_grid(db, load_grid(workdir / "grid.yaml"))
    _, ctl = loaded(db, "plain")
    hook = Writer()
    hook.on_tick(ctl)
    assert rows(db, "SELECT count(*) FROM notes") == [(1,)]
    take_over(db)
    with pytest.raises(LeaseLostError):
        hook.on_tick(ctl)
    assert rows(db, "SELECT count(*) FROM notes") == [(1,)]


class TakeOverAtFirstIteration:
    """A training job during whose first iteration another scheduler takes the experiment."""

    def __init__(self, db: Database) -> None:
        self.db = db

    def __call__(self, config: Any, store_url: str, resume_uri: Any) -> TakeOverAtFirstIteration:
        return self

    def run_iterations(self, n: int) -> list[IterationResult]:
        take_over(self.db)
        return [IterationResult(1, 64, {"train_return": 1.0}, ())]


def test_a_scheduler_that_lost_its_lease_stops_and_its_hooks_write_nothing(workdir: Path) -> None:
    (workdir / "grid.yaml").write_text(GRID)
    settings = Settings.resolve()
    db = Database(settings.db_url)
    record_grid(db, load_grid(workdir / "grid.yaml"))
    backend = InProcessBackend(trainer_factory=TakeOverAtFirstIteration(db))
    scheduler = Scheduler(db, settings, "plain", display=Quiet(), backend=backend, hooks=[Writer()])
    with pytest.raises(LeaseLostError):
        scheduler.run()
    # the hook's notes before the take-over landed; none after it, nor the iteration's metrics
    assert rows(db, "SELECT count(*) FROM train_metrics") == [(0,)]
    notes = rows(db, "SELECT count(*) FROM notes")[0][0]
    with pytest.raises(LeaseLostError):
        scheduler.control.confirm_lease()
    assert rows(db, "SELECT count(*) FROM notes")[0][0] == notes


# --- a command's own lease --------------------------------------------------------------------------


def test_resume_and_delete_take_the_lease_and_fail_while_a_scheduler_holds_it(workdir: Path) -> None:
    (workdir / "grid.yaml").write_text(GRID)
    db = Database(os.environ["ORCH_DB_URL"])
    record_grid(db, load_grid(workdir / "grid.yaml"))
    recorder, _ = loaded(db, "plain")  # a live scheduler (this process) holds it
    with pytest.raises(LeaseHeldError):
        prepare_resume(db, "plain")
    assert rows(db, "SELECT status FROM experiments") == [("running",)]
    store = SnapshotStore(os.environ["ORCH_STORE_URL"])
    with pytest.raises(LeaseHeldError):
        delete_experiment(db, store, plan_delete(db, "plain"))
    assert rows(db, "SELECT count(*) FROM runs") == [(2,)]
    recorder.mark_stopped()
    assert prepare_resume(db, "plain") == (2, 0)
    # the command gave the lease back (token 2): the next scheduler takes it over
    again, _ = loaded(db, "plain")
    assert again.token == 3
    again.mark_stopped()
    delete_experiment(db, store, plan_delete(db, "plain"))
    assert rows(db, "SELECT count(*) FROM experiments") == [(0,)]


def test_a_cancel_is_a_request_a_running_scheduler_acts_on(workdir: Path) -> None:
    (workdir / "grid.yaml").write_text(GRID)
    db = Database(os.environ["ORCH_DB_URL"])
    record_grid(db, load_grid(workdir / "grid.yaml"))
    recorder, _ = loaded(db, "plain")
    assert request_cancel(db, "plain").status == "running"
    assert recorder.cancel_requested()


def test_an_unfenced_write_names_its_reason(workdir: Path) -> None:
    db = Database(os.environ["ORCH_DB_URL"])
    with pytest.raises(TypeError, match="names its reason"):
        with writes.unfenced(db, "because"):  # type: ignore[arg-type]
            pass


# --- the rule, in the code ----------------------------------------------------------------------------

WRITE_METHODS = {"add", "add_all", "delete", "merge"}
"""Session methods that write"""
WRITE_STATEMENTS = {"update", "insert", "delete"}
"""SQLAlchemy statement builders that write"""
WRITE_HELPERS = {"insert_runs", "insert_evaluation_requests", "add_pending_runs", "mark_stop"}
"""orch's helpers that write in the session they are given"""


def _opens_plain_session(node: ast.With) -> bool:
    return any(
        isinstance(c := item.context_expr, ast.Call)
        and isinstance(c.func, ast.Attribute)
        and c.func.attr == "session"
        for item in node.items
    )


def _writes(body: list[ast.stmt]) -> set[str]:
    found: set[str] = set()
    for stmt in body:
        for node in ast.walk(stmt):
            if isinstance(node, ast.Call):
                f = node.func
                if isinstance(f, ast.Attribute) and f.attr in WRITE_METHODS and isinstance(f.value, ast.Name):
                    found.add(f"{f.value.id}.{f.attr}")
                name = f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else ""
                if name in WRITE_STATEMENTS | WRITE_HELPERS:
                    found.add(name)
            targets = node.targets if isinstance(node, ast.Assign) else []
            for t in targets:
                if isinstance(t, ast.Attribute) and isinstance(t.value, ast.Name) and t.value.id != "self":
                    found.add(f"{t.value.id}.{t.attr} =")
    return found


def plain_session_writes(root: Path) -> list[str]:
    """Functions of orch, orchestrator and bench-free packages that write inside a bare
    `Database.session()`: the rule is that there are none."""
    out = []
    files = [*root.glob("orchestrator/**/*.py"), *root.glob("orch/*.py")]
    for path in sorted(files):
        tree = ast.parse(path.read_text())
        for fn in ast.walk(tree):
            if not isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef):
                continue
            for node in ast.walk(fn):
                if (
                    isinstance(node, ast.With)
                    and _opens_plain_session(node)
                    and (found := _writes(node.body))
                ):
                    out.append(f"{path.relative_to(root)}:{node.lineno} {fn.name}: {sorted(found)}")
    return out


def test_no_write_goes_around_the_write_api() -> None:
    assert plain_session_writes(ROOT) == []


def test_the_rule_catches_a_write_in_a_bare_session(tmp_path: Path) -> None:
    (tmp_path / "orchestrator").mkdir()
    (tmp_path / "orchestrator" / "sneaky.py").write_text(
        "def f(db, exp):\n"
        "    with db.session() as s:\n"
        "        exp.status = 'finished'\n"
        "def g(db):\n"
        "    with db.session() as s:\n"
        "        s.add(object())\n"
        "def reads(db):\n"
        "    with db.session() as s:\n"
        "        return s.get(object, 1)\n"
    )
    found = plain_session_writes(tmp_path)
    assert [line.split(":")[0] for line in found] == ["orchestrator/sneaky.py"] * 2
    assert "f:" in found[0] and "g:" in found[1]


def test_optunas_write_methods_are_all_fenced() -> None:
    """Every write method of Optuna's storage, and every one its cache calls on the RDB storage
    behind it (private ones included), is guarded: an Optuna upgrade that adds one fails here."""
    import inspect
    import re

    from optuna.storages._cached_storage import _CachedStorage

    from orchestrator.tune.storage import OPTUNA_WRITES

    writing = ("create_", "delete_", "set_", "_create_", "_set_", "record_")
    base = {m for m in dir(optuna.storages.BaseStorage) if m.startswith(writing)}
    via_cache = set(re.findall(r"self\._backend\.(\w+)", inspect.getsource(_CachedStorage)))
    assert base | {m for m in via_cache if m.startswith(writing)} <= set(OPTUNA_WRITES)
