"""`import orch` as a notebook calls it: submit a grid given as a dict, wait, look at the results as
DataFrames, tune, select; the same documents the CLI prints, and the CLI's errors as exceptions."""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path
from typing import Any

import pandas as pd
import pytest
from test_select import HEAVY, VALIDATION, build_buffer
from test_tune_scheduler import TUNE as TINY_TUNE
from typer.testing import CliRunner

import orch
from db.session import Database
from orchestrator.cli import app
from orchestrator.scheduler.inprocess import InProcessBackend
from orchestrator.tune.spec import parse_tune

ROOT = Path(__file__).resolve().parent.parent

GRID: dict[str, Any] = {
    "name": "nb",
    "source": "hopper",
    "train": {
        "algorithm": "ppo",
        "clip": (0.1, 0.2),  # a tuple from Python is a list in YAML: an axis
        "num_envs": 2,
        "horizon": 32,
        "batch_size": 32,
        "epochs": 1,
        "total_timesteps": 128,
        "snapshot_every": 1,
    },
    "evaluate": {
        "episodes": 1,
        "steps_per_seed": 10,
        "targets": ["hopper", {"env": "hopper", "torso_mass": 6}],
    },
}
VOLATILE = {"heartbeat_age_s"}


def cli_json(*args: str) -> Any:
    result = CliRunner().invoke(app, [*args, "--json"])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def without_volatile(doc: Any) -> Any:
    if isinstance(doc, dict):
        return {k: without_volatile(v) for k, v in doc.items() if k not in VOLATILE}
    if isinstance(doc, list):
        return [without_volatile(v) for v in doc]
    return doc


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`orch.submit(GRID, wait=True)` once, its jobs in this process: the project directory."""
    project = tmp_path_factory.mktemp("notebook")
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(project)
        for var in ("ORCH_DB_URL", "ORCH_STORE_URL", "ORCH_LOG_DIR", "RAY_ADDRESS"):
            mp.delenv(var, raising=False)
        submission = orch.submit(GRID, wait=True, quiet=True, backend=InProcessBackend())
    assert submission.created and submission.new_runs == 2 and submission.started == "here"
    assert submission.status == "finished"
    assert submission.log_path is not None and Path(submission.log_path).parent == project / "orch-logs"
    return project


@pytest.fixture
def project(trained: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A copy of the trained project, the working directory, with no ORCH_* variables."""
    copy = tmp_path / "project"
    shutil.copytree(trained, copy)
    monkeypatch.chdir(copy)
    for var in ("ORCH_DB_URL", "ORCH_STORE_URL", "ORCH_LOG_DIR", "RAY_ADDRESS"):
        monkeypatch.delenv(var, raising=False)
    return copy


# --- submit, status, wait, cancel ----------------------------------------------------------------


def test_results_come_back_as_dataframes(project: Path) -> None:
    df = orch.buffer_results("nb")
    assert isinstance(df, pd.DataFrame)
    assert len(df) == 2 * 2 * 2  # runs x snapshots x targets
    assert {"run_id", "clip", "iteration", "target", "mean_return", "snapshot_id"} <= set(df.columns)
    assert sorted(df["clip"].unique()) == [0.1, 0.2]
    assert set(df.target) == {"hopper", "hopper?torso_mass=6"}
    assert df.groupby("target").mean_return.max().notna().all()
    metrics = orch.metrics("nb")
    assert len(metrics) == 4 and {"experiment", "algorithm", "seed", "train_return", "approx_kl"} <= set(
        metrics.columns
    )
    runs = orch.runs("nb")
    assert list(runs.status) == ["finished", "finished"] and sorted(runs["clip"]) == [0.1, 0.2]
    assert runs.num_envs.tolist() == [2, 2]  # every config key is a column
    n = orch.sql("SELECT count(*) AS n FROM episodes")
    assert list(n.columns) == ["n"] and n.n[0] > 0
    assert orch.validation_results("nb").empty


def test_status_is_the_document_orch_status_json_prints(project: Path) -> None:
    doc = orch.status("nb")
    assert doc["status"] == "finished" and doc["evaluations_done"] == doc["evaluations_expected"] == 8
    assert without_volatile(doc) == without_volatile(cli_json("status", "nb"))
    assert without_volatile(orch.status()) == without_volatile(cli_json("status"))
    assert orch.wait("nb", timeout=5) == "finished"


def test_submitting_the_same_dict_again_adds_nothing_and_plans_write_nothing(project: Path) -> None:
    again = orch.submit(GRID)
    assert not again.created and again.new_runs == 0 and again.started is None
    wider = {**GRID, "train": {**GRID["train"], "clip": [0.1, 0.2, 0.3]}}
    plan = orch.plan_submit(wider)
    assert plan["runs"] == 3 and plan["exists"] is True and len(plan["new_run_keys"]) == 1
    cli = CliRunner().invoke(app, ["submit", "--dry-run", "--json", str(_as_file(project, wider))])
    assert {
        k: v for k, v in json.loads(cli.stdout).items() if "steps_per_s" not in k and "hours" not in k
    } == {k: v for k, v in plan.items() if "steps_per_s" not in k and "hours" not in k}
    assert len(orch.runs("nb")) == 2  # the plan wrote nothing


def _as_file(project: Path, grid: dict[str, Any]) -> Path:
    import yaml

    path = project / "wider.yaml"
    path.write_text(yaml.safe_dump(grid, sort_keys=False))
    return path


def test_cancel_and_wait_on_an_experiment_nobody_runs(project: Path) -> None:
    pending = {**GRID, "name": "later"}
    from orchestrator.experiments import record_grid
    from orchestrator.settings import Settings

    db = Database(Settings.resolve().db_url)
    record_grid(db, orch_spec(pending))
    db.dispose()
    with pytest.raises(TimeoutError, match=r"has not ended after 0\.2 s"):
        orch.wait("later", timeout=0.2, interval=0.05)
    cancelled = orch.cancel("later")
    assert cancelled.changed and cancelled.runs_stopped == 2 and cancelled.scheduler_pid is None
    assert orch.wait("later", timeout=1) == "cancelled"
    assert not orch.cancel("nb").changed  # finished: left as it is


def orch_spec(grid: dict[str, Any]):  # type: ignore[no-untyped-def]
    from orchestrator.actions import grid_spec

    return grid_spec(grid)


def test_bad_input_raises_the_clis_message_and_hint(project: Path, tmp_path: Path) -> None:
    with pytest.raises(orch.SpecError, match=r"<grid>: train\.cilp: unknown key; did you mean clip\?"):
        orch.submit({**GRID, "train": {**GRID["train"], "cilp": 0.1}})
    with pytest.raises(orch.BadInputError) as unknown:
        orch.buffer_results("nope")
    assert "no experiment named 'nope'" in str(unknown.value) and "nb" in (unknown.value.hint or "")
    with pytest.raises(orch.BadInputError, match="read-only"):
        orch.sql("DELETE FROM runs")
    with pytest.raises(orch.BadInputError, match="is not a study"):
        orch.study("nb")
    with pytest.raises(orch.BadInputError, match="a grid is a file's path or a mapping"):
        orch.submit(42)  # type: ignore[arg-type]
    with pytest.raises(orch.BadInputError, match="no database at"):
        orch.status(db=f"sqlite:///{tmp_path / 'none.db'}")
    assert len(orch.runs("nb")) == 2  # nothing was written


# --- tune and select -----------------------------------------------------------------------------


def test_tune_from_a_dict_waits_and_returns_the_choice(workdir: Path) -> None:
    import yaml

    tune = yaml.safe_load(TINY_TUNE)
    plan = orch.plan_tune(tune)
    assert plan["n_trials"] == 3 and not (workdir / "orch.db").exists()
    result = orch.tune(tune, wait=True, quiet=True, backend=InProcessBackend())
    s = result.summary
    assert s.finished and s.complete == 3 and s.best_params.keys() == {"clip"}
    chosen = result.chosen
    assert chosen is not None and chosen.iteration == s.best_iteration
    assert result.targets == ("hopper?torso_mass=7",) and chosen.mean_over(result.targets) is not None
    assert result.to_dict()["heldout_return"] == chosen.mean_over(result.targets)
    trials = orch.study("tiny").trials_dataframe()  # pandas is there, so Optuna's DataFrame works
    assert len(trials) == 3 and "params_clip" in trials.columns
    assert orch.tune(tune).summary.finished  # the same file again: where the study stands
    assert len(orch.validation_results("tiny", purpose="heldout")) >= 1
    assert parse_tune(yaml.safe_dump(tune), "x").name == "tiny"


def test_select_returns_the_picks_as_the_cli_prints_them(db: Database) -> None:
    build_buffer(db)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a finished buffer: no warning
        chosen = orch.select("buf", validation=VALIDATION, targets=[HEAVY], episodes=2, db=db.url)
    frame = chosen.configurations
    row = frame[frame.configuration == "ppo clip=0.01"].iloc[0]
    assert (row.validation_iteration, row.validation_return, row.validation_regret) == (30, 950.0, 300.0)
    assert row.oracle_iteration == 20 and len(chosen.runs) == 3
    cli = CliRunner().invoke(
        app,
        [
            "select",
            "buf",
            "--validation",
            VALIDATION,
            "--targets",
            HEAVY,
            "--episodes",
            "2",
            "--json",
            "--db",
            db.url,
        ],
    )
    assert json.loads(cli.stdout) == json.loads(json.dumps(chosen.to_dict(), default=str))
    with pytest.raises(orch.BadInputError, match="also a held-out target"):
        orch.select("buf", validation=HEAVY, targets=HEAVY, db=db.url)


def test_the_package_is_documented_and_light() -> None:
    import subprocess
    import sys

    for name in orch.__all__:
        assert getattr(orch, name).__doc__, name
    loaded = subprocess.run(
        [
            sys.executable,
            "-c",
            "import sys, orch; print(sorted(m for m in ('torch', 'ray', 'pandas', 'optuna') "
            "if m in sys.modules))",
        ],
        capture_output=True,
        text=True,
        check=True,
        cwd=ROOT,
    )
    assert loaded.stdout.strip() == "[]"  # importing orch loads none of them: each call loads what it needs


def test_a_grid_dict_may_hold_what_python_code_builds(workdir: Path) -> None:
    import numpy as np

    names = ["hopper", "hopper?torso_mass=6"]  # one list used twice: YAML would make it an alias
    grid = {
        **GRID,
        "train": {**GRID["train"], "seed": np.arange(2), "clip": np.float64(0.1)},
        "evaluate": {**GRID["evaluate"], "targets": names, "groups": {"both": names}},
    }
    plan = orch.plan_submit(grid)
    assert plan["runs"] == 2 and plan["targets"] == names
    looped: dict[str, Any] = {"name": "loop"}
    looped["train"] = looped
    with pytest.raises(orch.SpecError, match="nested more than 64 levels"):
        orch.plan_submit(looped)
    assert not (workdir / "orch.db").exists()
