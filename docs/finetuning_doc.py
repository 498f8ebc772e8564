"""The worked example of docs/finetuning.md: its commands run for real, their outputs put in the doc,
checked by tests/test_finetuning_doc.py.

The doc's ```yaml blocks that start with a `# NAME.yaml` line are the example's grid files; its
```console blocks hold `$ orch ...` commands, each followed by what it prints (stdout and stderr as a
terminal shows them, 100 columns wide). The commands run in the doc's order in an empty directory,
which the outputs call /home/me/ft. What differs from run to run or machine to machine is masked or
left out, the same way when the doc is written and when it is checked:

- the directory's path becomes /home/me/ft; the scheduler's pid, host and CPU count, heartbeat ages and
  file sizes become <pid>, <host>, <n>, <age>, <size>;
- the scheduler's log file's time stamp becomes <time>;
- progress (the lines an attached scheduler prints per run and for evaluations as they go, or progress
  bars), the dry run's estimate table (measured step rates) and the provenance line (versions, commit)
  are left out: a line `…` stands for the lines left out there.

The block after the `<!-- fine-tuning section of FILE -->` line is the fine-tuning table of the report
page FILE as a Markdown table. Its metric cells are returns of real training, which differ from
platform to platform (the arithmetic differs in its last bits and training carries that on; whether a
curve reaches the threshold can too), so the check compares their shape (each value as N) and
everything else exactly. On one platform the returns are bit-identical from run to run.

    python docs/finetuning_doc.py --write        # run the example (local Ray) and rewrite the outputs
    python docs/finetuning_doc.py                # exit 1 if the doc does not match (local Ray)
    python docs/finetuning_doc.py --in-process   # the same check with the scheduler in this process

`--in-process` runs the scheduler's jobs in this process instead of on local Ray (the same training and
evaluation code; no Ray start-up), which is what the test does.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from html.parser import HTMLParser
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "finetuning.md"
SHOWN_DIR = "/home/me/ft"
COLUMNS = "100"
GRID_BLOCK = re.compile(r"```yaml\n# (?P<name>[\w.-]+\.yaml)\n(?P<body>.*?)```", re.DOTALL)
CONSOLE_BLOCK = re.compile(r"```console\n(?P<body>.*?)```", re.DOTALL)
SECTION = re.compile(
    r"<!-- fine-tuning section of (?P<page>[\w.-]+\.html) -->\n(?P<table>(?:\|.*\n)*)", re.MULTILINE
)
LEFT_OUT = "…"
ESTIMATE_TITLE = "(dry run: nothing was written)"
"""the end of the line over the dry run's estimate rows"""
ESTIMATE_END = "rates of "
"""the start of the estimate's last line (the machine its rates were measured on, their cache)"""
PROGRESS_LINE = re.compile(
    r"^(run \d+( .*)?: (started at iteration [\d,]+/[\d,]+|iteration [\d,]+/[\d,]+|"
    r"finished|failed|pruned|cancelled)|evaluations [\d,]+/[\d,]+)$"
)
"""a line of an attached scheduler's progress in a log (`orchestrator.progress.LineDisplay`)"""


@dataclass(frozen=True)
class Step:
    command: str
    """as the doc writes it, starting with `orch `"""
    output: str
    """what it printed, tidied"""
    exit_code: int


def commands(doc: str) -> list[str]:
    """The `$ orch ...` commands of the doc's console blocks, in order."""
    return [
        line[2:]
        for block in CONSOLE_BLOCK.finditer(doc)
        for line in block["body"].splitlines()
        if line.startswith("$ orch ")
    ]


def grids(doc: str) -> dict[str, str]:
    """File name -> text of the doc's grid files."""
    return {m["name"]: m["body"] for m in GRID_BLOCK.finditer(doc)}


def tidy(output: str, workdir: Path) -> str:
    """`output` with what varies masked, and lines left out marked by one `…` line each run of them."""
    text = output.replace(str(workdir), SHOWN_DIR)
    text = re.sub(r"scheduler pid \d+ on [^\s:,]+", "scheduler pid <pid> on <host>", text)
    text = re.sub(r"\bCPUs \d+", "CPUs <n>", text)
    text = re.sub(r"last heartbeat \S+ ago", "last heartbeat <age> ago", text)
    text = re.sub(r"\(\d[\d.,]* [kMG]?B\)", "(<size>)", text)
    text = re.sub(r"^submitted with orch .*?\son\s+\S+$", LEFT_OUT, text, flags=re.DOTALL | re.MULTILINE)
    text = re.sub(r"-\d{8}-\d{6}\.log\b", "-<time>.log", text)
    lines: list[str] = []
    in_estimate = False
    for line in text.splitlines():
        if in_estimate:  # the dry run's estimate rows, up to its last line
            in_estimate = not line.startswith(ESTIMATE_END)
            left_out = True
        else:
            in_estimate = line.endswith(ESTIMATE_TITLE)
            left_out = (
                "━" in line  # a progress bar
                or PROGRESS_LINE.match(line) is not None
                or line == LEFT_OUT
            ) and not in_estimate
        if left_out:
            if not lines or lines[-1] != LEFT_OUT:
                lines.append(LEFT_OUT)
        else:
            lines.append(line)
    return "".join(f"{line}\n" for line in lines)


class _Table(HTMLParser):
    """The rows (lists of cell texts) of the first <table> after the fine-tuning heading."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.seen_heading = False
        self.in_table = False
        self.done = False
        self.rows: list[list[str]] = []
        self.cell: list[str] | None = None

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        if tag == "h2" and ("id", "finetuning") in attrs:
            self.seen_heading = True
        elif tag == "table" and self.seen_heading and not self.done:
            self.in_table = True
        elif self.in_table and tag == "tr":
            self.rows.append([])
        elif self.in_table and tag in ("td", "th"):
            self.cell = []

    def handle_endtag(self, tag: str) -> None:
        if self.in_table and tag in ("td", "th") and self.cell is not None:
            self.rows[-1].append("".join(self.cell).strip())
            self.cell = None
        elif self.in_table and tag == "table":
            self.in_table, self.done = False, True

    def handle_data(self, data: str) -> None:
        if self.cell is not None:
            self.cell.append(data)


def section_table(page: Path) -> str:
    """The report page's fine-tuning table as a Markdown table."""
    parser = _Table()
    parser.feed(page.read_text())
    if not parser.rows:
        raise RuntimeError(f"{page} has no fine-tuning section")
    head, *body = parser.rows
    lines = [head, ["---"] * len(head), *body]
    return "".join("| " + " | ".join(c.replace("|", "\\|") for c in row) + " |\n" for row in lines)


def shape(table: str) -> str:
    """A fine-tuning table with each value of its metric cells (a number, or — for none) as N: what does
    not vary across platforms."""
    out = []
    for line in table.splitlines():
        cells = line.split(" | ")
        out.append(" | ".join(cells[:3] + [re.sub(r"-?\d[\d,]*(\.\d+)?|—|nan", "N", c) for c in cells[3:]]))
    return "\n".join(out)


@contextmanager
def _environment(workdir: Path) -> Iterator[None]:
    """The example's directory as the working directory, no orch settings from outside."""
    saved_env, saved_cwd = dict(os.environ), os.getcwd()
    for name in ("ORCH_DB_URL", "ORCH_STORE_URL", "ORCH_LOG_DIR", "RAY_ADDRESS"):
        os.environ.pop(name, None)
    os.environ["COLUMNS"] = COLUMNS
    os.chdir(workdir)
    try:
        yield
    finally:
        os.chdir(saved_cwd)
        os.environ.clear()
        os.environ.update(saved_env)


def _run_with_ray(command: str, workdir: Path) -> tuple[str, int]:
    """`command` as a user runs it: its own process, the scheduler on local Ray."""
    args = [sys.executable, "-m", "orchestrator.cli", *_split(command)]
    env = dict(os.environ)  # the orch of this checkout, wherever the package is installed from
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    done = subprocess.run(
        args, cwd=workdir, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    return done.stdout, done.returncode


def _run_in_process(command: str, workdir: Path) -> tuple[str, int]:
    """`command` through the CLI in this process, the scheduler's jobs in this process too."""
    from typer.testing import CliRunner

    from orchestrator.cli import app
    from orchestrator.scheduler import loop
    from orchestrator.scheduler.inprocess import InProcessBackend

    ray_backend = loop.RayBackend
    loop.RayBackend = lambda *args, **kwargs: InProcessBackend(cpus=2)  # type: ignore[assignment,misc]
    try:
        result = CliRunner().invoke(app, _split(command), env={"COLUMNS": COLUMNS})
    finally:
        loop.RayBackend = ray_backend  # type: ignore[misc]
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        raise RuntimeError(f"`{command}` raised {result.exception!r}:\n{result.output}") from result.exception
    return result.output, result.exit_code


def _split(command: str) -> list[str]:
    words = shlex.split(command)
    if words[0] != "orch":
        raise ValueError(f"not an orch command: {command}")
    return words[1:]


def run_example(doc: str, workdir: Path, *, in_process: bool) -> tuple[list[Step], dict[str, str]]:
    """Write the doc's grids into the empty `workdir`, run its commands there in order; the steps and,
    by page name, the fine-tuning tables of the report pages the doc shows."""
    for name, body in grids(doc).items():
        (workdir / name).write_text(body)
    run = _run_in_process if in_process else _run_with_ray
    steps = []
    with _environment(workdir):
        for command in commands(doc):
            output, code = run(command, workdir)
            steps.append(Step(command, tidy(output, workdir), code))
    tables = {m["page"]: section_table(workdir / m["page"]) for m in SECTION.finditer(doc)}
    return steps, tables


def regenerate(doc: str, steps: list[Step], tables: dict[str, str]) -> str:
    """`doc` with each command's output and each fine-tuning table replaced by the ones given."""
    outputs = iter(steps)

    def console(block: re.Match[str]) -> str:
        lines = []
        for line in block["body"].splitlines():
            if line.startswith("$ orch "):
                step = next(outputs)
                if step.command != line[2:]:
                    raise RuntimeError(f"the doc's commands changed while it was written: {line}")
                lines.append(f"{line}\n{step.output}")
        return "```console\n" + "".join(lines) + "```"

    text = CONSOLE_BLOCK.sub(console, doc)
    return SECTION.sub(lambda m: f"<!-- fine-tuning section of {m['page']} -->\n{tables[m['page']]}", text)


def shown(doc: str) -> tuple[list[str], dict[str, str]]:
    """The outputs the doc shows: one per command, and the fine-tuning tables by page."""
    outputs = []
    for block in CONSOLE_BLOCK.finditer(doc):
        for chunk in re.split(r"^\$ orch .*\n", block["body"], flags=re.MULTILINE)[1:]:
            outputs.append(chunk)
    return outputs, {m["page"]: m["table"] for m in SECTION.finditer(doc)}


def stale(doc: str, steps: list[Step], tables: dict[str, str]) -> list[str]:
    """What the doc shows that the example no longer prints, one line each."""
    outputs, shown_tables = shown(doc)
    problems = [
        f"stale output after: $ {step.command}"
        for step, output in zip(steps, outputs, strict=True)
        if step.output != output
    ]
    problems += [
        f"stale fine-tuning table of {page}"
        for page, table in tables.items()
        if shape(table) != shape(shown_tables[page])
    ]
    return problems


def main(argv: list[str]) -> int:
    sys.path.insert(0, str(ROOT))
    doc = DOC.read_text()
    with tempfile.TemporaryDirectory(prefix="ft-") as tmp:
        steps, tables = run_example(doc, Path(tmp), in_process="--in-process" in argv)
    if "--write" in argv:
        DOC.write_text(regenerate(doc, steps, tables))
        return 0
    problems = stale(doc, steps, tables)
    for problem in problems:
        print(problem, file=sys.stderr)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
