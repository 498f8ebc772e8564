"""configs/reference-hopper.yaml is the reference run BENCHMARKS.md records: PPO and ACC-RARL at the
thesis's full Hopper scale and budget with the readings that reproduce its source-task learning, every
10th snapshot on the source and torso masses 1-8, 32 x 2048 steps."""

from __future__ import annotations

import json
from pathlib import Path

from typer.testing import CliRunner

from orchestrator.cli import app
from orchestrator.grid.spec import load_grid
from workers.config import IMPLEMENTED_ALGORITHMS

GRID = Path(__file__).resolve().parent.parent / "configs" / "reference-hopper.yaml"


def test_the_reference_grid_is_the_thesis_setting_at_full_scale() -> None:
    spec = load_grid(GRID, available_algorithms=IMPLEMENTED_ALGORITHMS)
    assert sorted(r.config["algorithm"] for r in spec.runs) == ["acc-rarl", "ppo"]
    for run in spec.runs:
        c = run.config
        assert (c["num_envs"], c["horizon"], c["batch_size"], c["epochs"]) == (16, 2048, None, 10)
        assert (c["minibatch_size"], c["reward_scale"]) == (512, 0.1)  # the minibatch in all
        assert (c["clip"], c["lr"], c["clip_schedule"], c["lr_schedule"]) == (
            0.3,
            3e-4,
            "constant",
            "constant",
        )
        assert c["total_timesteps"] == 30_000_000 and c["snapshot_every"] == 10
        assert run.total_iterations == 916  # the thesis's budget for both: 1.875M protagonist steps per env
    e = spec.evaluate
    assert (e.episodes, e.steps_per_seed, e.deterministic) == (32, 2048, True)
    assert list(e.targets) == ["hopper", *(f"hopper?torso_mass={m}" for m in range(1, 9))]


def test_the_reference_grid_validates_through_the_dry_run(
    tmp_path: Path,
) -> None:
    db = tmp_path / "orch.db"
    result = CliRunner().invoke(app, ["submit", str(GRID), "--dry-run", "--json", "--db", f"sqlite:///{db}"])
    assert result.exit_code == 0, result.output + result.stderr
    shown = json.loads(result.stdout)
    assert (shown["experiment"], shown["runs"]) == ("reference-hopper", 2)
    assert not db.exists()
