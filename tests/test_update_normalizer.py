"""`update_normalizer`: which observation statistics a PPO update normalises its batch with, and how a
key added after runs were recorded leaves their identities alone."""

import dataclasses
import json
from pathlib import Path
from typing import Any

import pytest

from orchestrator.grid.labels import configuration_labels
from orchestrator.grid.spec import parse_grid
from workers.algos import ppo, rarl
from workers.algos.normalizer import RunningMeanStd
from workers.config import ADDED_KEYS, TrainConfig, with_added_defaults, without_added_defaults
from workers.train import Trainer

GRID = """\
name: pin
source: hopper
train:
  seed: 3
  algorithm: [ppo, acc-rarl]
{extra}evaluate:
  targets: [hopper]
"""

KEYS_BEFORE_UPDATE_NORMALIZER = {"ppo": "536dee1b3de5a1f4", "acc-rarl": "5a91fc3d0ab6ebc7"}
"""the run keys this grid had before `update_normalizer` existed"""


def _keys(extra: str = "") -> dict[str, str]:
    grid = parse_grid(GRID.format(extra=extra), "g.yaml")
    return {r.config["algorithm"]: r.key for r in grid.runs}


def test_a_grid_keeps_the_run_keys_it_had_before_the_key_existed() -> None:
    assert _keys() == KEYS_BEFORE_UPDATE_NORMALIZER
    assert _keys("  update_normalizer: updated\n") == KEYS_BEFORE_UPDATE_NORMALIZER


def test_the_collected_normalizer_is_another_run() -> None:
    grid = parse_grid(GRID.format(extra="  update_normalizer: collected\n"), "g.yaml")
    assert {r.config["update_normalizer"] for r in grid.runs} == {"collected"}
    assert not set(_keys("  update_normalizer: collected\n").values()) & set(
        KEYS_BEFORE_UPDATE_NORMALIZER.values()
    )


def test_a_config_without_the_added_keys_reads_as_their_defaults() -> None:
    assert set(ADDED_KEYS) <= {f.name for f in dataclasses.fields(TrainConfig)}
    config = without_added_defaults(dataclasses.asdict(TrainConfig()))
    assert not set(ADDED_KEYS) & set(config)
    assert TrainConfig.from_dict(config) == TrainConfig()
    assert with_added_defaults(config) == dataclasses.asdict(TrainConfig())
    assert with_added_defaults({"update_normalizer": "collected"})["update_normalizer"] == "collected"


def test_labels_name_the_collected_normalizer_and_leave_out_the_default() -> None:
    before = without_added_defaults(dataclasses.asdict(TrainConfig()))
    collected = {**before, "update_normalizer": "collected"}
    assert configuration_labels([before, collected]) == ["ppo", "ppo update_normalizer=collected"]


TINY = TrainConfig(num_envs=2, horizon=16, batch_size=8, epochs=1, total_timesteps=32, snapshot_every=1)
ROLLOUT_COUNT = 2 * 16


def _counts_batched_with(monkeypatch: pytest.MonkeyPatch, module: Any, name: str) -> list[float]:
    """Wrap `module.name` (a batch builder taking the normaliser fifth) to record the normaliser's count."""
    counts: list[float] = []
    original = getattr(module, name)

    def recording(*args: Any) -> Any:
        rms: RunningMeanStd = args[4]
        counts.append(rms.count)
        return original(*args)

    monkeypatch.setattr(module, name, recording)
    return counts


@pytest.mark.parametrize(("choice", "rollouts_in_count"), [("updated", 1), ("collected", 0)])
def test_ppo_batches_with_the_statistics_the_choice_names(
    choice: str, rollouts_in_count: int, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    counts = _counts_batched_with(monkeypatch, ppo, "make_ppo_batch")
    config = dataclasses.replace(TINY, update_normalizer=choice)
    with Trainer(config, f"file://{tmp_path}") as trainer:
        trainer.run_iterations(1)
        assert trainer.algorithm.obs_rms.count == pytest.approx(1e-4 + ROLLOUT_COUNT)
    assert counts == [pytest.approx(1e-4 + rollouts_in_count * ROLLOUT_COUNT)]


@pytest.mark.parametrize(("choice", "rollouts_in_count"), [("updated", (1, 2)), ("collected", (0, 1))])
def test_rarl_batches_with_the_statistics_the_choice_names(
    choice: str, rollouts_in_count: tuple[int, int], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    counts = _counts_batched_with(monkeypatch, rarl, "make_batch")
    config = dataclasses.replace(TINY, algorithm="acc-rarl", total_timesteps=64, update_normalizer=choice)
    with Trainer(config, f"file://{tmp_path}") as trainer:
        trainer.run_iterations(1)
    assert counts == [pytest.approx(1e-4 + n * ROLLOUT_COUNT) for n in rollouts_in_count]


def test_the_choice_changes_training_and_is_deterministic(tmp_path: Path) -> None:
    def policy_after(choice: str, where: str) -> dict[str, Any]:
        config = dataclasses.replace(TINY, update_normalizer=choice)
        with Trainer(config, f"file://{tmp_path / where}") as trainer:
            trainer.run_iterations(1)
            return {k: v.clone() for k, v in trainer.algorithm.policy.state_dict().items()}

    updated, collected, again = (
        policy_after("updated", "a"),
        policy_after("collected", "b"),
        policy_after("collected", "c"),
    )
    assert all((collected[k] == again[k]).all() for k in collected)
    assert any((updated[k] != collected[k]).any() for k in updated)


def test_a_snapshot_from_before_the_key_resumes(tmp_path: Path) -> None:
    store = f"file://{tmp_path}"
    config = dataclasses.replace(TINY, total_timesteps=64)
    with Trainer(config, store) as trainer:
        result = trainer.run_iterations(1)[-1]
    uri = result.snapshots[0].uri
    from db.store import SnapshotStore

    tensors, metadata = SnapshotStore(store).get_tensors(uri)
    saved = json.loads(metadata["config"])
    del saved["update_normalizer"]
    old = SnapshotStore(store).put_tensors(tensors, metadata | {"config": json.dumps(saved)})
    with Trainer(config, store, resume_uri=old.uri) as resumed:
        assert resumed.iteration == 1
    with pytest.raises(ValueError, match="update_normalizer"):
        Trainer(dataclasses.replace(config, update_normalizer="collected"), store, resume_uri=old.uri)


def test_added_runs_and_trials_resolve_as_the_grid_does() -> None:
    from orchestrator.grid.additions import resolve_run

    plain = resolve_run({"clip": 0.1}, "hopper")
    assert "update_normalizer" not in plain.config
    assert resolve_run({"clip": 0.1, "update_normalizer": "updated"}, "hopper").key == plain.key
    collected = resolve_run({"clip": 0.1, "update_normalizer": "collected"}, "hopper")
    assert collected.key != plain.key and collected.config["update_normalizer"] == "collected"

    from orchestrator.tune.spec import parse_tune

    spec = parse_tune(TUNE, "t.yaml")
    assert {p.name for p in spec.search} == {"clip", "update_normalizer"}
    assert "update_normalizer" not in spec.trial_config({"clip": 0.05})
    assert (
        spec.trial_config({"clip": 0.05, "update_normalizer": "collected"})["update_normalizer"]
        == "collected"
    )


TUNE = """
name: t
source: hopper
train: {num_envs: 2, horizon: 64, total_timesteps: 1000, snapshot_every: 2}
search:
  clip: {type: float, low: 0.01, high: 0.3, log: true}
  update_normalizer: [updated, collected]
validation: [{env: hopper, torso_mass: 5}]
targets: [{env: hopper, torso_mass: 7}]
objective: {metric: best_snapshot, episodes: 2, steps_per_seed: 100}
evaluate: {episodes: 8, steps_per_seed: 200}
n_trials: 2
"""
