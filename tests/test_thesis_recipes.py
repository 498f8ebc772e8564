"""Every thesis recipe validates through `orch submit --dry-run`, names its thesis figures/tables,
has a `-mini` twin that runs the same comparison smaller, and every mini fits the stated budget."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

from orchestrator.cli import app
from orchestrator.grid.spec import GridSpec, load_grid
from workers.config import IMPLEMENTED_ALGORITHMS

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
RECIPES = sorted(p.stem for p in CONFIGS.glob("thesis-*.yaml"))
FULL = [r for r in RECIPES if not r.endswith("-mini")]
EXPECTED = {
    "thesis-hopper-source",
    "thesis-hopper-morphology",
    "thesis-hopper-gravity",
    "thesis-humanoid-source",
    "thesis-humanoid-morphology",
    "thesis-humanoid-delivery",
    "thesis-humanoid-friction",
    "thesis-humanoid-friction-scratch",
    "thesis-humanoid-friction-continue",
    "thesis-humanoid-gravity",
}
MINI_BUDGET = 7_500_000
"""env steps (training + evaluation) a mini may take, in Hopper steps: thesis-hopper-morphology-mini's
7.3M ran in about 20 minutes on the 2-core dev box (docs/thesis.md)"""
COST = {"hopper": 1.0, "humanoid": 4.0}
"""one env step's cost in Hopper steps (a Humanoid step simulates a much larger model)"""
BUDGET_KEYS = {"num_envs", "horizon", "batch_size", "total_timesteps", "snapshot_every", "curriculum_last_t"}
"""what a mini may scale; every other key of every configuration is the full grid's"""


def grid(name: str) -> GridSpec:
    return load_grid(CONFIGS / f"{name}.yaml", available_algorithms=IMPLEMENTED_ALGORITHMS)


def methods(spec: GridSpec) -> set[str]:
    """The runs' settings but the budget; a mini starts from the mini of the full grid's source."""

    def start(config: dict[str, object]) -> object:
        init = config.get("init_from")
        if not isinstance(init, dict):
            return init
        return {**init, "experiment": str(init["experiment"]).removesuffix("-mini")}

    return {
        json.dumps(
            {
                k: start(r.config) if k == "init_from" else v
                for k, v in r.config.items()
                if k not in BUDGET_KEYS
            },
            sort_keys=True,
        )
        for r in spec.runs
    }


def test_every_thesis_experiment_has_a_full_and_a_mini_recipe() -> None:
    assert set(FULL) == EXPECTED
    assert set(RECIPES) == EXPECTED | {f"{r}-mini" for r in EXPECTED}


@pytest.mark.parametrize("name", RECIPES)
def test_recipe_validates_through_the_dry_run(name: str, tmp_path: Path) -> None:
    db = tmp_path / "orch.db"
    result = CliRunner().invoke(
        app, ["submit", str(CONFIGS / f"{name}.yaml"), "--dry-run", "--json", "--db", f"sqlite:///{db}"]
    )
    if any(r.init_from is not None for r in grid(name).runs):  # it needs its source's results first
        source = next(r.init_from.experiment for r in grid(name).runs if r.init_from is not None)
        assert result.exit_code == 2, result.output
        assert f".init_from.experiment: no experiment {source!r}" in result.stderr, result.stderr
        assert not db.exists()
        return
    assert result.exit_code == 0, result.output + result.stderr
    shown = json.loads(result.stdout)
    spec = grid(name)
    assert (shown["experiment"], shown["runs"], shown["train_timesteps"]) == (
        name,
        len(spec.runs),
        spec.train_timesteps,
    )
    assert not db.exists()  # a dry run writes nothing


@pytest.mark.parametrize("name", RECIPES)
def test_recipe_names_its_thesis_figures_and_what_a_mini_can_show(name: str) -> None:
    text = " ".join(
        line.lstrip("#").strip()
        for line in (CONFIGS / f"{name}.yaml").read_text().splitlines()
        if line.startswith("#")
    )
    assert re.search(r"(Figs?\.|Table|§)\s?5\.\d", text), "names no thesis figure, table or section"
    if name.endswith("-mini"):
        assert "CAN show" in text and "CANNOT show" in text


@pytest.mark.parametrize("name", FULL)
def test_mini_runs_the_same_comparison_smaller(name: str) -> None:
    full, mini = grid(name), grid(f"{name}-mini")
    assert mini.name == f"{name}-mini" and mini.source == full.source
    assert methods(mini) == methods(full)
    assert mini.evaluate.targets == full.evaluate.targets
    assert mini.evaluate.groups == full.evaluate.groups
    assert mini.evaluate.deterministic == full.evaluate.deterministic
    assert mini.train_timesteps < full.train_timesteps and mini.eval_timesteps < full.eval_timesteps


@pytest.mark.parametrize("name", FULL)
def test_full_recipe_is_the_thesis_s_protocol(name: str) -> None:
    spec = grid(name)
    assert (spec.evaluate.episodes, spec.evaluate.steps_per_seed) == (32, 2048)
    for run in spec.runs:
        assert (run.config["num_envs"], run.config["horizon"]) == (16, 2048)
        assert run.config["snapshot_every"] == (10 if spec.source.startswith("hopper") else 50)


@pytest.mark.parametrize("name", [r for r in RECIPES if r.endswith("-mini")])
def test_mini_fits_the_budget(name: str) -> None:
    spec = grid(name)
    cost = COST[spec.source.split("?")[0]] * (spec.train_timesteps + spec.eval_timesteps)
    assert cost <= MINI_BUDGET, f"{name}: {cost:,.0f} Hopper-step equivalents"
