"""The README installs what CI installs."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _torch_install(text: str) -> list[str]:
    line = next(line for line in text.splitlines() if re.search(r"pip install .*torch==", line))
    words = line.split("&&")[0].split()
    words = words[words.index("install") + 1 :]
    return [w for w in words if w not in ("--quiet", "||", "exit", "1")]


def test_readme_and_ci_install_torch_the_same_way_from_the_cpu_index() -> None:
    readme = _torch_install((ROOT / "README.md").read_text())
    ci = _torch_install((ROOT / ".ci" / "run").read_text())
    assert readme == ci
    assert "https://download.pytorch.org/whl/cpu" in readme
    assert "--index-url" not in readme  # an extra index: where it cannot be reached, PyPI still serves
