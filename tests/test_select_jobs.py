"""`orch select`'s evaluations done by the real scheduler loop (in-process backend, real snapshots)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sqlalchemy import text

from db.session import Database
from orchestrator.experiments import record_grid
from orchestrator.grid.spec import EvaluateSpec, load_grid
from orchestrator.scheduler import Scheduler
from orchestrator.scheduler.inprocess import InProcessBackend
from orchestrator.select.jobs import Budgets, buffers, ensure_evaluations
from orchestrator.select.numbers import build_selection
from orchestrator.settings import Settings

GRID = """
name: buf
source: hopper
train: {algorithm: ppo, seed: 0, num_envs: 2, horizon: 32, batch_size: 32, epochs: 1, total_timesteps: 192,
        snapshot_every: 1}
evaluate: {episodes: 2, steps_per_seed: 10, targets: [hopper, {env: hopper, torso_mass: 6}]}
"""
VALIDATION, HEAVY, HEAVIER = "hopper?torso_mass=5", "hopper?torso_mass=6", "hopper?torso_mass=7"


class Quiet:
    def __getattr__(self, name: str) -> Any:
        return lambda *args, **kwargs: None


def rows(db: Database, sql: str) -> list[Any]:
    with db.session() as s:
        return list(s.execute(text(sql)).all())


def test_validation_and_held_out_evaluations_are_asked_for_once_and_done(workdir: Path) -> None:
    settings = Settings.resolve()
    db = Database(settings.db_url)
    (workdir / "grid.yaml").write_text(GRID)
    record_grid(db, load_grid(workdir / "grid.yaml"))
    assert Scheduler(db, settings, "buf", display=Quiet(), backend=InProcessBackend()).run() == "finished"
    protocol_rows = rows(db, "SELECT count(*) FROM buffer_results")[0][0]
    assert protocol_rows == 3 * 2

    budgets = Budgets.of(EvaluateSpec(episodes=2, steps_per_seed=10).protocol, episodes=1)
    asked = ensure_evaluations(
        db, settings, "buf", (VALIDATION,), (HEAVY, HEAVIER), budgets, quiet=True, backend=InProcessBackend()
    )
    # three snapshots on the validation target; on the held-out ones only where the experiment has none
    assert asked == 3 + 3
    assert rows(
        db,
        "SELECT purpose, target, budget_episodes, episodes, count(*) FROM validation_results "
        "GROUP BY purpose, target ORDER BY purpose",
    ) == [
        ("heldout", HEAVIER, 2, 2, 3),
        ("validation", VALIDATION, 1, 1, 3),
    ]
    assert rows(db, "SELECT count(*) FROM buffer_results")[0][0] == protocol_rows  # the protocol's own
    again = ensure_evaluations(
        db, settings, "buf", (VALIDATION,), (HEAVY, HEAVIER), budgets, quiet=True, backend=InProcessBackend()
    )
    assert again == 0

    full, val = buffers(db, "buf", (VALIDATION,), (HEAVY, HEAVIER), budgets)
    report = build_selection(full, val, (VALIDATION,), (HEAVY, HEAVIER))
    assert report.source_from == "evaluation"
    assert len({r.label for r in report.configurations}) == 1
    assert {r.target for r in report.configurations} == {HEAVY, HEAVIER, "mean"}
    for row in report.configurations:
        assert set(row.picks.picks) == {"validation", "last", "source", "oracle"}
        assert row.picks.picks["oracle"].regret == 0.0
        assert all(p.regret >= 0 for p in row.picks.picks.values())
    db.dispose()
