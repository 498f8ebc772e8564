"""A tiny study through the real scheduler loop (in-process backend, real training and evaluation)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import optuna
from sqlalchemy import text

from db.session import Database
from orchestrator.scheduler import Scheduler, hooks_for
from orchestrator.scheduler.inprocess import InProcessBackend
from orchestrator.settings import Settings
from orchestrator.tune.spec import parse_tune
from orchestrator.tune.tuner import Tuner, record_tune

TUNE = """
name: tiny
source: hopper
train: {algorithm: ppo, seed: 0, num_envs: 2, horizon: 32, batch_size: 32, epochs: 1, total_timesteps: 128,
        snapshot_every: 1}
search:
  clip: [0.1, 0.2, 0.3]
validation: [{env: hopper, torso_mass: 5}]
targets: [{env: hopper, torso_mass: 7}]
objective: {metric: best_snapshot, episodes: 1, steps_per_seed: 10}
evaluate: {episodes: 2, steps_per_seed: 10}
n_trials: 3
parallel: 2
sampler: {type: tpe, seed: 0}
pruner: none
"""


class Quiet:
    def __getattr__(self, name: str) -> Any:
        return lambda *args, **kwargs: None


def rows(db: Database, sql: str) -> list[Any]:
    with db.session() as s:
        return list(s.execute(text(sql)).all())


def test_a_tiny_study_completes_its_trials_through_the_scheduler(workdir: Path) -> None:
    settings = Settings.resolve()
    db = Database(settings.db_url)
    record_tune(db, parse_tune(TUNE, "tiny.yaml"))
    hooks = hooks_for(db, "tiny")
    assert [type(h) for h in hooks] == [Tuner]
    for clip in (0.1, 0.2, 0.3):  # three different configurations, so three runs
        hooks[0].study.enqueue_trial({"clip": clip})
    status = Scheduler(db, settings, "tiny", display=Quiet(), backend=InProcessBackend(), hooks=hooks).run()
    assert status == "finished"

    study = optuna.load_study(study_name="tiny", storage=settings.db_url)
    assert [t.state for t in study.trials] == [optuna.trial.TrialState.COMPLETE] * 3
    assert all(sorted(t.intermediate_values) == [1, 2] for t in study.trials)  # a snapshot per iteration
    assert rows(db, "SELECT count(*), count(DISTINCT key) FROM runs WHERE status = 'finished'") == [(3, 3)]
    # every snapshot evaluated on the validation target (the tuning experiment's protocol) only
    assert rows(db, "SELECT target, count(*) FROM buffer_results GROUP BY target") == [
        ("hopper?torso_mass=5", 6)
    ]
    best = study.best_trial
    chosen = rows(db, "SELECT chosen_run_id, chosen_iteration, finished_at IS NOT NULL FROM tuning_studies")
    run_of = dict(rows(db, "SELECT trial_number, run_id FROM tuning_trials"))
    assert chosen == [(run_of[best.number], best.user_attrs["best_iteration"], 1)]
    # the held-out target saw the chosen snapshots (and the best trial's last and source-best) only
    heldout = rows(
        db,
        "SELECT run_id, iteration, episodes FROM validation_results WHERE purpose = 'heldout' "
        "AND target = 'hopper?torso_mass=7'",
    )
    assert (run_of[best.number], best.user_attrs["best_iteration"], 2) in heldout
    assert len(heldout) <= 3 + 2
    db.dispose()


def test_a_trial_made_poor_on_validation_is_pruned_and_its_run_stopped(workdir: Path) -> None:
    from workers.jobs import EpisodeResult, SnapshotEvaluation

    settings = Settings.resolve()
    db = Database(settings.db_url)
    text_ = TUNE.replace("total_timesteps: 128", "total_timesteps: 384").replace("parallel: 2", "parallel: 1")
    text_ = text_.replace("pruner: none", "pruner: {type: median, n_startup_trials: 2}")
    record_tune(db, parse_tune(text_, "tiny.yaml"))

    def scripted(store_url, snapshots, target, episodes, steps_per_seed, deterministic):  # type: ignore[no-untyped-def]
        """Validation return 100 x iteration, except clip 0.3's, which is made poor."""
        out = []
        for snap in snapshots:
            ((clip, iteration),) = rows(
                db,
                "SELECT json_extract(r.config_json, '$.clip'), s.iteration FROM snapshots s "
                f"JOIN runs r ON r.id = s.run_id WHERE s.id = {snap.snapshot_id}",
            )
            value = 1.0 if clip == 0.3 else 100.0 * iteration
            episode = EpisodeResult(seed=0, episode=0, return_=value, length=10, complete=True)
            out.append(SnapshotEvaluation(snap.snapshot_id, target, (episode,), value, 0.0, 10.0))
        return out

    hooks = hooks_for(db, "tiny")
    for clip in (0.1, 0.2, 0.3):
        hooks[0].study.enqueue_trial({"clip": clip})
    backend = InProcessBackend(evaluate_fn=scripted)
    assert Scheduler(db, settings, "tiny", display=Quiet(), backend=backend, hooks=hooks).run() == "finished"
    study = optuna.load_study(study_name="tiny", storage=settings.db_url)
    state = optuna.trial.TrialState
    assert [t.state for t in study.trials] == [state.COMPLETE, state.COMPLETE, state.PRUNED]
    assert study.trials[0].intermediate_values == {it: 100.0 * it for it in range(1, 7)}  # 6 iterations
    run_of = dict(rows(db, "SELECT trial_number, run_id FROM tuning_trials"))
    ((status, done, total),) = rows(
        db, f"SELECT status, iterations_done, total_iterations FROM runs WHERE id = {run_of[2]}"
    )
    assert status == "pruned" and done < total  # its job was stopped early
    db.dispose()
