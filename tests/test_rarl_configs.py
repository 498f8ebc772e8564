"""The thesis §5.3.1 grids parse, have the documented sizes, and the mini one runs the same comparison."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import pytest

from orchestrator.spec import GridSpec, load_grid
from workers.train import IMPLEMENTED_ALGORITHMS, TrainConfig

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
VARIANT_KEYS = ("algorithm", "entropy_coef", "adversary_entropy_coef", "curriculum")


def grid(name: str) -> GridSpec:
    return load_grid(CONFIGS / f"{name}.yaml", available_algorithms=IMPLEMENTED_ALGORITHMS)


def variants(spec: GridSpec) -> set[tuple[object, ...]]:
    return {tuple(r.config[k] for k in VARIANT_KEYS) for r in spec.runs}


def test_full_grid_is_the_factorial_of_section_5_3_1() -> None:
    spec = grid("thesis-hopper-morphology")
    assert Counter(r.algorithm for r in spec.runs) == {"ppo": 2, "rarl": 12, "sc-rarl": 12, "acc-rarl": 12}
    assert spec.evaluate.targets == tuple(f"hopper?torso_mass={m}" for m in range(1, 9))
    assert (spec.evaluate.episodes, spec.evaluate.steps_per_seed) == (32, 2048)
    for run in spec.runs:
        config = TrainConfig.from_dict(run.config)
        assert (config.num_envs, config.horizon, config.snapshot_every) == (16, 2048, 10)
        assert run.total_iterations == (1832 if run.algorithm == "ppo" else 916)
    # the thesis's variants that a product can hold: plain, entropy on either side, both curricula
    for structure in ("rarl", "sc-rarl", "acc-rarl"):
        for variant in [(0.0, 0.0, "none"), (0.001, 0.0, "none"), (0.0, 0.001, "none")]:
            assert (structure, *variant) in variants(spec)
        assert (structure, 0.0, 0.0, "last_t") in variants(spec)
        assert (structure, 0.0, 0.0, "ps") in variants(spec)
    assert {r.config["chi"] for r in spec.runs if r.config["curriculum"] == "ps"} == {0.3}


def test_mini_grid_runs_the_same_comparison_smaller() -> None:
    full, mini = grid("thesis-hopper-morphology"), grid("thesis-hopper-morphology-mini")
    assert variants(mini) == variants(full)
    assert mini.evaluate.targets == full.evaluate.targets
    assert mini.evaluate.groups == full.evaluate.groups
    assert mini.train_timesteps == 38 * 163_840
    assert mini.snapshots == 2 * 10 + 36 * 5
    assert mini.eval_timesteps == 6_400_000


@pytest.mark.parametrize("name", ["thesis-hopper-morphology", "thesis-hopper-morphology-mini"])
def test_ppo_runs_do_not_carry_rarl_settings(name: str) -> None:
    for run in grid(name).runs:
        if run.algorithm == "ppo":
            assert run.config["curriculum"] == "none" and run.config["adversary_entropy_coef"] == 0.0
