"""The tuner against a scripted scheduler: trials asked, reported, pruned, told; resume; the study."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import optuna
import pytest
from sqlalchemy import func, select

from db.models import (
    Evaluation,
    Experiment,
    Role,
    Run,
    RunStatus,
    Snapshot,
    TargetEnv,
    TuningStudy,
    TuningTrial,
)
from db.session import Database
from orchestrator.grid.spec import RunSpec, run_key
from orchestrator.tune import tuner as tuning
from orchestrator.tune.spec import parse_tune
from orchestrator.tune.tuner import HELDOUT, Tuner, record_tune

TUNE = """
name: study
source: hopper
train: {algorithm: ppo, num_envs: 1, horizon: 64, batch_size: 32, total_timesteps: 256, snapshot_every: 1}
search:
  entropy_coef: [0.0, 0.01, 0.5]
validation: [{env: hopper, torso_mass: 5}]
targets: [{env: hopper, torso_mass: 7}]
objective: {metric: best_snapshot, episodes: 2, steps_per_seed: 100}
evaluate: {episodes: 8, steps_per_seed: 200}
n_trials: 4
parallel: 2
sampler: {type: random, seed: 0}
pruner: {type: median, n_startup_trials: 2}
"""
VALIDATION, HELD_OUT = "hopper?torso_mass=5", "hopper?torso_mass=7"


def validation_return(config: dict, iteration: int) -> float:
    """A large entropy bonus makes a poor policy; the small one is best; returns climb with training."""
    quality = {0.0: 100.0, 0.01: 150.0, 0.5: 1.0}[config["entropy_coef"]]
    return quality * iteration


class ScriptedScheduler:
    """What the scheduler does for a hook, one iteration of every live run per step, in this process."""

    def __init__(self, db: Database, name: str, tuner: Tuner) -> None:
        self.db, self.name, self.tuner = db, name, tuner
        self.stopped: list[int] = []
        self.heldout_requests: list[tuple[list[int], list[str], dict]] = []

    # the ctl the hook gets (this scripted scheduler holds no lease: its writes are plain sessions)
    def write(self) -> Any:
        return self.db.session()

    def confirm_lease(self) -> None:
        pass

    def add_runs(self, configs: list[dict]) -> list[int]:
        ids = []
        with self.db.session() as s:
            exp = s.scalar(select(Experiment).where(Experiment.name == self.name))
            for config in configs:
                spec = RunSpec(key=run_key(config), config=config)
                run = Run(
                    experiment_id=exp.id,
                    key=spec.key,
                    algorithm=spec.algorithm,
                    clip=spec.clip,
                    seed=spec.seed,
                    config_json=json.dumps(config, sort_keys=True),
                    status=RunStatus.PENDING,
                    total_iterations=spec.total_iterations,
                    total_timesteps=spec.total_timesteps,
                )
                s.add(run)
                s.flush()
                ids.append(run.id)
        return ids

    def request_stop(self, run_id: int, status: str = "pruned", reason: str = "") -> None:
        self.stopped.append(run_id)
        with self.db.session() as s:
            s.get(Run, run_id).status = RunStatus.PRUNED

    def request_evaluations(self, snapshot_ids, target_names, **kw) -> int:  # type: ignore[no-untyped-def]
        self.heldout_requests.append((list(snapshot_ids), list(target_names), kw))
        with self.db.session() as s:
            for sid in snapshot_ids:
                for t in target_names:
                    env = s.scalar(select(TargetEnv).where(TargetEnv.name == t))
                    if env is None:
                        env = TargetEnv(name=t, base="hopper", params_json="{}")
                        s.add(env)
                        s.flush()
                    s.add(
                        Evaluation(
                            snapshot_id=sid,
                            target_env_id=env.id,
                            purpose=kw["purpose"],
                            budget=f"e{kw['episodes']}-s{kw['steps_per_seed']}-det",
                            episodes=kw["episodes"],
                            mean_return=float(sid),
                            std_return=0.0,
                            mean_length=1.0,
                        )
                    )
        self.tuner.on_evaluation(self, None)
        return len(snapshot_ids) * len(target_names)

    # the loop
    def step(self) -> bool:
        """Train one iteration of every live run and evaluate its snapshot; False when nothing is live."""
        with self.db.session() as s:
            live = list(s.scalars(select(Run).where(Run.status.in_((RunStatus.PENDING, RunStatus.RUNNING)))))
            work = [
                (r.id, json.loads(r.config_json), r.iterations_done + 1, r.total_iterations) for r in live
            ]
        for run_id, config, it, total in work:
            with self.db.session() as s:
                run = s.get(Run, run_id)
                if run.status not in (RunStatus.PENDING, RunStatus.RUNNING):
                    continue
                run.status = RunStatus.RUNNING
                run.iterations_done = it
                snap = Snapshot(
                    run_id=run_id,
                    role=Role.PROTAGONIST,
                    iteration=it,
                    timesteps=it * 64,
                    train_return=float(it),
                    uri="file://x",
                    sha256="0" * 64,
                    bytes=1,
                )
                s.add(snap)
                s.flush()
                env = s.scalar(select(TargetEnv).where(TargetEnv.name == VALIDATION))
                s.add(
                    Evaluation(
                        snapshot_id=snap.id,
                        target_env_id=env.id,
                        episodes=2,
                        mean_return=validation_return(config, it),
                        std_return=0.0,
                        mean_length=1.0,
                    )
                )
                if it >= total:
                    run.status = RunStatus.FINISHED
            self.tuner.on_evaluation(self, None)
            if it >= total:
                self.tuner.on_run_ended(self, run_id, "finished")
        self.tuner.on_tick(self)
        return bool(work)

    def run(self, max_steps: int = 100) -> None:
        self.tuner.on_start(self)
        for _ in range(max_steps):
            if not self.step() and self.tuner.finished():
                return
        raise AssertionError("the study did not finish")


def start(db: Database, text: str = TUNE) -> tuple[Tuner, ScriptedScheduler]:
    spec = parse_tune(text, "study.yaml")
    record_tune(db, spec)
    tuner = Tuner(db, "study", spec)
    return tuner, ScriptedScheduler(db, "study", tuner)


def test_a_study_runs_its_trials_and_is_kept_in_the_experiment_database(db: Database) -> None:
    _, sched = start(db)
    sched.run()
    study = optuna.load_study(study_name="study", storage=db.url)
    assert len(study.trials) == 4
    assert all(t.state.is_finished() for t in study.trials)
    with db.session() as s:
        runs = s.scalar(select(func.count()).select_from(Run))
        mapped = s.execute(select(TuningTrial.trial_number, TuningTrial.run_id)).all()
        row = s.get(TuningStudy, 1)
    assert sorted(n for n, _ in mapped) == [0, 1, 2, 3]
    assert runs == len({r for _, r in mapped})  # trials that sampled the same configuration share its run
    complete = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    best = max(complete, key=lambda t: t.value)
    assert row.finished_at is not None and row.chosen_iteration == best.user_attrs["best_iteration"]
    assert row.chosen_run_id == dict(mapped)[best.number]
    # every snapshot's validation return is the trial's intermediate value at its iteration
    for t in complete:
        config = {"entropy_coef": t.params["entropy_coef"]}
        assert t.intermediate_values == {it: validation_return(config, it) for it in range(1, 5)}
        assert t.value == validation_return(config, 4) and t.user_attrs["best_iteration"] == 4
    # the held-out targets see the chosen snapshots (and the best trial's last and source-best) only
    ((ids, targets, kw),) = sched.heldout_requests
    assert targets == [HELD_OUT] and kw["purpose"] == HELDOUT and kw["episodes"] == 8
    with db.session() as s:
        n_snapshots = s.scalar(select(func.count()).select_from(Snapshot))
    assert 1 <= len(ids) < n_snapshots


def test_results_reach_the_study_once_per_pass_of_the_loop(
    db: Database, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Evaluations and run ends are noted; the study is brought up to date at the scheduler's next tick,
    once however many came in (Optuna's storage is several round trips a read)."""
    monkeypatch.setattr(tuning, "SYNC_EVERY_S", 3600.0)  # no sync by the clock in this test
    tuner, sched = start(db)
    tuner.on_start(sched)
    syncs: list[int] = []
    sync = tuner.sync
    monkeypatch.setattr(tuner, "sync", lambda ctl: syncs.append(1) or sync(ctl))
    assert sched.step()  # one iteration of both live runs: two evaluations noted, then one tick
    assert len(syncs) == 1
    for t in tuner.study.trials:
        assert t.intermediate_values == {1: validation_return(t.params, 1)}
    syncs.clear()
    for _ in range(5):
        tuner.on_evaluation(sched, None)
    tuner.on_run_ended(sched, 1, "finished")
    assert syncs == []
    tuner.on_tick(sched)
    tuner.on_tick(sched)  # nothing new since: no second sync
    assert len(syncs) == 1


def test_a_trial_with_poor_validation_returns_is_pruned_and_its_run_stopped(db: Database) -> None:
    tuner, sched = start(db, TUNE.replace("parallel: 2", "parallel: 1"))
    for value in (0.0, 0.01, 0.5, 0.01):
        tuner.study.enqueue_trial({"entropy_coef": value})
    sched.run()
    states = [t.state for t in tuner.study.trials]
    assert states == [optuna.trial.TrialState.COMPLETE] * 2 + [optuna.trial.TrialState.PRUNED] + [
        optuna.trial.TrialState.COMPLETE
    ]
    pruned = tuner.study.trials[2]
    assert list(pruned.intermediate_values) == [1]  # stopped at its first snapshot
    with db.session() as s:
        run_of = dict(s.execute(select(TuningTrial.trial_number, TuningTrial.run_id)).all())
        iterations = s.get(Run, run_of[2]).iterations_done
    assert sched.stopped == [run_of[2]] and iterations < 4
    assert run_of[3] == run_of[1]  # the same configuration again: its run is reused, not trained twice


def test_no_pruner_prunes_nothing(db: Database) -> None:
    tuner, sched = start(db, TUNE.replace("pruner: {type: median, n_startup_trials: 2}", "pruner: none"))
    for value in (0.0, 0.01, 0.5, 0.01):
        tuner.study.enqueue_trial({"entropy_coef": value})
    sched.run()
    assert all(t.state == optuna.trial.TrialState.COMPLETE for t in tuner.study.trials)


def test_a_restarted_tuner_continues_without_repeating_or_losing_a_trial(db: Database) -> None:
    text = TUNE.replace("parallel: 2", "parallel: 1").replace(
        "pruner: {type: median, n_startup_trials: 2}", "pruner: none"
    )
    tuner, sched = start(db, text)
    for value in (0.0, 0.01):
        tuner.study.enqueue_trial({"entropy_coef": value})
    sched.tuner.on_start(sched)
    for _ in range(6):  # trial 0 finished, trial 1 half-way: then the scheduler dies
        sched.step()
    before = {t.number: (t.state, t.value) for t in tuner.study.trials}
    assert [state for state, _ in before.values()] == [
        optuna.trial.TrialState.COMPLETE,
        optuna.trial.TrialState.RUNNING,
    ]
    # and it died just after asking for trial 2, before recording its run
    orphan = tuner.study.ask()
    orphan.suggest_categorical("entropy_coef", [0.0, 0.01, 0.5])
    again = Tuner(db, "study", parse_tune(text, "study.yaml"))  # a new scheduler process
    ScriptedScheduler(db, "study", again).run()
    study = optuna.load_study(study_name="study", storage=db.url)
    assert len(study.trials) == 4  # n_trials counts every trial, across processes
    assert (study.trials[0].state, study.trials[0].value) == before[0]
    assert study.trials[1].state == optuna.trial.TrialState.COMPLETE
    assert study.trials[1].intermediate_values == {it: 150.0 * it for it in range(1, 5)}  # nothing lost
    with db.session() as s:
        mapped = dict(s.execute(select(TuningTrial.trial_number, TuningTrial.run_id)).all())
        keys = s.scalars(select(Run.key)).all()
    assert sorted(mapped) == [0, 1, 2, 3]  # the orphan got its run; every trial has one
    assert len(keys) == len({json.dumps(t.params, sort_keys=True) for t in study.trials})  # no run twice


def test_a_tune_file_changed_under_the_same_name_is_refused(db: Database) -> None:
    from orchestrator.errors import SpecError

    start(db)
    with pytest.raises(SpecError, match="another tune file"):
        record_tune(db, parse_tune(TUNE.replace("n_trials: 4", "n_trials: 5"), "study.yaml"))
    record_tune(db, parse_tune(TUNE, "study.yaml"))  # the same file again is fine


def test_the_tuning_experiment_evaluates_on_the_validation_targets_with_the_validation_budget(
    db: Database, tmp_path: Path
) -> None:
    start(db)
    with db.session() as s:
        exp = s.scalar(select(Experiment).where(Experiment.name == "study"))
        evaluate = json.loads(exp.evaluate_json)
    assert (
        evaluate["targets"] == [VALIDATION]
        and evaluate["episodes"] == 2
        and evaluate["steps_per_seed"] == 100
    )


def test_status_shows_the_study(db: Database) -> None:
    from typer.testing import CliRunner

    from orchestrator.cli import app

    _, sched = start(db, TUNE.replace("pruner: {type: median, n_startup_trials: 2}", "pruner: none"))
    sched.run()
    result = CliRunner().invoke(app, ["status", "study", "--db", db.url], env={"COLUMNS": "250"})
    assert result.exit_code == 0, result.output
    assert (
        "study study: 4/4 trials done (4 complete, 0 pruned, 0 failed), 0 running; best 600" in result.stdout
    )
    data = json.loads(CliRunner().invoke(app, ["status", "study", "--json", "--db", db.url]).stdout)
    assert data["study"]["complete"] == 4 and data["study"]["best_value"] == 600.0
    assert data["study"]["best_params"] == {"entropy_coef": 0.01} and data["study"]["finished"] is True


@pytest.mark.parametrize(
    ("old", "new", "key"),
    [
        ("n_trials: 4", "n_trials: 0", "n_trials"),
        ("[{env: hopper, torso_mass: 5}]", "[{env: hopper, torso_mass: 7}]", "validation[0]"),
    ],
)
def test_a_bad_tune_file_exits_2_and_writes_nothing(workdir: Path, old: str, new: str, key: str) -> None:
    from typer.testing import CliRunner

    from orchestrator.cli import app

    (workdir / "bad.yaml").write_text(TUNE.replace(old, new))
    result = CliRunner().invoke(app, ["tune", "bad.yaml"])
    assert result.exit_code == 2, result.output
    assert f"bad.yaml: {key}: " in result.stderr
    assert not (workdir / "orch.db").exists() and not (workdir / "orch-logs").exists()


def test_the_report_data_of_a_study(db: Database) -> None:
    from orchestrator.tune.report import (
        chosen_html,
        history_figure,
        importance_figure,
        study_data,
        trials_figure,
        validation_vs_target_figure,
    )

    tuner, sched = start(db, TUNE.replace("pruner: {type: median, n_startup_trials: 2}", "pruner: none"))
    for value in (0.0, 0.01, 0.5, 0.01):
        tuner.study.enqueue_trial({"entropy_coef": value})
    sched.run()
    data = study_data(db, "study")
    assert data is not None and [t.number for t in data.trials] == [0, 1, 2, 3]
    assert data.best is not None and data.best.params == {"entropy_coef": 0.01}
    assert data.trials[0].intermediate == {it: 100.0 * it for it in range(1, 5)}
    assert set(data.importances) == {"entropy_coef"}
    # the scripted held-out return of a snapshot is its id: the correlation is over the trials that have one
    assert all(t.heldout is not None for t in data.trials)
    assert data.correlation().n == 4
    assert set(data.chosen_returns) >= {"chosen", "last"}
    assert data.chosen_returns["chosen"]["iteration"] == 4.0
    assert len(trials_figure(data).data) == 4 and len(history_figure(data).data) == 2
    assert importance_figure(data) is not None and validation_vs_target_figure(data) is not None
    assert "trial 1" in chosen_html(data) and "entropy_coef=0.01" in chosen_html(data)
    assert study_data(db, "no-such-study") is None


def test_a_trial_value_ignores_snapshots_without_a_finite_validation_return() -> None:
    from db.selection import SnapshotReturns
    from orchestrator.tune.tuner import trial_value

    spec = parse_tune(TUNE, "study.yaml")

    def snap(it: int, value: float) -> SnapshotReturns:
        return SnapshotReturns(it, 1, it, None, {VALIDATION: value}, {VALIDATION: 2})

    assert trial_value([snap(1, 5.0), snap(2, float("nan")), snap(3, 7.0)], spec) == (7.0, 3)
    assert trial_value([snap(1, float("nan"))], spec) is None
    assert trial_value([], spec) is None


def test_the_report_of_a_study_has_its_tuning_section(db: Database, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from orchestrator.cli import app

    tuner, sched = start(db, TUNE.replace("pruner: {type: median, n_startup_trials: 2}", "pruner: none"))
    for value in (0.0, 0.01, 0.5, 0.01):
        tuner.study.enqueue_trial({"entropy_coef": value})
    sched.run()
    out = tmp_path / "r.html"
    result = CliRunner().invoke(app, ["report", "study", "-o", str(out), "--db", db.url])
    assert result.exit_code == 0, result.output
    page = out.read_text()
    assert "id='tuning'" in page and "Tuning: study study" in page
    assert "Parameter importances" in page and "Validation vs held-out return per trial" in page
    assert "Chosen configuration: trial 1" in page
