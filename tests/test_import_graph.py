"""The packages' import rules, over every import in the source (also those inside functions and
`TYPE_CHECKING` blocks):

    orch          (the Python API) may import orchestrator, workers and db; nothing imports it
    orchestrator  may import workers and db
    workers       may import db.store only (never the database, never the orchestrator)
    db            imports neither orchestrator nor workers

and no module imports itself through others (no import cycles). Inside orchestrator, its subsystems:

    grid          (grid files) imports no other subsystem but scheduler.slots (the dry run's slot plan)
    select        imports neither tune, scheduler, commands nor cli
    tune          imports neither commands nor cli
    scheduler     imports grid and, in registry.py alone (the hooks an experiment runs with), tune;
                  never select, report, commands or cli
    report        imports neither tune, select, scheduler, commands nor cli
    commands      are imported by cli.py and each other only
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("orch", "orchestrator", "workers", "db")
ALLOWED = {
    "orch": ("orch", "orchestrator", "workers", "db"),
    "orchestrator": ("orchestrator", "workers", "db"),
    "workers": ("workers", "db.store"),
    "db": ("db",),
}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for package in PACKAGES for p in sorted((ROOT / package).rglob("*.py"))}


def imports_of(name: str, path: Path, known: dict[str, Path]) -> set[str]:
    """The project modules `path` imports: `from a import b` counts as a.b where that is a module."""
    is_package = path.name == "__init__.py"
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_package else name.split(".")[:-1]
                base = base[: len(base) - node.level + 1]
                module = ".".join([*base, node.module] if node.module else base)
            else:
                module = node.module or ""
            targets = [
                f"{module}.{alias.name}" if f"{module}.{alias.name}" in known else module
                for alias in node.names
            ]
        for target in targets:
            while target and target not in known:
                target = target.rpartition(".")[0]
            if target and target.split(".")[0] in PACKAGES and target != name:
                found.add(target)
    return found


def graph() -> dict[str, set[str]]:
    known = modules()
    return {name: imports_of(name, path, known) for name, path in known.items()}


def allowed(importer: str, imported: str) -> bool:
    rules = ALLOWED[importer.split(".")[0]]
    return any(imported == rule or imported.startswith(rule + ".") for rule in rules)


FORBIDDEN: dict[str, tuple[str, ...]] = {
    "orchestrator.grid": ("select", "tune", "scheduler", "report", "commands", "cli"),
    "orchestrator.select": ("tune", "scheduler", "commands", "cli"),
    "orchestrator.tune": ("commands", "cli"),
    "orchestrator.scheduler": ("select", "tune", "report", "commands", "cli"),
    "orchestrator.report": ("tune", "select", "scheduler", "commands", "cli"),
}
EXCEPTIONS = {
    ("orchestrator.grid.estimate", "orchestrator.scheduler.slots"),
    ("orchestrator.scheduler.registry", "orchestrator.tune.tuner"),
}
"""(importer, imported) pairs the subsystem rules allow by name"""


def subsystem_allowed(importer: str, imported: str) -> bool:
    if (importer, imported) in EXCEPTIONS:
        return True
    if imported.startswith(("orchestrator.commands", "orchestrator.cli")) and not importer.startswith(
        ("orchestrator.commands", "orchestrator.cli")
    ):
        return False
    for owner, banned in FORBIDDEN.items():
        if importer == owner or importer.startswith(owner + "."):
            return not any(
                imported == f"orchestrator.{b}" or imported.startswith(f"orchestrator.{b}.") for b in banned
            )
    return True


def test_orchestrators_subsystems_import_only_what_they_may() -> None:
    violations = sorted(
        f"{importer} imports {imported}"
        for importer, targets in graph().items()
        if importer.startswith("orchestrator.")
        for imported in targets
        if not subsystem_allowed(importer, imported)
    )
    assert violations == []


@pytest.mark.parametrize(
    "importer, imported, ok",
    [
        ("orchestrator.grid.estimate", "orchestrator.scheduler.slots", True),
        ("orchestrator.grid.estimate", "orchestrator.commands.common", False),
        ("orchestrator.grid.spec", "orchestrator.scheduler.loop", False),
        ("orchestrator.scheduler.registry", "orchestrator.tune.tuner", True),
        ("orchestrator.scheduler.loop", "orchestrator.tune.tuner", False),
        ("orchestrator.select.jobs", "orchestrator.attached", True),
        ("orchestrator.report.page", "orchestrator.select.section", False),
        ("orchestrator.actions", "orchestrator.commands.common", False),
        ("orchestrator.commands.tune", "orchestrator.tune.spec", True),
    ],
)
def test_the_subsystem_rules_read_as_documented(importer: str, imported: str, ok: bool) -> None:
    assert subsystem_allowed(importer, imported) is ok


def test_packages_import_only_what_they_may() -> None:
    violations = sorted(
        f"{importer} imports {imported}"
        for importer, targets in graph().items()
        for imported in targets
        if not allowed(importer, imported)
    )
    assert violations == []


PENDING_CYCLES: set[str] = set()
"""Cycles still to remove (none since `TrainConfig` moved to `workers.config`; must not grow)."""


def find_cycles(edges: dict[str, set[str]]) -> list[str]:
    """Each cycle a depth-first search meets, as "a -> b -> a"."""
    cycles = []
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(edges.get(node, ())):
            if state.get(nxt) == 1:
                cycles.append(" -> ".join([*path[path.index(nxt) :], nxt]))
            elif nxt not in state:
                visit(nxt)
        path.pop()
        state[node] = 2

    for node in sorted(edges):
        if node not in state:
            visit(node)
    return cycles


def test_there_are_no_import_cycles() -> None:
    assert set(find_cycles(graph())) <= PENDING_CYCLES


@pytest.mark.parametrize(
    "importer, imported, ok",
    [
        ("workers.train", "db.store", True),
        ("workers.train", "db.models", False),
        ("workers.sampling", "orchestrator.grid.spec", False),
        ("db.models", "workers.snapshot", False),
        ("orchestrator.scheduler", "workers.train", True),
        ("orch._api", "orchestrator.actions", True),
        ("orch._api", "db.readonly", True),
        ("orchestrator.commands.status", "orch._api", False),
        ("workers.train", "orch", False),
        ("db.queries", "orch", False),
    ],
)
def test_the_rules_read_as_documented(importer: str, imported: str, ok: bool) -> None:
    assert allowed(importer, imported) is ok


def test_a_cycle_through_a_type_checking_block_is_found(tmp_path: Path) -> None:
    for name, other in (("a", "b"), ("b", "a")):
        (tmp_path / f"{name}.py").write_text(
            f"from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import workers.{other}\n"
        )
    known = {f"workers.{n}": tmp_path / f"{n}.py" for n in "ab"}
    edges = {name: imports_of(name, path, known) for name, path in known.items()}
    assert find_cycles(edges) == ["workers.a -> workers.b -> workers.a"]


def test_the_graph_sees_imports_in_functions_and_type_checking_blocks(tmp_path: Path) -> None:
    source = tmp_path / "workers" / "example.py"
    source.parent.mkdir()
    source.write_text(
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n    from db.models import Run\n"
        "def f():\n    import orchestrator.grid.spec\n"
    )
    known = {"db.models": Path(), "orchestrator.grid.spec": Path(), "workers.example": source}
    assert imports_of("workers.example", source, known) == {"db.models", "orchestrator.grid.spec"}


def test_the_api_package_is_seen_and_nothing_imports_it() -> None:
    edges = graph()
    assert "orch" in edges and "orch._api" in edges  # its modules are checked like the others
    assert {"orchestrator.actions", "orchestrator.project"} <= edges["orch._api"]
    importers = sorted(
        m
        for m, targets in edges.items()
        if not m.startswith("orch.") and m != "orch"
        for t in targets
        if t == "orch" or t.startswith("orch.")
    )
    assert importers == []
