"""The thesis §5.3.1 grids parse, have the documented sizes, and the mini one runs the same comparison."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import pytest

from orchestrator.grid.spec import GridSpec, load_grid
from workers.config import IMPLEMENTED_ALGORITHMS, TrainConfig

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
VARIANT_KEYS = ("algorithm", "entropy_coef", "adversary_entropy_coef", "curriculum")


def grid(name: str) -> GridSpec:
    return load_grid(CONFIGS / f"{name}.yaml", available_algorithms=IMPLEMENTED_ALGORITHMS)


def variants(spec: GridSpec) -> set[tuple[object, ...]]:
    return {tuple(r.config[k] for k in VARIANT_KEYS) for r in spec.runs}


def test_full_grid_is_the_thesis_s_22_runs() -> None:
    spec = grid("thesis-hopper-morphology")
    assert Counter(r.algorithm for r in spec.runs) == {"ppo": 1, "rarl": 7, "sc-rarl": 7, "acc-rarl": 7}
    assert spec.evaluate.targets == tuple(f"hopper?torso_mass={m}" for m in range(1, 9))
    assert (spec.evaluate.episodes, spec.evaluate.steps_per_seed) == (32, 2048)
    for run in spec.runs:
        config = TrainConfig.from_dict(run.config)
        assert (config.num_envs, config.horizon, config.snapshot_every) == (16, 2048, 10)
        # equal iterations: 30M protagonist steps for every run (an RARL iteration's adversary
        # rollout comes on top), 916 iterations each
        assert run.config["total_timesteps"] == 30_000_000
        if run.algorithm != "ppo":  # an RARL-only key
            assert run.config["timesteps_counted"] == "protagonist"
        assert run.total_iterations == 916
    for structure in ("rarl", "sc-rarl", "acc-rarl"):
        seven = {
            (
                r.config["entropy_coef"],
                r.config["adversary_entropy_coef"],
                r.config["curriculum"],
                r.config["curriculum_last_t"],
                r.config["chi"],
            )
            for r in spec.runs
            if r.algorithm == structure
        }
        assert seven == {
            (0.0, 0.0, "none", 10, 0.5),
            (0.001, 0.0, "none", 10, 0.5),
            (0.0, 0.001, "none", 10, 0.5),
            (0.0, 0.0, "last_t", 10, 0.5),
            (0.0, 0.0, "last_t", 50, 0.5),
            (0.0, 0.0, "ps", 10, 0.3),
            (0.0, 0.0, "ps", 10, 0.5),
        }


def test_mini_grid_runs_the_same_comparison_smaller() -> None:
    full, mini = grid("thesis-hopper-morphology"), grid("thesis-hopper-morphology-mini")
    assert variants(mini) == variants(full)
    assert mini.evaluate.targets == full.evaluate.targets
    assert mini.evaluate.groups == full.evaluate.groups
    # equal iterations, 40 each: PPO 40 x 2048 env steps; RARL 40 x (2 x 2048)
    assert mini.train_timesteps == 81_920 + 21 * 163_840
    assert mini.snapshots == 22 * 5
    assert mini.eval_timesteps == 22 * 5 * 8 * 4 * 1000


@pytest.mark.parametrize("name", ["thesis-hopper-morphology", "thesis-hopper-morphology-mini"])
def test_ppo_runs_do_not_carry_rarl_settings(name: str) -> None:
    for run in grid(name).runs:
        if run.algorithm == "ppo":
            assert run.config["curriculum"] == "none" and run.config["adversary_entropy_coef"] == 0.0
