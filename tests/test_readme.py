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


def _readme_install_steps() -> list[str]:
    """The README's install commands, one per `&&`-joined step, in order, as `python -m pip ...`."""
    text = (ROOT / "README.md").read_text()
    steps = []
    for block in re.findall(r"```bash\n(.*?)```", text, re.DOTALL):
        for line in block.splitlines():
            if "pip install" in line or " venv " in line or line.startswith(". "):
                steps.extend(step.strip() for step in line.split("&&"))
    return [re.sub(r"^pip ", "python -m pip ", s) for s in steps]


def _ci_steps() -> list[str]:
    """.ci/run's commands, `--quiet` and `|| exit 1` aside."""
    lines = (ROOT / ".ci" / "run").read_text().splitlines()
    out = []
    for line in lines:
        line = line.split(" || ")[0].replace(" --quiet", "").strip()
        if line and not line.startswith("#"):
            out.append(line)
    return out


def test_ci_runs_the_readmes_venv_user_and_developer_installs_in_order() -> None:
    readme = _readme_install_steps()
    assert readme[:2] == ["python -m venv .venv", ". .venv/bin/activate"]
    assert 'python -m pip install -e ".[test]"' in readme  # the developer install
    assert "python -m pip install -e ." in readme  # the user install
    ci = _ci_steps()
    positions = [ci.index(step) for step in readme]  # ValueError: a README step CI does not run
    assert positions == sorted(positions)
    assert "python -m pytest -q" in ci and "python -m pytest -q" in (ROOT / "README.md").read_text()


def test_every_command_has_a_row_in_the_readmes_command_table() -> None:
    import typer

    from orchestrator.cli import app

    group = typer.main.get_command(app)
    names = []
    for name, command in group.commands.items():  # type: ignore[attr-defined]
        subcommands = getattr(command, "commands", None)
        names += [f"{name} {sub}" for sub in subcommands] if subcommands else [name]
    table = [line for line in (ROOT / "README.md").read_text().splitlines() if line.startswith("| `orch ")]
    cells = [line.split(" | ")[0] for line in table]  # a row's first cell may name two (tag, note)
    named = [m for cell in cells for m in re.findall(r"`orch ([a-z-]+(?: [a-z-]+)?)", cell)]
    shown = {m if m.split()[0] == "db" else m.split()[0] for m in named}
    assert sorted(set(names) - shown) == []
    assert {"db upgrade", "db grant-reader"} <= shown
