"""docs/finetuning.md's worked example shows what orch prints: its commands are run on its grid files (the
scheduler's jobs in this process) and every output, and the report's fine-tuning table, compared."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parent.parent / "docs" / "finetuning_doc.py"


def _module():  # type: ignore[no-untyped-def]
    spec = importlib.util.spec_from_file_location("finetuning_doc", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclass looks its module up there
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def example(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    doc = _module()
    text = doc.DOC.read_text()
    steps, tables = doc.run_example(text, tmp_path_factory.mktemp("finetuning"), in_process=True)
    return doc, text, steps, tables


def test_every_documented_output_is_what_orch_prints(example) -> None:  # type: ignore[no-untyped-def]
    doc, text, steps, tables = example
    assert len(steps) == 8 and list(tables) == ["hopper-heavy-report.html"]
    problems = doc.stale(text, steps, tables)
    assert not problems, (
        "docs/finetuning.md is stale (run `python docs/finetuning_doc.py --write`):\n"
        + "\n".join(problems)
        + "\n\nwhat the example prints now:\n"
        + "".join(f"$ {s.command}\n{s.output}" for s in steps)
        + "".join(tables.values())
    )


def test_the_refused_submits_exit_2_and_the_others_succeed(example) -> None:  # type: ignore[no-untyped-def]
    _, _, steps, _ = example
    refused = [s.command for s in steps if s.exit_code == 2]
    assert refused == ["orch submit hopper-heavy.yaml", "orch submit hopper-heavy-7.yaml"], [
        (s.command, s.exit_code, s.output) for s in steps
    ]
    assert all(s.exit_code in (0, 2) for s in steps)
    assert all(s.output.startswith("error: ") == (s.exit_code == 2) for s in steps)


def test_a_changed_output_or_table_is_caught(example) -> None:  # type: ignore[no-untyped-def]
    doc, text, steps, tables = example
    assert not doc.stale(text, steps, tables)
    status_line = "  2  ppo from=hopper-src@last     0  snapshot 3   finished"
    assert status_line in text
    edited = text.replace(status_line, status_line.replace("snapshot 3", "snapshot 4"), 1)
    assert doc.stale(edited, steps, tables) == ["stale output after: $ orch status hopper-heavy"]
    row = "| ppo from=hopper-src@last | hopper-src@last | ppo |"
    assert row in text
    edited = text.replace(row, "| ppo from=hopper-src@2 | hopper-src@2 | ppo |", 1)
    assert doc.stale(edited, steps, tables) == ["stale fine-tuning table of hopper-heavy-report.html"]


def test_only_the_table_numbers_are_compared_by_shape(example) -> None:  # type: ignore[no-untyped-def]
    doc, _, _, tables = example
    table = tables["hopper-heavy-report.html"]
    row = table.splitlines()[2].split(" | ")
    assert doc.shape(table) == doc.shape(table.replace(row[3], "12.5", 1))
    assert doc.shape(table) != doc.shape(table.replace(row[1], "hopper-src@2", 1))
    assert doc.shape("| a | b | c | 1.5 | — / 2 |") == doc.shape("| a | b | c | -3 | 1 / — |")
    assert doc.shape("| a | b | c | 1.5 | 1 / 2 |") != doc.shape("| a | b | c | 1.5 | 1 |")


def test_what_varies_is_masked(tmp_path: Path) -> None:
    doc = _module()
    printed = (
        f"results go to sqlite:///{tmp_path}/orch.db\n"
        "scheduler pid 4242 on node-7: runs to train 4, evaluations queued 0, CPUs 16\n"
        "run 1 ppo seed=0 (finished) ━━━━━━━━━━ 3/3 0:00:09 0:00:00\n"
        "run 2 ppo seed=1 (finished) ━━━━━━━━━━ 3/3 0:00:12 0:00:00\n"
        "submitted with orch 0.1.0 (commit 0123456789ab), Python 3.11.7, torch\n2.13.0+cpu on node-7\n"
        "scheduler pid 4242 on node-7, last heartbeat 12s ago\n"
        "report on x written to x-report.html (4.9 MB)\n"
    )
    assert doc.tidy(printed, tmp_path) == (
        "results go to sqlite:////home/me/ft/orch.db\n"
        "scheduler pid <pid> on <host>: runs to train 4, evaluations queued 0, CPUs <n>\n"
        "…\n"
        "scheduler pid <pid> on <host>, last heartbeat <age> ago\n"
        "report on x written to x-report.html (<size>)\n"
    )
