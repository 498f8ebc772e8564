"""Files commands write for the user (render's videos, report's page) are written whole or not at all:
on a full disk, or a path that cannot be a file, one line and an exit code, and nothing left behind.

A full disk is simulated with the process's file-size limit (RLIMIT_FSIZE), which child processes
inherit: a write past it fails with EFBIG as one past a full disk fails with ENOSPC."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from db.session import Database
from db.store import SnapshotStore
from orchestrator.cli import app
from orchestrator.errors import BadInputError
from orchestrator.files import WriteError, write_whole
from tests.factories import no_room_past
from tests.test_render import hopper_snapshot, record_snapshot


def _left_in(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir())


@pytest.mark.parametrize("suffix", [".gif", ".mp4"])
def test_a_video_that_does_not_fit_is_not_written(
    suffix: str, db: Database, store: SnapshotStore, tmp_path: Path
) -> None:
    record_snapshot(db, hopper_snapshot(store))
    videos = tmp_path / "videos"
    videos.mkdir()
    out = videos / f"hop{suffix}"
    args = [
        "render",
        "tiny",
        "--run",
        "1",
        "-o",
        str(out),
        "--steps",
        "60",
        "--db",
        db.url,
        "--store",
        store.url,
    ]
    with no_room_past(20_000):
        result = CliRunner().invoke(app, args)
    assert result.exit_code == 1, result.output
    assert f"cannot write {out}" in result.stderr and "Traceback" not in result.output
    assert len(result.stderr.strip().splitlines()) <= 2  # the line and its hint
    assert _left_in(videos) == []  # neither the video nor a partial file
    again = CliRunner().invoke(app, args)  # with room it is written
    assert again.exit_code == 0, again.output
    assert _left_in(videos) == [out.name]


def test_a_video_path_that_is_a_directory_is_bad_input(
    db: Database, store: SnapshotStore, tmp_path: Path
) -> None:
    record_snapshot(db, hopper_snapshot(store))
    folder = tmp_path / "clip.mp4"
    folder.mkdir()
    result = CliRunner().invoke(app, ["render", "tiny", "--run", "1", "-o", str(folder), "--db", db.url])
    assert result.exit_code == 2 and "is a directory" in result.stderr and "Traceback" not in result.output


def test_a_page_that_does_not_fit_leaves_nothing(tmp_path: Path) -> None:
    page = tmp_path / "report.html"
    page.write_bytes(b"the old report")
    with no_room_past(1000), pytest.raises(WriteError, match="cannot write"):
        write_whole(page, b"x" * 5000)
    assert _left_in(tmp_path) == ["report.html"] and page.read_bytes() == b"the old report"
    write_whole(page, b"x" * 5000)
    assert page.read_bytes() == b"x" * 5000
    with pytest.raises(BadInputError, match="is a directory"):
        write_whole(tmp_path, b"")
