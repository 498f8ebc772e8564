"""The README's rule for every command that prints a table: piped, plain aligned text (no box drawing, no
colour, nothing cut, nothing wrapped inside a word); on a terminal of 80 columns, lines that fit and
words left whole. And an attached scheduler's progress in a log: a line per event, no bars."""

from __future__ import annotations

import io
import re
import sqlite3
import sys
from pathlib import Path

import pytest
from rich.console import Console
from test_cli_ux import ANSI, BOX, orch
from test_select import HEAVY, VALIDATION, build_buffer
from test_tuning import TUNE, ScriptedScheduler

from db.session import Database
from orchestrator.progress import LineDisplay, RichDisplay, display_for
from orchestrator.tune.spec import parse_tune
from orchestrator.tune.tuner import Tuner, record_tune

ROOT = Path(__file__).resolve().parent.parent
QUICKSTART = ROOT / "configs" / "quickstart.yaml"


@pytest.fixture(scope="module")
def results(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One database with the quickstart experiment, a buffer with validation results (`buf`) and a
    finished study (`study`): every table command has something to show."""
    sys.path.insert(0, str(ROOT / "docs"))
    import queries_doc

    path = tmp_path_factory.mktemp("piped") / "orch.db"
    queries_doc.build(f"sqlite:///{path}")
    buffer = Database(f"sqlite:///{path.parent / 'buf.db'}")
    build_buffer(buffer)
    buffer.dispose()
    db = Database(f"sqlite:///{path}")
    spec = parse_tune(TUNE.replace("pruner: {type: median, n_startup_trials: 2}", "pruner: none"), "s.yaml")
    record_tune(db, spec)
    tuner = Tuner(db, "study", spec)
    ScriptedScheduler(db, "study", tuner).run()
    db.dispose()
    with sqlite3.connect(path) as done:  # Optuna's connections are still open: its rows into the file
        done.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    return path


@pytest.fixture
def project(results: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    for var in ("ORCH_DB_URL", "ORCH_STORE_URL", "ORCH_LOG_DIR"):
        monkeypatch.delenv(var, raising=False)
    for name in ("orch.db", "buf.db"):
        (tmp_path / name).write_bytes((results.parent / name).read_bytes())
    monkeypatch.chdir(tmp_path)
    return tmp_path


SELECT = [
    "select",
    "buf",
    "--validation",
    VALIDATION,
    "--targets",
    HEAVY,
    "--episodes",
    "2",
    "--db",
    "sqlite:///buf.db",
]
TABLES = {
    # command: the header line it prints piped, its columns in order
    "status": (["status"], ["experiment", "status", "runs done", "env steps", "snapshots", "evaluations"]),
    "status EXP": (["status", "quickstart"], ["run", "configuration", "seed", "status", "iterations"]),
    "status --watch": (["status", "quickstart", "--watch"], []),
    "sql": (["sql", "SELECT * FROM buffer_results LIMIT 3"], ["experiment", "run_id", "algorithm", "clip"]),
    "compare": (["compare", "quickstart", "study"], ["experiment", "configuration", "shared targets"]),
    "envs": (["envs"], ["env", "parameter", "type", "default", "valid", "meaning"]),
    "submit --dry-run": (
        ["submit", str(QUICKSTART), "--dry-run"],
        ["run key", "configuration", "seed", "state"],
    ),
    "select": (SELECT, ["configuration", "target", "validation-best", "last", "source-best", "oracle", "ρ"]),
    "tune --dry-run": (["tune", str(ROOT / "configs" / "tune-quickstart.yaml"), "--dry-run"], []),
}


def header_line(columns: list[str]) -> re.Pattern[str]:
    """A piped header: the columns in order, two spaces or more apart, each whole."""
    return re.compile(r"^" + r" {2,}".join(re.escape(c) for c in columns) + r"( |$)")


@pytest.mark.parametrize("name", list(TABLES))
def test_every_table_command_piped_is_plain_aligned_text(project: Path, name: str) -> None:
    args, columns = TABLES[name]
    result = orch(*args, columns=80)
    assert result.exit_code == 0, result.output
    out = result.stdout
    assert not BOX & set(out), out
    assert "…" not in out and "\x1b" not in out  # nothing cut, no colour or cursor codes
    if columns:
        assert any(header_line(columns).match(line) for line in out.splitlines()), out
    # piped, a table is never wrapped to the width: some of these lines run past 80 columns
    if name in ("envs", "select", "sql"):
        assert max(len(line) for line in out.splitlines()) > 80


def test_piped_select_keeps_its_headers_and_cells_whole(project: Path) -> None:
    out = orch(*SELECT, columns=80).stdout
    lines = out.splitlines()
    head = next(i for i, line in enumerate(lines) if line.startswith("configuration"))
    for fragment in ("validati", "on-best", "validat…"):
        assert not any(line.strip() == fragment for line in lines)
    body = lines[head + 1 : head + 3]
    assert [line.split("  ")[0] for line in body] == ["ppo clip=0.01", "ppo clip=0.2"], body
    column = lines[head].index("validation-best")
    assert [line[column:].split("  ")[0] for line in body] == ["30: 950 (300)", "50: 500 (0)"]  # aligned


@pytest.mark.parametrize("name", list(TABLES))
def test_on_an_80_column_terminal_every_line_fits_and_no_word_is_broken(project: Path, name: str) -> None:
    args, columns = TABLES[name]
    result = orch(*args, columns=80, tty=True)
    assert result.exit_code == 0, result.output
    lines = [line for line in result.plain.splitlines() if "sqlite:///" not in line and "/" not in line]
    assert all(len(line) <= 80 for line in lines), max(lines, key=len)
    words = set(re.findall(r"[\w?=.-]+", result.plain))
    for column in columns:
        for word in column.split():
            assert word in words, (word, result.plain)


def test_dry_runs_say_what_a_tiny_grid_costs_in_a_unit_that_shows_it(project: Path) -> None:
    out = orch("submit", str(QUICKSTART), "--dry-run").stdout
    assert "0.00" not in out
    assert re.search(r"^total +[\d.]+ core-(seconds|minutes)$", out, re.MULTILINE), out


# --- progress in a log -----------------------------------------------------------------------------


def test_progress_in_a_log_is_a_line_per_event_never_cut() -> None:
    buffer = io.StringIO()
    console = Console(file=buffer, width=40, force_terminal=False)
    display = display_for(console)
    assert isinstance(display, LineDisplay)
    label = "ppo clip=0.01 lr=0.0003 with a label longer than the console is wide"
    with display:
        display.run_started(3, label, 0, 20)
        for done in range(1, 21):
            display.run_progress(3, done)
        display.run_ended(3, "finished")
        for done in range(0, 101):
            display.evaluations(done, 100)
        display.message("experiment x finished")
    lines = buffer.getvalue().splitlines()
    assert lines[0] == f"run 3 {label}: started at iteration 0/20"
    assert [line for line in lines if ": iteration" in line] == [
        f"run 3 {label}: iteration {n}/20" for n in range(2, 21, 2)
    ]  # a line at each tenth of the run, whole however wide the label
    assert f"run 3 {label}: finished" in lines
    assert [line for line in lines if line.startswith("evaluations")] == [
        f"evaluations {n}/100" for n in range(0, 101, 10)
    ]
    assert lines[-1] == "experiment x finished" and not any("━" in line for line in lines)


def test_a_terminal_gets_progress_bars() -> None:
    console = Console(file=io.StringIO(), force_terminal=True, width=80)
    assert isinstance(display_for(console), RichDisplay)


def test_a_log_gets_no_ansi_from_a_submit_wait(project: Path) -> None:
    """The finished quickstart submitted again: nothing to run, and its message is plain."""
    out = orch("submit", str(QUICKSTART), "--wait").stdout
    assert "adds nothing new" in out and not ANSI.search(out)


def test_a_long_text_column_too_narrow_to_read_is_shown_a_record_per_block() -> None:
    from orchestrator.commands.tables import print_table

    def shown(rows: list[list[str]]) -> str:
        buffer = io.StringIO()
        print_table(Console(file=buffer, width=80, force_terminal=True), ["name", "kind", "meaning"], rows)
        return ANSI.sub("", buffer.getvalue())

    sentence = "a sentence long enough that a column of it narrowed to fit would hold a word per line " * 2
    # two columns of unbreakable words leave the sentence 19 columns: it would be a word per line
    blocks = shown([["n" * 30, "k" * 25, sentence]])
    assert "-[ RECORD 1 ]" in blocks and "meaning | a sentence long enough" in blocks
    assert all(len(line) <= 80 for line in blocks.splitlines())
    table = shown([["torso_mass", "number", "short words"]])
    assert "RECORD" not in table and BOX & set(table)
