"""Docs that are run: every block of README.md and docs/*.md that a user would copy is run or validated
here (or by the test named for it), so an example that orch refuses cannot be published.

- YAML: a grid is read as `orch submit` reads it, a tune file as `orch tune` does, a fragment
  (`variants:`, `init_from:`) inside the grid it belongs to, a target set as `orch envs` reads the
  sets; other YAML (Ray's cluster configs) must at least load.
- Commands: every `orch ...` line is parsed by the CLI itself (an unknown flag, a missing argument or a
  file that is not there fails); the README's "look at them" commands and every `--dry-run` are run.
- Python: every block compiles and what it imports exists; the README's API example runs on the
  quickstart experiment, and every `orch.f(...)` call the README makes binds to `f`'s signature.
- SQL: run on an experiment of the shape the doc describes (docs/queries.md's by test_queries_doc).

A block this test does not know how to check fails it: new examples get a check.
"""

from __future__ import annotations

import ast
import importlib
import inspect
import re
import shlex
import shutil
import sqlite3
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import typer
import yaml
from test_tuning import ScriptedScheduler
from typer.testing import CliRunner

import orch
from orchestrator.cli import app
from orchestrator.grid.spec import parse_grid
from orchestrator.tune.spec import parse_tune

try:  # Typer carries its own copy of click from 0.24 on
    from typer._click.exceptions import UsageError
except ImportError:  # pragma: no cover - an older Typer on click itself
    from click import UsageError

ROOT = Path(__file__).resolve().parent.parent
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^```(?P<lang>\w*)\n(?P<body>.*?)^```", re.DOTALL | re.MULTILINE)
COVERED_ELSEWHERE = {
    "docs/queries.md": "sql: tests/test_queries_doc.py runs each query and compares its output",
    "docs/finetuning.md": "its grids and console blocks: tests/test_finetuning_doc.py runs them",
}
NOT_COMMANDS = {"docs/architecture.md", "docs/rarl.md"}
"""files whose unlabelled blocks are diagrams or listings, not commands"""


@dataclass(frozen=True)
class Block:
    file: str
    line: int
    lang: str
    body: str

    @property
    def where(self) -> str:
        return f"{self.file}:{self.line}"


def blocks(lang: str | None = None) -> list[Block]:
    out = []
    for path in DOCS:
        text = path.read_text()
        for m in FENCE.finditer(text):
            if lang is None or m["lang"] == lang:
                line = text.count("\n", 0, m.start()) + 1
                out.append(Block(str(path.relative_to(ROOT)), line, m["lang"], m["body"]))
    return out


def test_every_block_is_of_a_kind_this_test_checks() -> None:
    known = {"yaml", "bash", "console", "python", "sql", ""}
    assert {b.lang for b in blocks()} <= known, {b.where: b.lang for b in blocks() if b.lang not in known}


# --- YAML ----------------------------------------------------------------------------------------


def _yaml_blocks() -> list[Block]:
    return blocks("yaml")


@pytest.mark.parametrize("block", _yaml_blocks(), ids=lambda b: b.where)
def test_every_yaml_block_is_what_orch_reads(block: Block) -> None:
    doc = yaml.safe_load(block.body)
    assert isinstance(doc, dict), block.where
    if block.body.startswith("# ") and block.file == "docs/finetuning.md":
        pytest.skip(COVERED_ELSEWHERE[block.file])
    if "search" in doc:
        spec = parse_tune(block.body, block.where, base_dir=ROOT / "configs")
        assert spec.n_trials >= 1
    elif "name" in doc and ({"train", "evaluate", "variants"} & set(doc)):
        assert parse_grid(block.body, block.where, base_dir=ROOT / "configs").runs
    elif set(doc) == {"variants"}:
        base = _yaml_grid_before(block)
        grid = {**yaml.safe_load(base), "variants": doc["variants"]}
        grid["train"] = {k: v for k, v in grid["train"].items() if k not in _variant_keys(doc)}
        parsed = parse_grid(yaml.safe_dump(grid, sort_keys=False), block.where, base_dir=ROOT / "configs")
        assert {r.algorithm for r in parsed.runs} == {"ppo", "rarl", "sc-rarl", "acc-rarl"}
    elif set(doc) == {"init_from"}:
        from orchestrator.grid.init_from import parse_init_from

        assert parse_init_from(doc["init_from"], block.where, "init_from") is not None
    elif {"name", "targets"} <= set(doc) and "train" not in doc:
        from workers.envs.sets import read_target_set

        tmp = Path(pytest.importorskip("tempfile").mkdtemp()) / f"{doc['name']}.yaml"
        tmp.write_text(block.body)
        assert read_target_set(tmp).names
    elif block.file == "docs/cluster.md":  # Ray's own files: the autoscaler's and KubeRay's
        assert "cluster_name" in doc or doc.get("kind") == "RayCluster", block.where
    else:
        pytest.fail(f"{block.where}: a YAML block of no kind this test knows: {sorted(doc)}")


def _yaml_grid_before(block: Block) -> str:
    """The full grid shown before a fragment in the same file."""
    grids = [
        b
        for b in _yaml_blocks()
        if b.file == block.file and b.line < block.line and "name:" in b.body and "train:" in b.body
    ]
    assert grids, f"{block.where}: a fragment with no grid before it"
    return grids[-1].body


def _variant_keys(doc: dict) -> set[str]:
    return {k for v in doc["variants"] for k in v}


def test_the_tuning_docs_example_is_accepted() -> None:
    """The example a new user copied first and was refused ("is also fixed in train")."""
    (tuning,) = [b for b in _yaml_blocks() if b.file == "docs/tuning.md"]
    spec = parse_tune(tuning.body, "docs/tuning.md")
    assert {p.name for p in spec.search} == {"clip", "lr", "batch_size", "algorithm"}


# --- commands ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Command:
    where: str
    words: list[str]

    @property
    def text(self) -> str:
        return shlex.join(self.words)


SYNOPSIS = re.compile(r"\[--|\w\|\w|\bEXPERIMENT\b|\bRUN\b")
"""a usage line (`orch render EXPERIMENT --run RUN [--iteration I]`), not a command to copy"""


def commands() -> list[Command]:
    """Every `orch ...` command of the docs' shell blocks, from the word `orch` on, comments cut."""
    out = []
    for b in blocks():
        if b.lang not in ("bash", "console", "") or (b.lang == "" and b.file in NOT_COMMANDS):
            continue
        for n, raw in _logical_lines(b.body):
            line = raw.strip()
            if b.lang == "console":
                if not line.startswith("$ "):
                    continue  # output
                line = line[2:]
            if SYNOPSIS.search(line):
                continue
            words = shlex.split(line, comments=True)
            # from the word orch that starts the command (`docker compose run orch orch status`: the second)
            starts = [k for k, w in enumerate(words) if w == "orch" and words[k + 1 : k + 2] != ["orch"]]
            if starts:
                out.append(Command(f"{b.file}:{b.line + n + 1}", words[starts[0] :]))
    return out


def _logical_lines(body: str) -> list[tuple[int, str]]:
    """A block's lines with each `\\`-continued command joined into one, numbered by its first."""
    out: list[tuple[int, str]] = []
    pending: tuple[int, str] | None = None
    for n, raw in enumerate(body.splitlines()):
        start, text = pending if pending is not None else (n, "")
        text += raw.rstrip()
        if text.endswith("\\"):
            pending = (start, text[:-1] + " ")
            continue
        pending = None
        out.append((start, text))
    if pending is not None:
        out.append(pending)
    return out


def _parse(words: list[str]) -> None:
    """Parse `orch ARGS` as the CLI would, down to the subcommand, without running it."""
    group = typer.main.get_command(app)
    ctx = group.make_context("orch", list(words[1:]), resilient_parsing=False)
    command: Any = group
    while hasattr(command, "resolve_command"):  # a group: on to its subcommand
        name, command, args = command.resolve_command(ctx, _rest(ctx))
        assert command is not None, words
        for param in command.params:  # an option it would prompt for (a password): answered here
            if getattr(param, "prompt", None) and not set(param.opts) & set(args):
                args = [*args, param.opts[0], "answered"]
        ctx = command.make_context(name or "", args, parent=ctx)


def _rest(ctx: Any) -> list[str]:
    """What a group's context left for its subcommand (click keeps the subcommand's name apart)."""
    protected = getattr(ctx, "_protected_args", None) or []
    return [*protected, *ctx.args]


def test_the_docs_show_commands() -> None:
    found = commands()
    assert len(found) >= 20 and {c.words[1] for c in found} >= {"submit", "status", "sql", "report", "db"}


@pytest.mark.parametrize("command", commands(), ids=lambda c: f"{c.where} {c.text[:60]}")
def test_every_command_parses_and_names_files_that_exist(command: Command) -> None:
    _parse(command.words)
    for word in command.words:
        if word.startswith("configs/"):
            path = ROOT / word
            assert path.is_file(), f"{command.where}: {word} does not exist"
            if word.endswith(".yaml") and command.words[1] == "submit":
                parse_grid(path.read_text(), word, base_dir=path.parent)
            elif word.endswith(".yaml") and command.words[1] == "tune":
                parse_tune(path.read_text(), word, base_dir=path.parent)


def test_a_command_the_cli_would_refuse_is_caught() -> None:
    for refused in (
        ["orch", "status", "--no-such-flag"],
        ["orch", "db", "upgrade", "--dbb", "x"],
        ["orch", "submit"],  # its grid is missing
        ["orch", "tune", "t.yaml", "--dryrun"],
        ["orch", "no-such-command"],
    ):
        with pytest.raises(UsageError):
            _parse(refused)
    _parse(["orch", "db", "upgrade", "--db", "sqlite:///x.db"])


@pytest.fixture
def quickstart(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """The quickstart experiment, finished (docs/queries_doc.py's), in a project directory that has
    configs/quickstart.yaml as the repository does."""
    sys.path.insert(0, str(ROOT / "docs"))
    import queries_doc

    for var in ("ORCH_DB_URL", "ORCH_STORE_URL", "ORCH_LOG_DIR", "RAY_ADDRESS"):
        monkeypatch.delenv(var, raising=False)
    queries_doc.build(f"sqlite:///{tmp_path / 'orch.db'}")
    (tmp_path / "configs").mkdir()
    for name in ("quickstart.yaml", "tune-quickstart.yaml"):
        shutil.copy(ROOT / "configs" / name, tmp_path / "configs" / name)
    monkeypatch.chdir(tmp_path)
    return tmp_path


def test_the_readmes_look_at_them_commands_run(quickstart: Path) -> None:
    readme = [c for c in commands() if c.where.startswith("README.md")]
    looked = [c for c in readme if c.words[1] in ("status", "sql", "report")]
    assert len(looked) >= 6
    for c in looked:
        result = CliRunner().invoke(app, c.words[1:], env={"COLUMNS": "120"})
        assert result.exit_code == 0, (c.text, result.output)
    assert (quickstart / "quickstart-report.html").is_file()


def test_every_dry_run_in_the_docs_runs(quickstart: Path) -> None:
    dry = [c for c in commands() if "--dry-run" in c.words and c.where.split(":")[0] not in COVERED_ELSEWHERE]
    assert dry
    for c in dry:
        words = [str(ROOT / w) if w.startswith("configs/") else w for w in c.words]
        result = CliRunner().invoke(app, words[1:], env={"COLUMNS": "120"})
        assert result.exit_code == 0, (c.text, result.output)
        assert "dry run: nothing was written" in result.stdout


# --- Python --------------------------------------------------------------------------------------


@pytest.mark.parametrize("block", blocks("python"), ids=lambda b: b.where)
def test_every_python_block_compiles_and_imports_what_exists(block: Block) -> None:
    tree = ast.parse(block.body, block.where)
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name != "stable_baselines3" or importlib.util.find_spec(alias.name):
                    importlib.import_module(alias.name)
        elif isinstance(node, ast.ImportFrom) and node.module:
            if node.module == "stable_baselines3" and not importlib.util.find_spec(node.module):
                continue
            module = importlib.import_module(node.module)
            for alias in node.names:
                assert hasattr(module, alias.name), f"{block.where}: {node.module} has no {alias.name}"


def _readme_api_blocks() -> list[Block]:
    return [b for b in blocks("python") if b.file == "README.md" and "orch." in b.body]


def test_the_readmes_python_api_example_runs(quickstart: Path) -> None:
    first = _readme_api_blocks()[0]
    namespace: dict[str, object] = {}
    exec(compile(first.body, first.where, "exec"), namespace)  # the quickstart is there: submit adds nothing
    assert orch.status("quickstart")["status"] == "finished"


def test_every_orch_call_in_the_readme_binds_to_the_function() -> None:
    calls = []
    for block in _readme_api_blocks():
        for node in ast.walk(ast.parse(block.body)):
            if (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Attribute)
                and isinstance(node.func.value, ast.Name)
                and node.func.value.id == "orch"
            ):
                calls.append(node)
    assert {c.func.attr for c in calls} >= {"submit", "status", "buffer_results", "tune", "select", "study"}
    for call in calls:
        name = call.func.attr
        assert name in orch.__all__, name
        signature = inspect.signature(getattr(orch, name))
        signature.bind(*[None] * len(call.args), **{k.arg: None for k in call.keywords if k.arg})


# --- SQL -----------------------------------------------------------------------------------------


def _statements(block: Block) -> list[str]:
    text = "\n".join(line for line in block.body.splitlines() if not line.strip().startswith("--"))
    return [s.strip() for s in text.split(";") if s.strip()]


def test_the_rarl_docs_queries_run(quickstart: Path) -> None:
    (block,) = [b for b in blocks("sql") if b.file == "docs/rarl.md"]
    for statement in _statements(block):
        orch.sql(statement)  # the quickstart has no RARL run: the queries run and find none


def test_the_tuning_docs_query_runs_on_a_study(tmp_path: Path) -> None:
    from db.session import Database
    from orchestrator.tune.tuner import Tuner, record_tune

    db = Database(f"sqlite:///{tmp_path / 'orch.db'}")
    spec = parse_tune((ROOT / "configs" / "tune-quickstart.yaml").read_text(), "tune-quickstart.yaml")
    record_tune(db, spec)
    tuner = Tuner(db, spec.name, spec)
    ScriptedScheduler(db, spec.name, tuner).run()
    db.dispose()
    with sqlite3.connect(tmp_path / "orch.db") as done:  # Optuna's rows into the file
        done.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    (block,) = [b for b in blocks("sql") if b.file == "docs/tuning.md"]
    (query,) = _statements(block)
    rows = orch.sql(query, db=db.url)
    assert len(rows) == 4 and list(rows.columns) == [
        "number",
        "state",
        "value",
        "best_iteration",
        "run_id",
        "clip",
        "lr",
    ]
    assert set(rows["state"]) == {"COMPLETE"} and rows["clip"].notna().all()


def test_the_reader_role_block_is_what_orch_db_grant_reader_runs() -> None:
    """docs/queries.md's PostgreSQL statements (tests/test_sql_postgres.py runs grant_reader itself)."""
    from db.readonly import grant_reader

    (block,) = [b for b in blocks("sql") if b.file == "docs/queries.md" and "CREATE ROLE" in b.body]
    source = " ".join(inspect.getsource(grant_reader).split())
    for statement in _statements(block):
        words = statement.replace("orch_reader", "{role}").replace("DATABASE orch", 'DATABASE "{database}"')
        words = words.split(" LOGIN")[0].replace("CREATE ROLE", "ROLE")
        assert words in source, (statement, words)


RESULT_COMMENT = re.compile(r'^(?P<code>.+?)\s{2,}#\s+"(?P<value>[^"]*)"\s*$')
"""`expression  # "what it gives"`: a line of a doc's Python whose comment states its result"""


def test_the_envs_docs_python_runs_and_gives_what_its_comments_say() -> None:
    """docs/envs.md's blocks that build envs (the Stable-Baselines3 one trains: its imports are checked)."""
    ran = 0
    for block in blocks("python"):
        if block.file != "docs/envs.md" or "stable_baselines3" in block.body:
            continue
        namespace: dict[str, object] = {}
        exec(compile(block.body, block.where, "exec"), namespace)
        for line in block.body.splitlines():
            m = RESULT_COMMENT.match(line)
            if m is None or not isinstance(ast.parse(m["code"]).body[0], ast.Expr):
                continue  # an assignment or an import: run above, nothing stated
            assert eval(m["code"], namespace) == m["value"], (block.where, line)
            ran += 1
    assert ran >= 2
