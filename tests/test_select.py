"""`orch select` on a hand-built buffer with known returns: the known picks, regrets and correlations."""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.stats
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
)
from db.selection import selection_buffer
from db.session import Database
from orchestrator.cli import app
from orchestrator.grid.spec import EvaluateSpec
from orchestrator.select.jobs import Budgets, buffers
from orchestrator.select.numbers import build_selection

SOURCE, HEAVY, HEAVIER, VALIDATION = (
    "hopper",
    "hopper?torso_mass=6",
    "hopper?torso_mass=7",
    "hopper?torso_mass=5",
)
ITERATIONS = (10, 20, 30, 40, 50)
# (clip, seed) -> returns on the source, the heavy target and the validation target per snapshot.
# clip 0.01: the target curve peaks early (20), validation one snapshot later (30), the source at the end.
# clip 0.2: everything climbs together. Seed 1 is seed 0 plus 100 everywhere.
BASE = {
    0.01: ((100, 400, 900, 1500, 2000), (300, 1200, 900, 500, 200), (200, 800, 1000, 600, 300)),
    0.2: ((200, 300, 400, 500, 600), (100, 200, 300, 400, 500), (150, 250, 350, 450, 550)),
}
SEEDS = {0.01: (0, 1), 0.2: (0,)}
BUDGETS = Budgets.of(EvaluateSpec(episodes=8).protocol, episodes=2)


def returns(clip: float, seed: int) -> dict[str, tuple[float, ...]]:
    source, heavy, validation = (tuple(float(x + 100 * seed) for x in xs) for xs in BASE[clip])
    return {SOURCE: source, HEAVY: heavy, HEAVIER: tuple(x - 50 for x in heavy), VALIDATION: validation}


def build_buffer(database: Database, *, validation_evaluated: bool = True) -> None:
    evaluate = EvaluateSpec(episodes=8, targets=(SOURCE, HEAVY, HEAVIER))
    with database.session() as s:
        exp = Experiment(
            name="buf",
            spec_yaml="",
            source=SOURCE,
            evaluate_json=evaluate.to_json(),
            status=ExperimentStatus.FINISHED,
        )
        s.add(exp)
        s.flush()
        env = {}
        for t in (SOURCE, HEAVY, HEAVIER, VALIDATION):
            env[t] = TargetEnv(name=t, base="hopper", params_json="{}")
            s.add(env[t])
            s.flush()
            if t != VALIDATION:
                s.add(ExperimentTarget(experiment_id=exp.id, target_env_id=env[t].id))
        for clip, seeds in SEEDS.items():
            for seed in seeds:
                config = {"algorithm": "ppo", "clip": clip, "seed": seed, "source": SOURCE}
                run = Run(
                    experiment_id=exp.id,
                    key=f"{clip}-{seed}",
                    algorithm="ppo",
                    clip=clip,
                    seed=seed,
                    config_json=json.dumps(config),
                    status=RunStatus.FINISHED,
                    total_iterations=50,
                    total_timesteps=5000,
                )
                s.add(run)
                s.flush()
                r = returns(clip, seed)
                for k, it in enumerate(ITERATIONS):
                    snap = Snapshot(
                        run_id=run.id,
                        role=Role.PROTAGONIST,
                        iteration=it,
                        timesteps=it * 100,
                        train_return=-float(it),
                        uri=f"file://nowhere/{run.id}/{it}",
                        sha256="0" * 64,
                        bytes=1,
                    )
                    s.add(snap)
                    s.flush()
                    for t in (SOURCE, HEAVY, HEAVIER, VALIDATION):
                        if t == VALIDATION and not validation_evaluated:
                            continue
                        s.add(
                            Evaluation(
                                snapshot_id=snap.id,
                                target_env_id=env[t].id,
                                purpose="validation" if t == VALIDATION else "protocol",
                                budget="e2-s2048-det" if t == VALIDATION else "",
                                episodes=2 if t == VALIDATION else 8,
                                mean_return=r[t][k],
                                std_return=1.0,
                                mean_length=100.0,
                            )
                        )


@pytest.fixture
def buffer_db(db: Database) -> Database:
    build_buffer(db)
    return db


def selection(database: Database, targets=(HEAVY,), by: str = "best"):  # type: ignore[no-untyped-def]
    full, val = buffers(database, "buf", (VALIDATION,), targets, BUDGETS)
    return build_selection(full, val, (VALIDATION,), targets, by=by, threshold=300.0)


def picks(row) -> dict[str, tuple[int, float, float]]:  # type: ignore[no-untyped-def]
    return {rule: (p.iteration, p.target_return, p.regret) for rule, p in row.picks.picks.items()}


def test_per_configuration_picks_and_regrets_are_the_known_ones(buffer_db: Database) -> None:
    report = selection(buffer_db)
    rows = {r.label: r for r in report.configurations}
    assert set(rows) == {"ppo clip=0.01", "ppo clip=0.2"}
    # clip 0.01 averaged over its two seeds is seed 0 plus 50
    assert picks(rows["ppo clip=0.01"]) == {
        "validation": (30, 950.0, 300.0),
        "last": (50, 250.0, 1000.0),
        "source": (50, 250.0, 1000.0),
        "oracle": (20, 1250.0, 0.0),
    }
    assert picks(rows["ppo clip=0.2"]) == {
        rule: (50, 500.0, 0.0) for rule in ("validation", "last", "source", "oracle")
    }
    assert rows["ppo clip=0.01"].run_ids == (1, 2)
    assert report.source_from == "evaluation"
    assert report.chosen_configuration == "ppo clip=0.01"  # its best validation return, 1050, beats 550


def test_per_run_picks(buffer_db: Database) -> None:
    rows = {r.label: r for r in selection(buffer_db).runs}
    assert picks(rows["ppo clip=0.01 seed=1"])["validation"] == (30, 1000.0, 300.0)
    assert picks(rows["ppo clip=0.01 seed=1"])["oracle"] == (20, 1300.0, 0.0)
    assert picks(rows["ppo clip=0.2 seed=0"])["last"] == (50, 500.0, 0.0)


def test_rank_correlation_over_all_snapshots(buffer_db: Database) -> None:
    report = selection(buffer_db)
    val = np.concatenate([returns(c, s)[VALIDATION] for c, seeds in SEEDS.items() for s in seeds])
    tgt = np.concatenate([returns(c, s)[HEAVY] for c, seeds in SEEDS.items() for s in seeds])
    assert report.correlation[HEAVY].n == 15
    assert report.correlation[HEAVY].rho == pytest.approx(scipy.stats.spearmanr(val, tgt).statistic)


def test_several_targets_get_a_mean_row(buffer_db: Database) -> None:
    report = selection(buffer_db, targets=(HEAVY, HEAVIER))
    rows = {(r.label, r.target): r for r in report.configurations}
    assert set(rows) == {(c, t) for c in ("ppo clip=0.01", "ppo clip=0.2") for t in (HEAVY, HEAVIER, "mean")}
    assert picks(rows[("ppo clip=0.01", "mean")])["validation"] == (30, 925.0, 300.0)


def test_threshold_area_chooses_the_configuration_with_more_good_snapshots(buffer_db: Database) -> None:
    report = selection(buffer_db, by="threshold_area")
    # areas above 300 per iteration: clip 0.01 (seed-mean validation 250 850 1050 650 350) far above 0.2's
    assert report.chosen_configuration == "ppo clip=0.01"
    scores = {r.label: r.validation_score for r in report.configurations}
    assert scores["ppo clip=0.01"] > scores["ppo clip=0.2"] > 0


def test_without_a_source_evaluation_the_training_return_ranks_the_source(db: Database) -> None:
    build_buffer(db)
    with db.session() as s:
        full = selection_buffer(s, "buf", (HEAVY,))  # the source env left out
        val = selection_buffer(s, "buf", (VALIDATION,), purposes=("validation",))
    report = build_selection(full, val, (VALIDATION,), (HEAVY,))
    assert report.source_from == "train_return"
    # train_return is -iteration: the earliest snapshot is "best on the source"
    assert picks(report.configurations[0])["source"][0] == 10


def run_cli(args: list[str], database: Database) -> object:
    return CliRunner().invoke(app, [*args, "--db", database.url], env={"COLUMNS": "250"})


def test_the_command_prints_the_table_and_json(buffer_db: Database) -> None:
    result = run_cli(
        ["select", "buf", "--validation", VALIDATION, "--targets", HEAVY, "--episodes", "2", "--json"],
        buffer_db,
    )
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    row = next(r for r in data["configurations"] if r["label"] == "ppo clip=0.01")
    assert row["picks"]["validation"] == {
        "iteration": 30,
        "target_return": 950.0,
        "regret": 300.0,
        "oracle": False,
    }
    assert row["picks"]["oracle"]["oracle"] is True
    table = run_cli(
        ["select", "buf", "--validation", VALIDATION, "--targets", HEAVY, "--episodes", "2"], buffer_db
    )
    assert table.exit_code == 0, table.output
    assert "oracle" in table.stdout and "ppo clip=0.01" in table.stdout and "30: 950 (300)" in table.stdout


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["select", "nope", "--validation", VALIDATION, "--targets", HEAVY], "known experiments: buf"),
        (["select", "buf", "--validation", "walker", "--targets", HEAVY], "hopper, humanoid"),
        (["select", "buf", "--validation", VALIDATION, "--targets", "hopper?mass=3"], "--targets"),
        (["select", "buf", "--validation", HEAVY, "--targets", HEAVY], "also a held-out target"),
        (["select", "buf", "--validation", VALIDATION, "--targets", HEAVY, "--by", "luck"], "--by"),
    ],
)
def test_bad_input_exits_2_with_the_known_names(buffer_db: Database, args: list[str], needle: str) -> None:
    result = run_cli(args, buffer_db)
    assert result.exit_code == 2, result.output
    assert needle in result.stderr
