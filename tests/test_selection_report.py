"""`orch report` shows what `orch select` found: a selection section for an experiment with validation
results, with `orch select`'s numbers; none without them."""

from __future__ import annotations

import json
import re
from pathlib import Path

from test_select import HEAVIER, HEAVY, VALIDATION, build_buffer
from typer.testing import CliRunner

from db.session import Database
from orchestrator.cli import app
from orchestrator.select.section import selection_data


def report(db: Database, tmp_path: Path) -> str:
    out = tmp_path / "r.html"
    result = CliRunner().invoke(
        app, ["report", "buf", "-o", str(out), "--db", db.url, "--bootstrap-reps", "100"]
    )
    assert result.exit_code == 0, result.output
    return out.read_text()


def test_the_section_shows_what_select_prints(db: Database, tmp_path: Path) -> None:
    build_buffer(db)
    data = selection_data(db, "buf")
    assert data is not None and [(c.validation, c.episodes) for c in data.choices] == [(VALIDATION, 2)]
    (choice,) = data.choices
    assert choice.report.targets == (HEAVY, HEAVIER)  # every other evaluated target, the source aside
    cli = CliRunner().invoke(
        app,
        [
            "select",
            "buf",
            "--validation",
            VALIDATION,
            "--targets",
            f"{HEAVY},{HEAVIER}",
            "--episodes",
            "2",
            "--json",
            "--db",
            db.url,
        ],
    )
    assert json.loads(cli.stdout)["configurations"] == choice.report.to_dict()["configurations"]
    page = report(db, tmp_path)
    assert "id='selection'" in page and "href='#selection'" in page
    section = page[page.index("id='selection'") : page.index("id='methods'")]
    assert f"Chosen on {VALIDATION} (2 episodes per snapshot)" in section.replace("&#x27;", "'")
    cells = re.findall(r"<td[^>]*>([^<]*)</td>", section)
    assert cells[:7] == [
        "ppo clip=0.01",
        HEAVY,
        "30: 950 (300)",
        "50: 250 (1000)",
        "50: 250 (1000)",
        "20: 1250",
        "+0.80",
    ]
    assert "Configuration chosen on validation: <b>ppo clip=0.01</b>" in section


def test_no_validation_results_no_section(db: Database, tmp_path: Path) -> None:
    build_buffer(db, validation_evaluated=False)
    assert selection_data(db, "buf") is None
    assert "id='selection'" not in report(db, tmp_path)
