"""A study as a user follows it: `orch tune --dry-run`, the result `orch tune --wait` ends with, and the
counts `orch status` and `orch report` give for pruned and cancelled trials."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from test_tune_scheduler import TUNE as TINY
from test_tuning import TUNE, ScriptedScheduler
from typer.testing import CliRunner

from db.queries import experiment_summaries
from db.session import Database
from orchestrator import actions
from orchestrator.cli import app
from orchestrator.experiments import prepare_resume
from orchestrator.scheduler import loop
from orchestrator.scheduler.inprocess import InProcessBackend
from orchestrator.settings import Settings
from orchestrator.tune.spec import parse_tune
from orchestrator.tune.status import study_summary
from orchestrator.tune.tuner import Tuner, record_tune


def orch(*args: str, columns: int = 100) -> object:
    return CliRunner().invoke(app, list(args), env={"COLUMNS": str(columns), "NO_COLOR": "1"})


@pytest.fixture
def in_process(monkeypatch: pytest.MonkeyPatch) -> None:
    """The scheduler `orch tune --wait` runs here trains and evaluates in this process, not on Ray."""
    monkeypatch.setattr(loop, "RayBackend", lambda *args, **kwargs: InProcessBackend(cpus=2))


# --- the dry run ---------------------------------------------------------------------------------


def test_the_dry_run_checks_the_file_shows_the_study_and_writes_nothing(workdir: Path) -> None:
    (workdir / "tiny.yaml").write_text(TINY)
    result = orch("tune", "tiny.yaml", "--dry-run")
    assert result.exit_code == 0, result.output
    out = result.stdout
    assert "tiny (dry run: nothing was written)" in out
    assert "3 in all, 2 at once" in out and "clip: one of 0.1, 0.2, 0.3" in out
    assert "tpe (seed 0, n_startup_trials 10)" in out and "pruner" in out and "none" in out
    assert "at most 2 iterations, 128 env steps, 2 snapshots" in out  # 2 envs x 32 steps, 128 in all
    assert "training env steps    at most 384" in out
    assert "new study; it would be recorded in" in out
    assert not (workdir / "orch.db").exists() and not (workdir / "orch-logs").exists()
    data = json.loads(orch("tune", "tiny.yaml", "--dry-run", "--json").stdout)
    assert data["n_trials"] == 3 and data["exists"] is False and data["study"] is None
    assert data["trial_at_most"] == {"iterations": 2, "train_timesteps": 128, "snapshots": 2}
    # validation: 3 trials x 2 snapshots x 1 target x 1 episode x 10 steps; held out: (3 + 2) x 2 x 10
    assert (data["validation_timesteps_at_most"], data["heldout_timesteps_at_most"]) == (60, 100)
    assert data["sampler"] == {"type": "tpe", "seed": 0, "n_startup_trials": 10}
    assert "clip" not in data["fixed"] and data["fixed"]["num_envs"] == 2
    assert not (workdir / "orch.db").exists()


def test_the_dry_run_refuses_what_tune_refuses(workdir: Path) -> None:
    db = Database(Settings.resolve().db_url)
    record_tune(db, parse_tune(TINY, "tiny.yaml"))
    db.dispose()
    (workdir / "tiny.yaml").write_text(TINY)
    again = orch("tune", "tiny.yaml", "--dry-run")
    assert again.exit_code == 0 and "study tiny: 0/3 trials done" in again.stdout
    (workdir / "other.yaml").write_text(TINY.replace("n_trials: 3", "n_trials: 2"))
    refused = orch("tune", "other.yaml", "--dry-run")
    assert refused.exit_code == 2 and "exists with another tune file" in refused.stderr
    (workdir / "bad.yaml").write_text(TINY.replace("clip: [0.1, 0.2, 0.3]", "clp: [0.1, 0.2]"))
    typo = orch("tune", "bad.yaml", "--dry-run")
    assert typo.exit_code == 2 and "search.clp: unknown key; did you mean clip?" in typo.stderr


# --- the end of --wait ---------------------------------------------------------------------------


def test_tune_wait_ends_with_the_best_trial_its_snapshot_and_held_out_return(
    workdir: Path, in_process: None
) -> None:
    (workdir / "tiny.yaml").write_text(TINY)
    result = orch("tune", "tiny.yaml", "--wait")
    assert result.exit_code == 0, result.output
    out = result.stdout
    db = Database(Settings.resolve().db_url)
    summary = study_summary(db, "tiny")
    assert summary is not None and summary.finished and summary.complete + summary.pruned == 3
    assert f"best trial: {summary.best_trial} (run " in out
    assert f"its parameters: clip={summary.best_params['clip']:.4g}" in out
    assert f"chosen snapshot: iteration {summary.best_iteration} (snapshot " in out
    assert "held-out return " in out and "not done yet" not in out
    # the chosen, last and source-best snapshots' returns on the held-out target
    assert "snapshot  " in out and "chosen" in out and "hopper?torso_mass=7" in out
    assert "━" not in out  # no progress bars in a captured (non-terminal) output: a line per event
    assert "evaluations " in out and "started at iteration 0/2" in out
    logs = list((workdir / "orch-logs").glob("tiny-*.log"))  # --wait writes its log as a detached one does
    assert len(logs) == 1 and "trial" in logs[0].read_text()
    db.dispose()


# --- counts ----------------------------------------------------------------------------------------


def test_a_cancelled_studys_trials_are_cancelled_not_running_until_resumed(db: Database) -> None:
    spec = parse_tune(TUNE.replace("pruner: {type: median, n_startup_trials: 2}", "pruner: none"), "s.yaml")
    record_tune(db, spec)
    tuner = Tuner(db, "study", spec)
    sched = ScriptedScheduler(db, "study", tuner)
    tuner.on_start(sched)
    sched.step()  # two trials half-way
    assert study_summary(db, "study").running == 2  # type: ignore[union-attr]
    assert actions.cancel(db, "study").changed
    summary = study_summary(db, "study")
    assert summary is not None and (summary.running, summary.cancelled) == (0, 2)
    assert "0 running, 2 cancelled (`orch resume study` continues them)" in summary.line()
    status = json.loads(orch("status", "study", "--json", "--db", db.url).stdout)
    assert status["study"]["running"] == 0 and status["study"]["cancelled"] == 2
    prepare_resume(db, "study")
    summary = study_summary(db, "study")
    assert summary is not None and (summary.running, summary.cancelled) == (2, 0)


def test_a_study_with_a_pruned_trial_shows_every_evaluation_done_when_finished(
    workdir: Path, in_process: None
) -> None:
    """The pruned trial's run never trains its later iterations: they are not expected."""
    from test_tune_scheduler import rows

    from workers.jobs import EpisodeResult, SnapshotEvaluation

    text = TINY.replace("total_timesteps: 128", "total_timesteps: 384").replace("parallel: 2", "parallel: 1")
    text = text.replace("pruner: none", "pruner: {type: median, n_startup_trials: 2}")
    settings = Settings.resolve()
    db = Database(settings.db_url)
    record_tune(db, parse_tune(text, "tiny.yaml"))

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

    from orchestrator.scheduler import Scheduler, hooks_for

    hooks = hooks_for(db, "tiny")
    for clip in (0.1, 0.2, 0.3):
        hooks[0].study.enqueue_trial({"clip": clip})
    backend = InProcessBackend(evaluate_fn=scripted)
    assert Scheduler(db, settings, "tiny", backend=backend, hooks=hooks).run() == "finished"
    with db.session() as s:
        (x,) = experiment_summaries(s, "tiny")
    assert x.runs_by_status == {"finished": 2, "pruned": 1}
    assert x.evaluations_done == x.evaluations_expected > 0
    assert x.timesteps_done == x.total_timesteps < 3 * 384
    status = orch("status", "tiny", columns=200).stdout
    assert f"{x.evaluations_done}/{x.evaluations_done}" in status
    page = workdir / "tiny.html"
    assert orch("report", "tiny", "-o", str(page), "--bootstrap-reps", "100").exit_code == 0
    assert "In progress" not in page.read_text()
    db.dispose()
