"""docs/queries.md shows what its queries print: each is run on the documented experiment and compared."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from orchestrator.grid.spec import load_grid

SCRIPT = Path(__file__).resolve().parent.parent / "docs" / "queries_doc.py"


def _module():  # type: ignore[no-untyped-def]
    spec = importlib.util.spec_from_file_location("queries_doc", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def documented(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    doc = _module()
    url = f"sqlite:///{tmp_path_factory.mktemp('queries') / 'orch.db'}"
    doc.build(url)
    return doc, url


def test_every_documented_output_is_what_the_query_prints(documented) -> None:  # type: ignore[no-untyped-def]
    doc, url = documented
    blocks = doc.outputs(url, doc.DOC.read_text())
    assert len(blocks) >= 11  # the overview and the ten questions
    for query, shown, got in blocks:
        assert shown == got, (
            f"docs/queries.md is stale after:\n{query}\n(run `python docs/queries_doc.py --write`)"
        )


def test_the_documented_experiment_is_the_quickstart_grid_as_submitted(documented) -> None:  # type: ignore[no-untyped-def]
    doc, url = documented
    grid = load_grid(doc.GRID)
    overview = doc.as_csv(url, "SELECT key, status, iterations_done FROM runs ORDER BY id").splitlines()
    assert overview[1:] == [f"{r.key},finished,{r.total_iterations}" for r in grid.runs]


def test_a_changed_output_is_caught(documented) -> None:  # type: ignore[no-untyped-def]
    doc, url = documented
    text = doc.DOC.read_text().replace(
        "quickstart,1,ppo,0.01,0,finished", "quickstart,1,ppo,0.01,0,failed", 1
    )
    assert any(shown != got for _, shown, got in doc.outputs(url, text))
