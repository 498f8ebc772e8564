from __future__ import annotations

from pathlib import Path

import pytest

from orchestrator.errors import SpecError
from orchestrator.tune.spec import CategoricalParam, FloatParam, IntParam, load_tune, parse_tune

TUNE = """
name: t
source: hopper
train:
  algorithm: ppo
  num_envs: 2
  horizon: 64
  total_timesteps: 1000
  snapshot_every: 2
search:
  clip: {type: float, low: 0.01, high: 0.3, log: true}
  batch_size: {type: int, low: 16, high: 64, step: 16}
  lr: {low: 1.0e-4, high: 1.0e-3}
  entropy_coef: [0.0, 0.001]
validation:
  - {env: hopper, torso_mass: 5}
targets:
  - {env: hopper, torso_mass: [7, 8]}
objective: {metric: best_snapshot, episodes: 2, steps_per_seed: 100}
evaluate: {episodes: 8, steps_per_seed: 200}
n_trials: 6
parallel: 2
sampler: {type: tpe, seed: 3}
pruner: {type: median, n_startup_trials: 1}
"""


def test_a_tune_file_parses_into_fixed_keys_a_search_space_and_targets() -> None:
    spec = parse_tune(TUNE, "t.yaml")
    assert spec.fixed["num_envs"] == 2 and spec.fixed["source"] == "hopper"
    by_name = {p.name: p for p in spec.search}
    assert by_name["clip"] == FloatParam("clip", 0.01, 0.3, log=True)
    assert by_name["batch_size"] == IntParam("batch_size", 16, 64, step=16)
    assert by_name["lr"] == FloatParam("lr", 1e-4, 1e-3)
    assert by_name["entropy_coef"] == CategoricalParam("entropy_coef", (0.0, 0.001))
    assert spec.validation == ("hopper?torso_mass=5",)
    assert spec.targets == ("hopper?torso_mass=7", "hopper?torso_mass=8")
    assert spec.evaluate.targets == spec.targets and spec.evaluate.episodes == 8
    assert (spec.objective.metric, spec.objective.episodes, spec.objective.steps_per_seed) == (
        "best_snapshot",
        2,
        100,
    )
    assert (spec.n_trials, spec.parallel, spec.sampler, spec.sampler_seed) == (6, 2, "tpe", 3)
    assert (spec.pruner, spec.pruner_startup_trials) == ("median", 1)


def test_defaults_are_tpe_seeded_and_the_median_pruner() -> None:
    text = TUNE.replace("sampler: {type: tpe, seed: 3}\n", "").replace(
        "pruner: {type: median, n_startup_trials: 1}\n", ""
    )
    spec = parse_tune(text, "t.yaml")
    assert (spec.sampler, spec.sampler_seed, spec.pruner) == ("tpe", 0, "median")


def test_a_trial_config_resets_rarl_keys_for_ppo() -> None:
    spec = parse_tune(TUNE, "t.yaml")
    config = spec.trial_config({"clip": 0.05, "batch_size": 32, "lr": 3e-4, "entropy_coef": 0.0, "chi": 0.1})
    assert config["clip"] == 0.05 and config["batch_size"] == 32 and config["chi"] == 0.5


def test_rarl_keys_and_algorithms_can_be_searched() -> None:
    text = TUNE.replace(
        "  entropy_coef: [0.0, 0.001]\n", "  algorithm: [ppo, rarl]\n  chi: {low: 0.1, high: 0.9}\n"
    )
    text = text.replace("  algorithm: ppo\n", "")
    spec = parse_tune(text, "t.yaml")
    assert {p.name for p in spec.search} == {"clip", "batch_size", "lr", "algorithm", "chi"}


@pytest.mark.parametrize(
    ("old", "new", "key"),
    [
        ("low: 0.01, high: 0.3, log: true", "low: 0.3, high: 0.01", "search.clip"),  # low > high
        ("low: 0.01, high: 0.3, log: true", "low: 0.1, high: 0.1", "search.clip"),  # empty range
        ("low: 1.0e-4, high: 1.0e-3", "low: 0, high: 1.0e-3, log: true", "search.lr.low"),  # log, low <= 0
        ("  lr: {low", "  learning_rate: {low", "search.learning_rate"),  # unknown key
        ("  num_envs: 2\n", "  num_envs: 2\n  colour: red\n", "train.colour"),
        (
            "{env: hopper, torso_mass: 5}",
            "{env: hopper, torso_size: 5}",
            "validation[0]",
        ),  # unknown parameter
        ("{env: hopper, torso_mass: 5}", "nowhere", "validation[0]"),  # unknown target env
        ("{env: hopper, torso_mass: 5}", "{env: hopper, torso_mass: 7}", "validation[0]"),  # held out too
        ("n_trials: 6", "n_trials: 0", "n_trials"),
        ("n_trials: 6", "n_trials: -2", "n_trials"),
        ("n_trials: 6\n", "", "n_trials"),
        ("parallel: 2", "parallel: 0", "parallel"),
        ("low: 0.01, high: 0.3, log: true", "low: 0.01, high: 1.5", "search.clip.high"),  # outside the key
        (
            "type: int, low: 16, high: 64, step: 16",
            "type: float, low: 16, high: 64",
            "search.batch_size.type",
        ),
        ("type: int, low: 16, high: 64, step: 16", "type: int, low: 16, high: 128", "search.batch_size"),
        ("[0.0, 0.001]", "[]", "search.entropy_coef.choices"),
        ("metric: best_snapshot", "metric: threshold_area", "objective.threshold"),
        ("metric: best_snapshot", "metric: sharpe", "objective.metric"),
        ("type: tpe", "type: annealing", "sampler.type"),
        ("type: median", "type: patient", "pruner.type"),
        ("  num_envs: 2\n", "  num_envs: 2\n  clip: 0.2\n", "search.clip"),  # in train and search
        ("  num_envs: 2\n", "  num_envs: [2, 4]\n", "train.num_envs"),  # no axes
        ("  algorithm: ppo\n", "  algorithm: trpo\n", "train.algorithm"),
    ],
)
def test_bad_tune_files_name_the_file_and_the_key(tmp_path: Path, old: str, new: str, key: str) -> None:
    assert old in TUNE
    path = tmp_path / "bad.yaml"
    path.write_text(TUNE.replace(old, new, 1))
    with pytest.raises(SpecError) as info:
        load_tune(path)
    assert info.value.path == str(path)
    assert info.value.key == key, str(info.value)
    assert str(info.value).startswith(f"{path}: {key}: ")


def test_an_unimplemented_algorithm_is_refused_when_the_caller_says_what_is_available() -> None:
    text = TUNE.replace("  entropy_coef: [0.0, 0.001]\n", "  algorithm: [ppo, acc-rarl]\n").replace(
        "  algorithm: ppo\n", ""
    )
    with pytest.raises(SpecError) as info:
        parse_tune(text, "t.yaml", available_algorithms=("ppo",))
    assert info.value.key == "search.algorithm"


@pytest.mark.parametrize("name", ["tune-quickstart.yaml", "tune-hopper-heavy.yaml"])
def test_the_shipped_tune_files_are_valid(name: str) -> None:
    spec = load_tune(Path(__file__).parent.parent / "configs" / name)
    assert spec.search and spec.validation and spec.targets
    assert not set(spec.validation) & set(spec.targets)
