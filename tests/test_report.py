"""`orch report` on a synthetic database: the read model, the numbers the page shows, the command."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import pytest
from typer.testing import CliRunner

from db.models import (
    Evaluation,
    Experiment,
    ExperimentStatus,
    ExperimentTarget,
    Role,
    Run,
    RunStatus,
    Snapshot,
    TargetEnv,
    TrainMetric,
)
from db.results import experiment_results
from db.session import Database
from orchestrator.cli import app
from orchestrator.grid.labels import configuration_key
from orchestrator.grid.spec import EvaluateSpec
from orchestrator.report import (
    build_report,
    correlations,
    figure_count,
    prepare,
    threshold_areas,
)

HOPPER, HEAVY, LOW_G = "hopper", "hopper?torso_mass=6", "hopper?gravity_scale=1.5"
ITERATIONS = (10, 20, 30, 40)
# source returns by (clip, seed); the targets derive from them (see target_return)
SOURCE_RETURNS = {
    (0.01, 0): (100, 300, 250, 150),
    (0.01, 1): (100, 300, 330, 150),
    (0.2, 0): (50, 100, 150, 200),
    (0.2, 1): (60, 110, 160, 210),
}


def target_return(target: str, source_return: float) -> float:
    """The heavy hopper ranks snapshots as the source does, low gravity the other way round."""
    return {HOPPER: source_return, HEAVY: source_return - 50, LOW_G: 400 - source_return}[target]


def build_experiment(
    database: Database,
    *,
    name: str = "synthetic",
    targets: Sequence[str] = (HOPPER, HEAVY, LOW_G),
    seeds: Sequence[int] = (0, 1),
    threshold: float | None = 200,
    evaluated: bool = True,
    rarl: bool = False,
) -> None:
    """Two PPO configurations (clip 0.01 and 0.2) × `seeds`, four snapshots each, evaluated on `targets`."""
    groups = {"perturbed": (HEAVY, LOW_G)} if HEAVY in targets and LOW_G in targets else {}
    evaluate = EvaluateSpec(episodes=4, targets=tuple(targets), groups=groups, threshold=threshold)
    with database.session() as s:
        exp = Experiment(
            name=name,
            spec_yaml="",
            source=HOPPER,
            evaluate_json=evaluate.to_json(),
            status=ExperimentStatus.FINISHED,
        )
        s.add(exp)
        s.flush()
        envs = []
        for t in targets:
            env = s.query(TargetEnv).filter_by(name=t).one_or_none()
            if env is None:
                env = TargetEnv(name=t, base="hopper", params_json="{}")
                s.add(env)
                s.flush()
            s.add(ExperimentTarget(experiment_id=exp.id, target_env_id=env.id))
            envs.append(env)
        for clip in (0.01, 0.2):
            for seed in seeds:
                config = {"algorithm": "ppo", "clip": clip, "seed": seed, "lr": 3e-4, "source": HOPPER}
                run = Run(
                    experiment_id=exp.id,
                    key=f"{name}-{clip}-{seed}",
                    algorithm="ppo",
                    clip=clip,
                    seed=seed,
                    config_json=json.dumps(config),
                    status=RunStatus.FINISHED,
                    total_iterations=40,
                    total_timesteps=40 * 100,
                )
                s.add(run)
                s.flush()
                for it in range(1, 41):
                    for phase in (Role.PROTAGONIST, Role.ADVERSARY) if rarl else (Role.PROTAGONIST,):
                        s.add(
                            TrainMetric(
                                run_id=run.id,
                                iteration=it,
                                phase=phase,
                                timesteps=it * 100,
                                train_return=float(it * (1 + seed)),
                                value_loss=1.0 / it,
                                approx_kl=0.01 * clip,
                            )
                        )
                for it, source_return in zip(ITERATIONS, SOURCE_RETURNS[(clip, seed)], strict=True):
                    snap = Snapshot(
                        run_id=run.id,
                        role=Role.PROTAGONIST,
                        iteration=it,
                        timesteps=it * 100,
                        train_return=source_return / 10,
                        uri=f"file://nowhere/{run.id}/{it}",
                        sha256="0" * 64,
                        bytes=1,
                    )
                    s.add(snap)
                    s.flush()
                    if not evaluated:
                        continue
                    for t, env in zip(targets, envs, strict=True):
                        s.add(
                            Evaluation(
                                snapshot_id=snap.id,
                                target_env_id=env.id,
                                episodes=4,
                                mean_return=float(target_return(t, source_return)),
                                std_return=10.0,
                                mean_length=100.0,
                            )
                        )


@pytest.fixture
def results_db(db: Database) -> Database:
    build_experiment(db)
    return db


def _results(database: Database, name: str = "synthetic"):  # type: ignore[no-untyped-def]
    with database.session() as s:
        return experiment_results(s, name)


def _key(clip: float) -> str:
    return configuration_key({"algorithm": "ppo", "clip": clip, "lr": 3e-4, "source": HOPPER})


def test_read_model_has_runs_evaluations_and_train_metrics(results_db: Database) -> None:
    r = _results(results_db)
    assert r.targets == (HOPPER, HEAVY, LOW_G)
    assert r.groups == {"perturbed": (HEAVY, LOW_G)}
    assert r.threshold == 200 and r.source == HOPPER
    assert len(r.runs) == 4
    assert len(r.evaluations) == 4 * 4 * 3
    assert len(r.train) == 4 * 40
    e = r.evaluations[0]
    assert (e.iteration, e.episodes, e.std_return) == (10, 4, 10.0)
    assert e.train_return == pytest.approx(e.mean_return / 10) or e.target != HOPPER


def test_curves_group_runs_by_configuration_and_average_the_seeds(results_db: Database) -> None:
    data = prepare(_results(results_db))
    assert [c.label for c in data.configs] == ["ppo clip=0.01", "ppo clip=0.2"]
    assert [c.seeds for c in data.configs] == [(0, 1), (0, 1)]
    assert list(data.groups) == ["perturbed", "all targets"]
    c = data.over_seeds[(_key(0.01), HOPPER)]
    assert c.iterations.tolist() == list(ITERATIONS)
    assert c.mean.tolist() == [100, 300, 290, 150]
    assert c.std.tolist() == [0, 0, 40, 0]
    # pooled over the 8 episodes: each seed's std is 10; at iteration 30 the means are 250 and 330
    e = data.over_episodes[(_key(0.01), HOPPER)]
    assert e.std[2] == pytest.approx((10**2 + 40**2) ** 0.5)


def test_threshold_areas_are_iqms_over_seeds(results_db: Database) -> None:
    data = prepare(_results(results_db), reps=1000)
    areas = threshold_areas(data)
    # seed 0, clip 0.01 on the source, threshold 200: 250 + 750 + 125 over a span of 30 iterations;
    # seed 1: 250 + 1150 + 10·130²/(2·180). Two values: the IQM is their mean.
    seed0 = (250 + 750 + 125) / 30
    seed1 = (250 + 1150 + 10 * 130**2 / 360) / 30
    hopper = areas[(_key(0.01), HOPPER)]
    assert hopper.point == pytest.approx((seed0 + seed1) / 2)
    assert hopper.low == pytest.approx(seed0) and hopper.high == pytest.approx(seed1)
    # clip 0.2 on the heavy hopper never reaches 200
    assert areas[(_key(0.2), HEAVY)].point == 0
    assert (_key(0.01), "perturbed") in areas and (_key(0.01), "all targets") in areas


def test_rank_correlation_per_target_and_per_configuration(results_db: Database) -> None:
    data = prepare(_results(results_db))
    targets, rho, xlabel = correlations(data)
    assert targets == [HEAVY, LOW_G]  # not the source itself
    assert rho[("", HEAVY)].rho == pytest.approx(1.0) and rho[("", HEAVY)].n == 16
    assert rho[("", LOW_G)].rho == pytest.approx(-1.0)
    assert rho[(_key(0.2), LOW_G)].rho == pytest.approx(-1.0) and rho[(_key(0.2), LOW_G)].n == 8
    assert "source env (hopper)" in xlabel


def test_source_not_among_the_targets_uses_the_training_return(db: Database) -> None:
    build_experiment(db, targets=(HEAVY, LOW_G))
    data = prepare(_results(db))
    targets, rho, xlabel = correlations(data)
    assert targets == [HEAVY, LOW_G]
    assert "training return" in xlabel
    assert rho[("", HEAVY)].rho == pytest.approx(1.0)  # train_return is the source return / 10
    assert "training return" in build_report(_results(db), reps=200)


def test_report_page_is_self_contained_and_shows_the_numbers(results_db: Database) -> None:
    page = build_report(_results(results_db), reps=500)
    # 3 targets, the group heatmap, threshold bars, source-vs-target scatter, training curves
    assert figure_count(page) == 7
    assert page.count('class="plotly-graph-div"') == 7
    assert "<script src=" not in page
    assert "plotly.js v" in page  # the library itself is inlined
    assert "data-js-errors" in page  # the error recorder
    # best-iteration table: clip 0.01 on the source peaks at iteration 20 with 300, ends at 150
    assert "300 ± 10" in page and "150 ± 10" in page
    assert "hopper (source)" in page


def test_one_seed_no_threshold_and_rarl_phases(db: Database) -> None:
    build_experiment(db, seeds=(0,), threshold=None, rarl=True)
    page = build_report(_results(db), reps=200)
    assert "No threshold" in page
    assert "adversary training return" in page
    assert figure_count(page) == 3 + 1 + 1 + 1  # no threshold bars
    assert "showBands('seeds')" not in page  # no band switch with one seed
    with_threshold = build_report(_results(db), threshold=150, reps=200)
    assert figure_count(with_threshold) == 7 and "threshold 150" in with_threshold


def test_cli_writes_the_report(results_db: Database, tmp_path: Path) -> None:
    out = tmp_path / "r.html"
    result = CliRunner().invoke(app, ["report", "synthetic", "-o", str(out), "--db", results_db.url])
    assert result.exit_code == 0, result.output
    assert out.read_text().startswith("<!DOCTYPE html>")
    assert str(out) in result.output


def test_cli_unknown_experiment_is_one_line_and_exit_2(results_db: Database) -> None:
    result = CliRunner().invoke(app, ["report", "nope", "--db", results_db.url])
    assert result.exit_code == 2
    assert result.stderr.splitlines()[0] == f"error: no experiment named 'nope' in {results_db.url}"


def test_cli_experiment_without_evaluations_says_so(db: Database, tmp_path: Path) -> None:
    build_experiment(db, name="fresh", evaluated=False)
    out = tmp_path / "r.html"
    result = CliRunner().invoke(app, ["report", "fresh", "-o", str(out), "--db", db.url])
    assert result.exit_code == 1
    assert "has no evaluations yet" in result.stderr and "orch status fresh" in result.stderr
    assert not out.exists()


def test_cli_unwritable_output(results_db: Database, tmp_path: Path) -> None:
    out = tmp_path / "missing-dir" / "r.html"
    result = CliRunner().invoke(app, ["report", "synthetic", "-o", str(out), "--db", results_db.url])
    assert result.exit_code == 2
    assert "cannot write" in result.stderr


def test_an_experiment_in_progress_reports_what_is_there(db: Database) -> None:
    build_experiment(db)
    with db.session() as s:  # the last two snapshots of one run are not evaluated on two targets yet
        s.execute(
            Evaluation.__table__.delete().where(
                Evaluation.snapshot_id.in_([3, 4]), Evaluation.target_env_id.in_([2, 3])
            )
        )
    r = _results(db)
    assert r.evaluations_done == r.evaluations_expected - 4
    data = prepare(r, reps=200)
    heavy = data.over_seeds[(_key(0.01), HEAVY)]
    assert heavy.n.tolist() == [2, 2, 1, 1]
    page = build_report(r, reps=200)
    assert "In progress: 44 of 48 evaluations done" in page
    assert figure_count(page) == 7


def test_a_single_target_experiment(db: Database) -> None:
    build_experiment(db, targets=(HOPPER,), seeds=(0,))
    page = build_report(_results(db), reps=200)
    # the target, the heatmap, threshold bars, training; nothing to correlate with the source
    assert figure_count(page) == 4
    assert "Does source return predict" not in page
