"""What a user meets: where results are, tables that fit, help, honest messages, the live view, compare,
tags and notes, delete. CLI output is checked at 80 and 120 columns on a terminal and piped."""

from __future__ import annotations

import importlib.util
import json
import re
import threading
import time
from pathlib import Path

import pytest
from sqlalchemy import func, select, text, update
from typer.testing import CliRunner

from db.models import (
    Episode,
    Experiment,
    ExperimentStatus,
    Role,
    Run,
    RunStatus,
    SchedulerProcess,
    Snapshot,
    TrainMetric,
    utcnow,
)
from db.session import Database
from db.store import SnapshotStore
from orchestrator.cli import app
from orchestrator.experiments import record_grid
from orchestrator.grid.spec import parse_grid
from orchestrator.settings import Settings

ROOT = Path(__file__).resolve().parent.parent
ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")
BOX = set("│─┃━┏┓┗┛┌┐└┘├┤┬┴┼╭╮╯╰")


def _queries_doc():  # type: ignore[no-untyped-def]
    spec = importlib.util.spec_from_file_location("queries_doc", ROOT / "docs" / "queries_doc.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def finished_db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The quickstart experiment, finished and evaluated (built once; tests copy it)."""
    path = tmp_path_factory.mktemp("finished") / "orch.db"
    _queries_doc().build(f"sqlite:///{path}")
    return path


@pytest.fixture
def project(tmp_path: Path, finished_db: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A project directory holding a copy of the finished database; no ORCH_* variables."""
    for var in ("ORCH_DB_URL", "ORCH_STORE_URL", "ORCH_LOG_DIR"):
        monkeypatch.delenv(var, raising=False)
    (tmp_path / "orch.db").write_bytes(finished_db.read_bytes())
    monkeypatch.chdir(tmp_path)
    return tmp_path


def orch(*args: str, columns: int | None = None, tty: bool = False, **kwargs):  # type: ignore[no-untyped-def]
    env = {"COLUMNS": str(columns or 80), "NO_COLOR": "1"}
    if tty:
        env["TTY_COMPATIBLE"] = "1"
    result = CliRunner().invoke(app, list(args), env=env, **kwargs)
    result.plain = ANSI.sub("", result.stdout)  # type: ignore[attr-defined]
    return result


def db_url(project: Path) -> str:
    return f"sqlite:///{project / 'orch.db'}"


# --- where results are -------------------------------------------------------------------------------

READING = [
    ["status"],
    ["status", "quickstart"],
    ["status", "quickstart", "--watch"],
    ["report", "quickstart"],
    ["render", "quickstart", "--run", "1", "-o", "clip.gif"],
    ["sql", "SELECT 1"],
    ["cancel", "quickstart"],
    ["resume", "quickstart"],
    ["compare", "quickstart", "other"],
    ["tag", "quickstart", "x"],
    ["note", "quickstart", "x"],
    ["delete", "quickstart", "--yes"],
]


@pytest.mark.parametrize("args", READING, ids=lambda a: " ".join(a[:2]))
def test_commands_that_need_results_never_create_a_database(
    args: list[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("ORCH_DB_URL", raising=False)
    monkeypatch.chdir(tmp_path)
    result = orch(*args)
    assert result.exit_code == 2, result.output
    assert f"no database at sqlite:///{tmp_path / 'orch.db'}" in result.stderr
    assert "hint:" in result.stderr
    assert list(tmp_path.iterdir()) == []
    mistyped = orch(*args, "--db", f"sqlite:///{tmp_path / 'typo.db'}")
    assert mistyped.exit_code == 2 and f"no database at sqlite:///{tmp_path / 'typo.db'}" in mistyped.stderr
    assert list(tmp_path.iterdir()) == []


def test_the_project_database_is_found_from_a_subdirectory(project: Path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    deeper = project / "analysis" / "plots"
    deeper.mkdir(parents=True)
    monkeypatch.chdir(deeper)
    result = orch("status", "--json")
    assert result.exit_code == 0, result.output
    assert [x["name"] for x in json.loads(result.stdout)] == ["quickstart"]
    settings = Settings.resolve()
    assert settings.db_url == db_url(project) and settings.db_origin == "project"
    assert settings.store_url == f"file://{project / 'orch-store'}"
    assert settings.log_dir == project / "orch-logs"
    monkeypatch.setenv("ORCH_DB_URL", "sqlite:////elsewhere/x.db")
    assert Settings.resolve().db_url == "sqlite:////elsewhere/x.db"
    assert Settings.resolve(db_url="sqlite:////flag.db").db_url == "sqlite:////flag.db"


@pytest.mark.parametrize("command", ["status", "report", "cancel", "resume", "tag", "delete"])
def test_an_unknown_experiment_names_the_database_and_the_known_ones(command: str, project: Path) -> None:
    args = [command, "quickstrat"] + (["x"] if command == "tag" else [])
    result = orch(*args)
    assert result.exit_code == 2
    assert f"no experiment named 'quickstrat' in {db_url(project)}" in result.stderr
    assert "experiments there: quickstart" in result.stderr


def test_an_empty_database_says_which_it_read(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'empty.db'}"
    Database(url).dispose()
    result = orch("status", "--db", url)
    assert result.exit_code == 0
    assert f"no experiments in {url}" in result.stdout
    unknown = orch("report", "x", "--db", url)
    assert unknown.exit_code == 2 and "has no experiments yet" in unknown.stderr


# --- tables ------------------------------------------------------------------------------------------

QUERY = "SELECT * FROM buffer_results LIMIT 5"


@pytest.mark.parametrize("width", [80, 120])
def test_a_wide_query_on_a_terminal_is_shown_one_record_per_block(project: Path, width: int) -> None:
    result = orch("sql", QUERY, columns=width, tty=True)
    assert result.exit_code == 0, result.output
    lines = result.plain.splitlines()
    assert all(len(line) <= width for line in lines), max(lines, key=len)
    assert "-[ RECORD 5 ]" in result.plain and "5 rows" in result.plain
    assert "…" not in result.plain
    assert any(re.fullmatch(r"target +\| hopper", line) for line in lines)
    assert any(re.fullmatch(r"run_key +\| [0-9a-f]{16}", line) for line in lines)


def test_a_narrow_query_on_a_terminal_is_a_table(project: Path) -> None:
    result = orch(
        "sql", "SELECT run_id, iteration, round(mean_return, 1) AS r FROM buffer_results LIMIT 1", tty=True
    )
    assert result.exit_code == 0
    assert BOX & set(result.plain) and "RECORD" not in result.plain
    assert "1 row" in result.plain and "1 rows" not in result.plain


def test_piped_output_is_plain_aligned_text(project: Path) -> None:
    result = orch("sql", QUERY, columns=40)
    assert result.exit_code == 0
    lines = result.stdout.splitlines()
    assert not BOX & set(result.stdout) and "…" not in result.stdout and "\x1b" not in result.stdout
    header = orch("sql", QUERY, "--csv").stdout.splitlines()[0].split(",")
    assert lines[0].split() == header and "run_key" in header
    assert len(lines) == 7 and lines[-1] == "5 rows"
    starts = {line.index("protagonist") for line in lines[1:6]}
    assert len(starts) == 1  # aligned


@pytest.mark.parametrize("width", [80, 120])
def test_status_fits_the_terminal_and_never_breaks_a_header_word(project: Path, width: int) -> None:
    for args in (["status"], ["status", "quickstart"]):
        result = orch(*args, columns=width, tty=True)
        assert result.exit_code == 0, result.output
        lines = [line for line in result.plain.splitlines() if "sqlite:///" not in line]
        assert all(len(line) <= width for line in lines), result.plain
        words = set(re.findall(r"[A-Za-z]+", result.plain))
        for header in ("experiment", "status", "snapshots", "evaluations", "scheduler", "configuration"):
            if header == "configuration" and len(args) == 1:
                continue
            assert header in words, (header, result.plain)
        for fragment in ("experime", "evaluatio", "schedule", "snapshot"):
            assert fragment not in words


# --- help ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("command", ["submit", "status", "sql", "delete", "compare", "tag"])
def test_help_shows_flags_without_a_type_and_arguments_by_name(command: str) -> None:
    result = orch(command, "--help")
    assert result.exit_code == 0
    assert "<bool>" not in result.stdout and "{" not in result.stdout
    usage = next(line for line in result.stdout.splitlines() if "Usage:" in line)
    assert re.search(rf"orch {command} \[OPTIONS\] [A-Z\[]", usage), usage


def test_version() -> None:
    result = orch("--version")
    assert result.exit_code == 0 and re.fullmatch(r"orch \S+\n", result.stdout)
    assert "<bool>" not in orch("--help").stdout


def test_torso_mass_has_one_unit_word() -> None:
    out = orch("envs", "--json").stdout
    assert "units" not in out and "5-unit" not in out
    assert "torso mass in kg" in out and "1 to 8 kg" in out


# --- honest state -------------------------------------------------------------------------------------

GRID = """
name: honest
source: hopper
train:
  algorithm: ppo
  clip: {clip}
  seed: {seed}
  lr: {lr}
  num_envs: 2
  horizon: 512
  batch_size: 64
  total_timesteps: {steps}
evaluate:
  episodes: 2
  steps_per_seed: 100
  targets: [hopper]
"""


def _grid(
    tmp: Path, clip: str = "[0.1, 0.2]", seed: str = "0", lr: str = "3.0e-4", steps: int = 1024
) -> Path:
    path = tmp / f"grid-{abs(hash((clip, seed, lr, steps)))}.yaml"
    path.write_text(GRID.format(clip=clip, seed=seed, lr=lr, steps=steps))
    return path


def _record(project: Path, path: Path) -> None:
    db = Database(db_url(project))
    try:
        record_grid(db, parse_grid(path.read_text(), str(path)))
    finally:
        db.dispose()


def test_resubmitting_with_a_changed_hyperparameter_is_refused_naming_it(project: Path) -> None:
    _record(project, _grid(project))
    before = orch("sql", "SELECT count(*) AS n FROM runs", "--csv").stdout
    changed = _grid(project, lr="1.0e-3")
    for extra in ([], ["--dry-run"]):
        result = orch("submit", str(changed), *extra)
        assert result.exit_code == 2, result.output
        assert "train.lr" in result.stderr and "0.0003 there, 0.001 here" in result.stderr
    assert orch("sql", "SELECT count(*) AS n FROM runs", "--csv").stdout == before


@pytest.mark.parametrize(
    "change",
    [{"seed": "[0, 1, 2]"}, {"clip": "[0.1, 0.2, 0.3]"}, {"clip": "[0.3]"}, {"lr": "[3.0e-4, 1.0e-3]"}],
    ids=str,
)
def test_adding_axis_values_is_allowed_and_dry_run_shows_new_and_existing_runs(
    project: Path, change: dict[str, str]
) -> None:
    _record(project, _grid(project))
    result = orch("submit", str(_grid(project, **change)), "--dry-run", "--json")
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["exists"] is True
    assert len(data["new_run_keys"]) + len(data["existing_run_keys"]) == data["runs"]
    assert data["new_run_keys"]
    table = orch("submit", str(_grid(project, **change)), "--dry-run")
    assert table.exit_code == 0
    states = [line.split()[-1] for line in table.stdout.splitlines() if re.match(r"[0-9a-f]{16} ", line)]
    assert states.count("new") == len(data["new_run_keys"])
    assert states.count("exists") == len(data["existing_run_keys"])
    _record(project, _grid(project, **change))  # and the real submit records them


def test_rounding_total_timesteps_up_is_said_at_submit(project: Path) -> None:
    result = orch("submit", str(_grid(project, steps=100)), "--dry-run", "--json")
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["notes"] == [
        "total_timesteps 100 is rounded up to whole iterations: 1,024 env steps (1 iteration of 1,024 steps)"
    ]
    assert "rounded up" in orch("submit", str(_grid(project, steps=100)), "--dry-run").stdout


def test_cancel_on_a_finished_experiment_changes_nothing(project: Path) -> None:
    before = (project / "orch.db").read_bytes()
    result = orch("cancel", "quickstart")
    assert result.exit_code == 0
    assert "is finished: nothing to cancel" in result.stdout and "cancelled" not in result.stdout
    assert json.loads(orch("status", "quickstart", "--json").stdout)["status"] == "finished"
    assert (project / "orch.db").read_bytes() == before


# --- live view ----------------------------------------------------------------------------------------


def test_watch_shows_running_runs_and_ends_when_the_experiment_ends(project: Path) -> None:
    db = Database(db_url(project))
    with db.session() as s:
        exp = s.scalar(select(Experiment).where(Experiment.name == "quickstart"))
        assert exp is not None
        exp.status = ExperimentStatus.RUNNING
        run = s.scalar(select(Run).where(Run.experiment_id == exp.id).order_by(Run.id).limit(1))
        assert run is not None
        run.status, run.iterations_done, run.timesteps_done = RunStatus.RUNNING, 3, 6144
        s.execute(update(TrainMetric).where(TrainMetric.run_id == run.id).values(steps_per_s=1024.0))
        s.execute(text("DELETE FROM train_metrics WHERE run_id = :r AND iteration > 3"), {"r": run.id})
        s.add(SchedulerProcess(experiment_id=exp.id, host="h", pid=1, heartbeat_at=utcnow()))
        exp_id, run_id = exp.id, run.id

    def finish() -> None:
        time.sleep(1.5)
        with db.session() as s:
            s.execute(update(Run).where(Run.id == run_id).values(status=RunStatus.FINISHED))
            s.execute(
                update(Experiment).where(Experiment.id == exp_id).values(status=ExperimentStatus.FINISHED)
            )
            s.execute(update(SchedulerProcess).values(stopped_at=utcnow()))

    thread = threading.Thread(target=finish)
    thread.start()
    started = time.monotonic()
    result = orch("status", "quickstart", "--watch", "--interval", "0.1", columns=120)
    thread.join()
    db.dispose()
    assert result.exit_code == 0, result.output
    assert time.monotonic() - started >= 1.5
    out = result.stdout
    assert "quickstart: running; runs 1/2 finished, 1 running; evaluations 30/30" in out
    row = next(line for line in out.splitlines() if re.match(rf"\s*{run_id}\s+3/5", line))
    assert row.split()[-2:] == ["1,024", "4s"]  # steps/s, and 4,096 steps left at that rate
    assert out.rstrip().endswith("experiment quickstart finished")


def test_watch_of_an_ended_experiment_returns_at_once(project: Path) -> None:
    result = orch("status", "quickstart", "--watch")
    assert result.exit_code == 0 and "experiment quickstart finished" in result.stdout


# --- compare ------------------------------------------------------------------------------------------


def test_compare_shows_configurations_differences_and_group_results(project: Path) -> None:
    _record(project, _grid(project, clip="0.2", lr="1.0e-3"))
    result = orch("compare", "quickstart", "honest", "--json")
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert {"clip", "lr", "num_envs"} <= set(data["differing_keys"]) and "seed" not in data["differing_keys"]
    # honest evaluates hopper alone: the overall column is over the targets both evaluate, not each one's own
    assert data["groups"] == ["shared targets", "perturbed"]
    rows = {(r["experiment"], r["differing"]["clip"]): r for r in data["configurations"]}
    assert set(rows) == {("quickstart", 0.01), ("quickstart", 0.2), ("honest", 0.2)}
    assert rows[("honest", 0.2)]["results"] == {}
    assert rows[("quickstart", 0.2)]["results"]["shared targets"]["targets"] == 1
    q = rows[("quickstart", 0.2)]["results"]["perturbed"]
    assert q["targets"] == 2 and 1 <= q["best_iteration"] <= 5 and q["best"] >= q["last"]
    expected = orch(
        "sql",
        "SELECT max(m) FROM (SELECT iteration, avg(mean_return) AS m FROM buffer_results "
        "WHERE experiment = 'quickstart' AND clip = 0.2 AND target <> 'hopper' GROUP BY iteration)",
        "--json",
    )
    assert q["best"] == pytest.approx(next(iter(json.loads(expected.stdout)[0].values())))
    for width in (80, 120):
        table = orch("compare", "quickstart", "honest", columns=width, tty=True)
        assert table.exit_code == 0 and all(len(line) <= width for line in table.plain.splitlines())
    assert orch("compare", "quickstart", "nope").exit_code == 2


# --- tags, notes, delete ------------------------------------------------------------------------------


def test_tags_and_notes_show_in_status(project: Path) -> None:
    assert orch("tag", "quickstart", "baseline", "v1").exit_code == 0
    assert orch("tag", "quickstart", "v1", "--remove").stdout.strip() == "quickstart tags: baseline"
    assert orch("tag", "quickstart", "best", "--snapshot", "3").exit_code == 0
    assert orch("note", "quickstart", "clip 0.01 learns nothing here").exit_code == 0
    bad = orch("tag", "quickstart", "x", "--snapshot", "9999")
    assert bad.exit_code == 2 and "has no snapshot 9999" in bad.stderr
    assert orch("tag", "quickstart", "no spaces").exit_code == 2
    status = orch("status", "quickstart", columns=120)
    assert "tags: baseline" in status.stdout and "snapshot 3 tags: best" in status.stdout
    assert "clip 0.01 learns nothing here" in status.stdout
    assert "baseline" in orch("status", columns=120).stdout
    data = json.loads(orch("status", "quickstart", "--json").stdout)
    assert data["tags"] == ["baseline"] and data["notes"][0]["text"] == "clip 0.01 learns nothing here"


def _with_store_objects(project: Path) -> tuple[SnapshotStore, str]:
    """Give every snapshot a real object; an `other` experiment's snapshot shares quickstart's first one."""
    store = SnapshotStore(f"file://{project / 'orch-store'}")
    _record(project, _grid(project))
    db = Database(db_url(project))
    with db.session() as s:
        for snap in s.scalars(select(Snapshot)):
            obj = store.put(f"snapshot {snap.id}".encode())
            snap.uri, snap.sha256, snap.bytes = obj.uri, obj.sha256, obj.bytes
        s.flush()
        first = s.scalar(select(Snapshot).order_by(Snapshot.id).limit(1))
        other_run = s.scalar(select(Run).join(Experiment).where(Experiment.name == "honest").limit(1))
        assert first is not None and other_run is not None
        s.add(
            Snapshot(
                run_id=other_run.id, role=Role.PROTAGONIST, iteration=1, timesteps=1,
                uri=first.uri, sha256=first.sha256, bytes=first.bytes,
            )
        )  # fmt: skip
        shared = first.uri
    db.dispose()
    return store, shared


def _objects(project: Path) -> set[Path]:
    return set((project / "orch-store").rglob("*.safetensors"))


def test_delete_asks_first_and_keeps_objects_other_experiments_use(project: Path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    _, shared = _with_store_objects(project)
    assert len(_objects(project)) == 10
    before = (project / "orch.db").read_bytes()
    refused = orch("delete", "quickstart")  # not a terminal and no --yes
    assert refused.exit_code == 2 and "--yes" in refused.stderr
    monkeypatch.setattr("orchestrator.commands.annotate.interactive", lambda: True)
    declined = orch("delete", "quickstart", input="n\n")
    assert declined.exit_code == 1 and "nothing deleted" in declined.stdout
    assert (project / "orch.db").read_bytes() == before and len(_objects(project)) == 10

    result = orch("delete", "quickstart", input="y\n")
    assert result.exit_code == 0, result.output
    assert "10 snapshots, 9 store objects removed, 1 kept" in result.stdout
    assert _objects(project) == {Path(shared.removeprefix("file://"))}
    db = Database(db_url(project), create=False)
    with db.session() as s:
        assert s.scalars(select(Experiment.name)).all() == ["honest"]
        assert s.scalar(select(func.count()).select_from(Episode)) == 0
        assert s.scalar(select(func.count()).select_from(TrainMetric)) == 0
        assert s.scalar(select(func.count()).select_from(Snapshot)) == 1
    db.dispose()
    assert orch("delete", "honest", "--yes").exit_code == 0
    assert _objects(project) == set()


def test_json_is_indented_for_people_and_compact_when_large(capsys, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from orchestrator.commands import common

    common.print_json({"runs": [1, 2]})
    small = capsys.readouterr().out
    assert small.count("\n") > 1 and json.loads(small) == {"runs": [1, 2]}
    monkeypatch.setattr(common, "COMPACT_JSON_BYTES", 10)
    common.print_json({"runs": list(range(100))})
    large = capsys.readouterr().out
    assert large.count("\n") == 1 and json.loads(large) == {"runs": list(range(100))}


def test_status_loads_neither_torch_nor_the_tuning_modules() -> None:
    """`orch status` answers in about a second: its imports stay off torch, Optuna and SciPy."""
    import subprocess
    import sys

    code = (
        "import sys; import db.models, db.queries, orchestrator.commands.status; "
        "print(sorted(m for m in ('torch', 'optuna', 'scipy') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
