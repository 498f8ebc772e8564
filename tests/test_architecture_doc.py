"""docs/architecture.md is a map of the code: under each package's heading every module it names
exists, and every module and subpackage of that package is named."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "architecture.md"
PACKAGES = ("orch", "orchestrator", "workers", "db")
LEFT_OUT = {"__init__.py"}
"""what a map need not name (a package's `__init__.py` is named where it holds something)"""


def sections() -> dict[str, str]:
    """Package name -> the text under its `## \\`package\\`` heading."""
    text = DOC.read_text()
    parts = re.split(r"^## ", text, flags=re.MULTILINE)
    out = {}
    for part in parts[1:]:
        heading, _, body = part.partition("\n")
        m = re.match(r"`(\w+)`", heading)
        if m and m.group(1) in PACKAGES:
            out[m.group(1)] = body
    return out


def named(body: str) -> set[str]:
    """The module files (`x.py`) and folders (`x/`) a section names in backticks."""
    return set(re.findall(r"`([\w/]+\.py|\w+/)`", body))


def modules(package: str) -> list[Path]:
    """Every module of `package` (its subpackages' too, migrations' revisions aside)."""
    root = ROOT / package
    return sorted(
        p
        for p in root.rglob("*.py")
        if "__pycache__" not in p.parts and "versions" not in p.relative_to(root).parts
    )


def test_every_package_has_its_section() -> None:
    assert set(sections()) == set(PACKAGES)


@pytest.mark.parametrize("package", PACKAGES)
def test_every_module_the_map_names_exists(package: str) -> None:
    root = ROOT / package
    for name in named(sections()[package]):
        if name.endswith("/"):
            assert any(p.is_dir() and p.name == name[:-1] for p in root.rglob("*")), f"{package}: no {name}"
        else:
            assert list(root.rglob(Path(name).name)), f"{package}: no module {name} (the map names it)"


@pytest.mark.parametrize("package", PACKAGES)
def test_every_module_and_subpackage_is_on_the_map(package: str) -> None:
    root = ROOT / package
    shown = {Path(n).name if n.endswith(".py") else n for n in named(sections()[package])}
    missing = []
    for module in modules(package):
        relative = module.relative_to(root)
        folders = {f"{part}/" for part in relative.parts[:-1]}
        if module.name not in LEFT_OUT and module.name not in shown:
            missing.append(str(relative))
        missing.extend(f"{f} (folder of {relative})" for f in folders - shown)
    assert not missing, f"docs/architecture.md does not name {package}'s {sorted(set(missing))}"
