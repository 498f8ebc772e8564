"""What an experiment was submitted with: orch's version and commit, the libraries, the host."""

from __future__ import annotations

import platform
import socket
import subprocess
from importlib import metadata
from pathlib import Path

LIBRARIES = ("torch", "mujoco", "ray")
"""installed packages whose versions change results"""


def git_commit(where: Path | None = None) -> str | None:
    """The commit of the checkout orch is imported from (``-dirty`` if it has changes); None if none."""
    where = where or Path(__file__).resolve().parent
    try:
        commit = subprocess.run(
            ["git", "-C", str(where), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10
        )
        if commit.returncode != 0:
            return None
        changes = subprocess.run(
            ["git", "-C", str(where), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    return commit.stdout.strip() + ("-dirty" if changes.stdout.strip() else "")


def _version(package: str) -> str | None:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return None


def collect() -> dict[str, str | None]:
    """The submitting side's provenance (keys: orch, commit, python, torch, mujoco, ray, host)."""
    return {
        "orch": _version("orch"),
        "commit": git_commit(),
        "python": platform.python_version(),
        **{name: _version(name) for name in LIBRARIES},
        "host": socket.gethostname(),
    }


def one_line(provenance: dict[str, str | None]) -> str:
    """``orch 0.1.0 (commit 1a2b3c4d5e6f), Python 3.11.7, torch 2.13.0, ... on host``"""
    if not provenance:
        return "provenance not recorded"
    commit = provenance.get("commit")
    parts = [
        f"orch {provenance.get('orch') or '?'}"
        + (f" (commit {commit[:12]}{'-dirty' if commit.endswith('-dirty') else ''})" if commit else "")
    ]
    parts.append(f"Python {provenance.get('python') or '?'}")
    parts += [f"{name} {provenance.get(name) or '-'}" for name in LIBRARIES]
    return ", ".join(parts) + f" on {provenance.get('host') or '?'}"
