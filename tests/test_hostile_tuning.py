"""Defects a hostile review found in tune, delete, submit and `db upgrade` (each test failed before its
fix): the tuner asks only for trials it can start, a resumed study does not repeat its sampler's draws,
tune files are read as strictly and held to the same limits as grids, a study and its Optuna rows go
together, a study's name is its own, and racing submits both succeed."""

from __future__ import annotations

import itertools
import threading
from pathlib import Path

import optuna
import pytest
from sqlalchemy import create_engine, func, select, text
from typer.testing import CliRunner

from db.migrate import VERSION_TABLE, head_revision
from db.models import Experiment, Run, RunStatus, Snapshot, TuningStudy
from db.session import Database
from db.store import SnapshotStore
from orchestrator.cli import app
from orchestrator.errors import SpecError
from orchestrator.experiments import delete_experiment, plan_delete, record_grid
from orchestrator.grid.spec import parse_grid
from orchestrator.tune.spec import parse_tune
from orchestrator.tune.tuner import Tuner, record_tune
from tests.test_tuning import TUNE, start

SMALL_SPACE = TUNE.replace("entropy_coef: [0.0, 0.01, 0.5]", "entropy_coef: [0.0, 0.01]")


# --- D1: the tuner never asks for more trials than it can start ---------------------------------------


def test_a_small_space_with_many_trials_asks_only_as_many_as_it_trains(db: Database) -> None:
    text_ = SMALL_SPACE.replace("n_trials: 4", "n_trials: 100000").replace("parallel: 2", "parallel: 3")
    tuner, sched = start(db, text_)
    tuner.on_start(sched)
    assert len(tuner.study.trials) <= 3  # two configurations: at most `parallel` trials wait on them
    sched.step()
    with db.session() as s:
        assert s.scalar(select(func.count()).select_from(Run)) <= 2
    for _ in range(10):  # the runs finish; a sync asks a bounded number of trials, told at once
        sched.step()
        assert len(tuner.study.trials) <= 3 + 10 * 65


# --- D3: a resumed study does not repeat its sampler's draws -------------------------------------------


CONTINUOUS = TUNE.replace("entropy_coef: [0.0, 0.01, 0.5]", "clip: {low: 0.01, high: 0.3}").replace(
    "parallel: 2", "parallel: 1"
)


def test_a_resumed_seeded_study_draws_new_parameters(db: Database) -> None:
    tuner, sched = start(db, CONTINUOUS)
    tuner.on_start(sched)
    first = [t.params["clip"] for t in tuner.study.trials]
    again = Tuner(db, "study", parse_tune(CONTINUOUS, "study.yaml"))  # `orch resume`: a new process
    sched.tuner = again
    again.on_start(sched)
    for _ in range(30):
        sched.step()
    clips = [t.params["clip"] for t in again.study.trials]
    assert len(clips) == 4 and clips[: len(first)] == first
    assert len(set(clips)) == 4  # the first draws were not drawn again


def test_a_new_study_is_reproducible_from_its_file(tmp_path: Path) -> None:
    draws = []
    for i in range(2):
        db = Database(f"sqlite:///{tmp_path / f'{i}.db'}")
        tuner, sched = start(db, CONTINUOUS)
        tuner.on_start(sched)
        draws.append([t.params for t in tuner.study.trials])
        db.dispose()
    assert draws[0] == draws[1]


# --- D4, D9, D10: tune files are read strictly and held to the grid's limits ----------------------------


@pytest.mark.parametrize(
    "old, new, key",
    [
        (
            "episodes: 2, steps_per_seed: 100}",
            "episodes: 100000000000000000000, steps_per_seed: 100}",
            "objective.episodes",
        ),
        (
            "episodes: 2, steps_per_seed: 100}",
            "episodes: 2, steps_per_seed: 100000000000000000000}",
            "objective.steps_per_seed",
        ),
        ("n_trials: 4", "n_trials: 1000000000000000000000000000000", "n_trials"),
        ("n_trials: 4", "n_trials: 200000", "n_trials"),
        ("seed: 0}", "seed: 4294967296}", "sampler.seed"),
        ("parallel: 2", "parallel: 100000", "parallel"),
        ("num_envs: 1, horizon: 64,", "num_envs: 1024, horizon: 2048,", "train.horizon"),
    ],
)
def test_a_tune_file_past_a_limit_is_refused_naming_the_key(old: str, new: str, key: str) -> None:
    assert old in TUNE
    with pytest.raises(SpecError) as info:
        parse_tune(TUNE.replace(old, new), "t.yaml")
    assert f"t.yaml: {key}:" in str(info.value) and len(str(info.value)) <= 400


def test_a_searched_key_is_checked_at_the_corners_of_its_range() -> None:
    text_ = TUNE.replace("total_timesteps: 256, ", "").replace(
        "entropy_coef: [0.0, 0.01, 0.5]", "total_timesteps: {low: 256, high: 10000000000}"
    )
    with pytest.raises(
        SpecError, match=r"search\.total_timesteps: gives .* iterations.*corner total_timesteps=10000000000"
    ):
        parse_tune(text_, "t.yaml")
    text_ = TUNE.replace("entropy_coef: [0.0, 0.01, 0.5]", "batch_size: {low: 16, high: 128}").replace(
        "batch_size: 32, ", ""
    )
    with pytest.raises(SpecError, match=r"search.batch_size: must be <= horizon \(128 > 64\)"):
        parse_tune(text_, "t.yaml")


@pytest.mark.parametrize(
    "text_, match",
    [
        (TUNE.replace("n_trials: 4", "n_trials: 4\nn_trials: 5"), "duplicate key 'n_trials'"),
        (TUNE.replace("parallel: 2", "parallel: &p 2\npruner_alias: *p"), "alias"),
        (TUNE + "x: " + "[" * 5000 + "]" * 5000 + "\n", "nest"),
    ],
)
def test_tune_files_are_read_as_strictly_as_grids(text_: str, match: str) -> None:
    with pytest.raises(SpecError, match=match) as info:
        parse_tune(text_, "t.yaml")
    assert len(str(info.value)) <= 400


def test_a_study_with_a_bad_seed_writes_nothing_and_status_keeps_working(
    db: Database, tmp_path: Path
) -> None:
    path = tmp_path / "t.yaml"
    path.write_text(TUNE.replace("seed: 0}", "seed: 4294967296}"))
    result = CliRunner().invoke(app, ["tune", str(path), "--db", db.url])
    assert result.exit_code == 2 and "sampler.seed" in result.stderr
    with db.session() as s:
        assert s.scalar(select(func.count()).select_from(Experiment)) == 0
    assert CliRunner().invoke(app, ["status", "--db", db.url]).exit_code == 0


def test_status_survives_a_study_whose_optuna_rows_are_missing(db: Database) -> None:
    start(db)
    optuna.delete_study(study_name="study", storage=db.url)
    result = CliRunner().invoke(app, ["status", "--db", db.url])
    assert result.exit_code == 0, result.output
    assert "Traceback" not in result.output


# --- D2, D5: a study and its Optuna rows are deleted together, finished or not ------------------------


class NoObjects:
    """A store that holds nothing (the scripted scheduler's snapshots name no real object)."""

    def delete(self, uri: str) -> bool:
        return False


def test_a_finished_study_is_deleted_with_its_optuna_rows(db: Database, tmp_path: Path) -> None:
    _, sched = start(db)
    sched.run()
    with db.session() as s:
        assert s.get(TuningStudy, 1).chosen_run_id is not None  # what blocked the delete
    plan = plan_delete(db, "study")
    assert plan.runs >= 2 and plan.objects == ("file://x",)  # the scripted snapshots' one fake object
    delete_experiment(db, NoObjects(), plan)
    with db.session() as s:
        assert s.scalar(select(func.count()).select_from(Run)) == 0
        assert s.scalar(select(func.count()).select_from(TuningStudy)) == 0
    assert "study" not in optuna.get_all_study_names(storage=db.url)
    # a new study under the name starts from nothing
    other = TUNE.replace("n_trials: 4", "n_trials: 2")
    outcome = record_tune(db, parse_tune(other, "other.yaml"))
    assert outcome.created and outcome.trials == 0


def test_a_tune_over_leftover_optuna_rows_is_refused(db: Database) -> None:
    study = optuna.create_study(study_name="study", storage=db.url)
    study.optimize(lambda t: t.suggest_float("x", 0, 1), n_trials=1)
    with pytest.raises(SpecError, match="Optuna study 'study' with trials but no experiment"):
        record_tune(db, parse_tune(TUNE, "study.yaml"))


# --- D12: a study's name is its own ---------------------------------------------------------------------


GRID = """\
name: study
source: hopper
train: {num_envs: 1, horizon: 64, batch_size: 32, total_timesteps: 256, clip: 0.5}
evaluate: {targets: [{env: hopper, torso_mass: 5}], episodes: 2, steps_per_seed: 100}
"""


def test_a_grid_under_a_study_s_name_is_refused(db: Database) -> None:
    start(db)
    with pytest.raises(SpecError, match="is a tuning study"):
        record_grid(db, parse_grid(GRID, "g.yaml"))
    with db.session() as s:
        assert s.scalar(select(func.count()).select_from(Run)) == 0


def test_a_tune_under_a_grid_s_name_is_refused(db: Database) -> None:
    record_grid(db, parse_grid(GRID, "g.yaml"))
    with pytest.raises(SpecError, match="is not a study"):
        record_tune(db, parse_tune(TUNE, "study.yaml"))


# --- D14: racing identical submits ----------------------------------------------------------------------


def test_two_identical_submits_at_once_both_succeed(db: Database, monkeypatch: pytest.MonkeyPatch) -> None:
    """The other submit inserts the experiment between this one's look and its insert."""
    from orchestrator import experiments

    grid = parse_grid(GRID.replace("name: study", "name: race"), "g.yaml")
    original = experiments.provenance.collect
    raced = threading.Event()

    def the_other_submit_wins() -> dict[str, object]:
        if not raced.is_set():
            raced.set()
            record_grid(db, grid)  # a second process, as far as the database can tell
        return original()

    monkeypatch.setattr(experiments.provenance, "collect", the_other_submit_wins)
    outcome = record_grid(db, grid)
    assert raced.is_set()
    assert not outcome.created and outcome.new_runs == 0 and outcome.existing_runs == 1
    with db.session() as s:
        assert s.scalar(select(func.count()).select_from(Experiment)) == 1
        assert s.scalar(select(func.count()).select_from(Run)) == 1


# --- D16, D6: objects and provenance after deletes ------------------------------------------------------


def _experiment_with_snapshot(
    db: Database, store: SnapshotStore, name: str, payload: bytes
) -> tuple[int, str]:
    import torch

    stored = store.put_tensors({"w": torch.tensor(list(payload), dtype=torch.float32)}, {"format": "x"})
    with db.session() as s:
        exp = Experiment(name=name, spec_yaml="", source="hopper", evaluate_json="{}", provenance_json="{}")
        s.add(exp)
        s.flush()
        run = Run(
            experiment_id=exp.id, key=f"k{name}", algorithm="ppo", clip=0.2, seed=0, config_json="{}",
            status=RunStatus.FINISHED, total_iterations=1, total_timesteps=1,
        )  # fmt: skip
        s.add(run)
        s.flush()
        snap = Snapshot(
            run_id=run.id, role="protagonist", iteration=1, timesteps=1, uri=stored.uri, sha256=stored.sha256,
            bytes=stored.bytes,
        )  # fmt: skip
        s.add(snap)
        s.flush()
        return snap.id, stored.uri


def _fine_tuned_from(db: Database, name: str, snapshot_id: int, uri: str) -> None:
    with db.session() as s:
        exp = Experiment(name=name, spec_yaml="", source="hopper", evaluate_json="{}", provenance_json="{}")
        s.add(exp)
        s.flush()
        s.add(
            Run(
                experiment_id=exp.id,
                key=f"k{name}",
                algorithm="ppo",
                clip=0.2,
                seed=0,
                config_json="{}",
                status=RunStatus.FINISHED,
                total_iterations=1,
                total_timesteps=1,
                init_snapshot_id=snapshot_id,
                init_uri=uri,
                init_origin=f"snapshot {snapshot_id}",
            )
        )


def test_an_object_kept_for_a_fine_tuned_run_goes_when_both_experiments_do(
    db: Database, store: SnapshotStore
) -> None:
    snapshot_id, uri = _experiment_with_snapshot(db, store, "source", b"abc")
    _fine_tuned_from(db, "tuned", snapshot_id, uri)
    delete_experiment(db, store, plan_delete(db, "source"))
    assert store.verify(uri) is None  # kept: the fine-tuned run still starts from it
    plan = plan_delete(db, "tuned")
    assert uri in plan.objects
    delete_experiment(db, store, plan)
    assert store.verify(uri) is not None  # gone


def test_provenance_never_names_a_snapshot_that_reused_a_deleted_id(
    db: Database, store: SnapshotStore
) -> None:
    snapshot_id, uri = _experiment_with_snapshot(db, store, "source", b"abc")
    _fine_tuned_from(db, "tuned", snapshot_id, uri)
    delete_experiment(db, store, plan_delete(db, "source"))
    reused, _ = _experiment_with_snapshot(db, store, "newer", b"xyz")
    assert reused == snapshot_id  # SQLite hands the id out again
    with db.session() as s:
        run = s.scalar(select(Run).where(Run.key == "ktuned"))
        assert run.init_snapshot_id is None and run.init_uri == uri  # where it started is still said


# --- D11: db upgrade on a newer database ----------------------------------------------------------------


def test_upgrading_a_database_of_a_newer_orch_is_one_line_naming_both_revisions(db: Database) -> None:
    engine = create_engine(db.url)
    with engine.begin() as conn:
        conn.execute(text(f"UPDATE {VERSION_TABLE} SET version_num = '9999'"))
    engine.dispose()
    result = CliRunner().invoke(app, ["db", "upgrade", "--db", db.url])
    assert result.exit_code == 2, result.output
    assert "9999" in result.stderr and head_revision() in result.stderr
    assert "Traceback" not in result.output and len(result.stderr.splitlines()) <= 2


def test_an_upgrade_through_a_table_rebuild_keeps_the_rows_that_reference_it(tmp_path: Path) -> None:
    """SQLite rebuilds a table to change a constraint; with foreign keys on, dropping the old table
    would delete every row under it by ON DELETE CASCADE."""
    from alembic import command

    from db.migrate import alembic_config, upgrade
    from db.session import make_engine

    engine = make_engine(f"sqlite:///{tmp_path / 'old.db'}")
    with engine.begin() as conn:
        command.upgrade(alembic_config(conn), "0008")
        conn.execute(text(
            "INSERT INTO experiments (id, name, spec_yaml, source, evaluate_json, created_at, status) "
            "VALUES (1, 'a', '', 'hopper', '{}', CURRENT_TIMESTAMP, 'finished');"
        ))  # fmt: skip
        conn.execute(text(
            "INSERT INTO runs (id, experiment_id, key, algorithm, clip, seed, config_json, status, attempts, "
            "iterations_done, total_iterations, timesteps_done, total_timesteps, planned_snapshots) "
            "VALUES (1, 1, 'k', 'ppo', 0.2, 0, '{}', 'finished', 0, 1, 1, 1, 1, 1)"
        ))  # fmt: skip
        conn.execute(text(
            "INSERT INTO tuning_studies (experiment_id, study_name, spec_yaml, created_at, chosen_run_id) "
            "VALUES (1, 's', '', CURRENT_TIMESTAMP, 1)"
        ))  # fmt: skip
        conn.execute(text("INSERT INTO tuning_trials (experiment_id, trial_number, run_id) VALUES (1, 0, 1)"))
    assert upgrade(engine) == ("0008", head_revision())
    with engine.connect() as conn:
        assert conn.execute(text("SELECT count(*) FROM tuning_trials")).scalar() == 1
        assert conn.execute(text("SELECT chosen_run_id FROM tuning_studies")).scalar() == 1
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
    engine.dispose()


BASELINE_ROWS = (
    "INSERT INTO experiments (id, name, spec_yaml, source, evaluate_json, created_at, status) "
    "VALUES (1, 'a', '', 'hopper', '{}', CURRENT_TIMESTAMP, 'finished')",
    "INSERT INTO target_envs (id, name, base, params_json) VALUES (1, 'hopper', 'hopper', '{}')",
    "INSERT INTO experiment_targets (experiment_id, target_env_id) VALUES (1, 1)",
    "INSERT INTO runs (id, experiment_id, key, algorithm, clip, seed, config_json, status, attempts, "
    "iterations_done, total_iterations, timesteps_done, total_timesteps, planned_snapshots) "
    "VALUES (1, 1, 'k', 'ppo', 0.2, 0, '{}', 'finished', 0, 1, 1, 1, 1, 1)",
    "INSERT INTO snapshots (id, run_id, role, iteration, timesteps, uri, sha256, bytes, created_at) "
    "VALUES (1, 1, 'protagonist', 1, 1, 'u', 's', 1, CURRENT_TIMESTAMP)",
    "INSERT INTO train_metrics (run_id, iteration, phase, timesteps) VALUES (1, 1, 'protagonist', 1)",
    "INSERT INTO evaluations (id, snapshot_id, target_env_id, episodes, mean_return, std_return, "
    "mean_length, created_at) VALUES (1, 1, 1, 1, 1.0, 0.0, 1.0, CURRENT_TIMESTAMP)",
    'INSERT INTO episodes (evaluation_id, seed, episode, "return", length, complete) '
    "VALUES (1, 0, 0, 1.0, 1, 1)",
)
"""a row in every table of the baseline schema that a later revision rebuilds or references"""


def test_the_migrations_walk_up_one_by_one_keeping_every_row(tmp_path: Path) -> None:
    from alembic.script import ScriptDirectory

    from db.migrate import BASELINE, alembic_config, upgrade
    from db.session import make_engine

    revisions = [s.revision for s in ScriptDirectory.from_config(alembic_config()).walk_revisions()][::-1]
    assert revisions[0] == BASELINE and revisions[-1] == head_revision()
    engine = make_engine(f"sqlite:///{tmp_path / 'walk.db'}")
    upgrade(engine, BASELINE)
    with engine.begin() as conn:
        for statement in BASELINE_ROWS:
            conn.execute(text(statement))
    tables = ("experiments", "runs", "snapshots", "train_metrics", "evaluations", "episodes")
    for before, revision in itertools.pairwise(revisions):
        assert upgrade(engine, revision) == (before, revision)
        with engine.connect() as conn:
            counts = {t: conn.execute(text(f"SELECT count(*) FROM {t}")).scalar() for t in tables}
            assert counts == dict.fromkeys(tables, 1), revision
            assert conn.execute(text("SELECT count(*) FROM buffer_results")).scalar() == 1, revision
    engine.dispose()


def test_the_newest_revision_goes_down_and_up_again(tmp_path: Path) -> None:
    from alembic import command

    from db.migrate import alembic_config, upgrade
    from db.session import make_engine

    engine = make_engine(f"sqlite:///{tmp_path / 'down.db'}")
    upgrade(engine, "0008")
    upgrade(engine)
    with engine.begin() as conn:
        conn.exec_driver_sql("PRAGMA foreign_keys=OFF")
    with engine.begin() as conn:
        command.downgrade(alembic_config(conn), "0008")
    assert upgrade(engine) == ("0008", head_revision())
    engine.dispose()


def test_every_foreign_key_says_what_a_delete_does() -> None:
    """CASCADE or SET NULL, except the target envs, which are shared and never deleted (NO ACTION)."""
    from db.models import Base

    for table in Base.metadata.tables.values():
        for fk in table.foreign_keys:
            if fk.column.table.name == "target_envs":
                assert fk.ondelete is None, (table.name, fk.parent.name)
            else:
                assert fk.ondelete in ("CASCADE", "SET NULL"), (table.name, fk.parent.name)
