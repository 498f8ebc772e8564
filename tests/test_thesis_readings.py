"""The thesis's readings as training keys: the minibatch in all (`minibatch_size`), the critic's
reward scale (`reward_scale`, `reward_normalizer`), the RARL budget in protagonist steps
(`timesteps_counted`), where the adversary pushes (`adversary_body`) and the episode time limit
(`max_episode_steps`, and the env parameter of the same name)."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from orchestrator.errors import SpecError
from orchestrator.grid.spec import parse_grid
from workers.algos import ppo as ppo_module
from workers.algos.normalizer import RunningMeanStd
from workers.algos.rewards import REWARD_CLIP, RewardScaling, normalize_rewards
from workers.config import TrainConfig, adam_steps_of, minibatch_of
from workers.envs import EnvParamError, make
from workers.evaluate import evaluate
from workers.jobs import SnapshotToEvaluate
from workers.sampling import VecEnv
from workers.snapshot import SnapshotFormatError
from workers.train import Trainer

TINY = TrainConfig(num_envs=2, horizon=32, batch_size=16, epochs=2, total_timesteps=2 * 64, snapshot_every=1)
"""2 iterations of 2 envs x 32 steps"""


# --- the return normaliser, by hand -----------------------------------------------------------------


def _prior_var(returns: list[float], prior_count: float = 1e-4) -> float:
    """The variance a RunningMeanStd (count 1e-4, mean 0, var 1 before any data) holds after merging
    `returns`, written out as the statistics of the prior pseudo-samples and the data together."""
    count = prior_count + len(returns)
    mean = sum(returns) / count
    m2 = prior_count * 1.0 + prior_count * mean**2 + sum((g - mean) ** 2 for g in returns)
    return m2 / count


def test_normalized_rewards_against_values_worked_out_by_hand() -> None:
    # gamma 0.5, one env: returns 1, then 0.5 * 1 + 2 = 2.5; the episode ends, so the next is 3.
    rewards = np.array([[1.0], [2.0], [3.0]])
    dones = np.array([[False], [True], [False]])
    returns, rms = np.zeros(1), RunningMeanStd(1)
    out = normalize_rewards(rewards, dones, returns, rms, gamma=0.5)
    expected = [
        min(1.0 / math.sqrt(_prior_var([1.0]) + 1e-8), REWARD_CLIP),  # var ~2e-4: clipped to 10
        2.0 / math.sqrt(_prior_var([1.0, 2.5]) + 1e-8),
        3.0 / math.sqrt(_prior_var([1.0, 2.5, 3.0]) + 1e-8),
    ]
    assert out[:, 0] == pytest.approx(expected, rel=1e-12)
    assert out[:, 0] == pytest.approx([10.0, 2.6663, 3.5297], rel=1e-4)
    assert returns.tolist() == [3.0]  # the open episode's return carries into the next rollout
    assert rms.count == pytest.approx(3 + 1e-4)


def test_normalized_rewards_are_clipped_on_both_sides() -> None:
    # a first return of ±1 against the prior's variance of ~2e-4 is ±71 standard deviations
    for reward in (1.0, -1.0):
        rewards = np.array([[reward]])
        out = normalize_rewards(rewards, np.zeros((1, 1), bool), np.zeros(1), RunningMeanStd(1), gamma=0.99)
        assert out.tolist() == [[math.copysign(REWARD_CLIP, reward)]]


def test_the_default_scaling_passes_the_very_tensor() -> None:
    rewards = torch.rand(4, 2)
    assert RewardScaling(1.0, "none", 0.99, 2)(rewards, torch.zeros(4, 2, dtype=torch.bool)) is rewards


def test_reward_scale_multiplies_what_gae_reads_and_not_the_training_return(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    seen: list[torch.Tensor] = []
    original = ppo_module.compute_gae

    def recording(rewards: torch.Tensor, *args: object) -> object:
        seen.append(rewards.clone())
        return original(rewards, *args)

    monkeypatch.setattr(ppo_module, "compute_gae", recording)
    results = {}
    for scale in (1.0, 0.1):
        config = dataclasses.replace(TINY, reward_scale=scale, total_timesteps=64)
        with Trainer(config, f"file://{tmp_path / str(scale)}") as t:
            results[scale] = t.run_iterations(1)[-1].metrics
    plain, scaled = seen
    assert torch.equal(scaled, (plain.double() * 0.1).float())
    assert results[0.1]["train_return"] == results[1.0]["train_return"]  # the env's own rewards
    assert results[0.1]["value_loss"] != results[1.0]["value_loss"]


@pytest.mark.parametrize("algorithm, phases", [("ppo", 1), ("acc-rarl", 2)])
def test_the_return_normaliser_is_kept_in_the_snapshot_and_restored(
    algorithm: str, phases: int, tmp_path: Path
) -> None:
    store = f"file://{tmp_path}"
    config = dataclasses.replace(TINY, algorithm=algorithm, reward_normalizer="return")
    with Trainer(config, store) as t:
        first = t.run_iterations(1)[-1]
        after_one = t.algorithm.reward_scaling.rms.copy()
        # every step of every rollout (both RARL phases) merges its envs' returns
        assert after_one.count == pytest.approx(1e-4 + phases * 32 * 2)
    uri = next(s.uri for s in first.snapshots if s.role == "protagonist")
    with Trainer(config, store, resume_uri=uri) as resumed:
        rms = resumed.algorithm.reward_scaling.rms
        assert (rms.count, rms.mean, rms.var) == (after_one.count, after_one.mean, after_one.var)
        assert not resumed.algorithm.reward_scaling.returns.any()  # the envs start fresh episodes
        resumed.run_iterations(1)


def test_a_snapshot_without_the_return_normaliser_cannot_restore_one() -> None:
    with pytest.raises(SnapshotFormatError, match="reward_rms"):
        RewardScaling(1.0, "return", 0.99, 2).load_state({})
    RewardScaling(0.1, "none", 0.99, 2).load_state({})  # nothing to restore


# --- the minibatch in all ---------------------------------------------------------------------------


def test_a_minibatch_in_all_trains_exactly_as_the_same_minibatch_per_env(tmp_path: Path) -> None:
    per_env = TINY  # 16 per env x 2 envs
    in_all = dataclasses.replace(TINY, batch_size=None, minibatch_size=32)
    assert per_env.minibatch == in_all.minibatch == 32
    states = []
    for i, config in enumerate((per_env, in_all)):
        with Trainer(config, f"file://{tmp_path / str(i)}") as t:
            t.run_iterations(2)
            states.append(t.algorithm.state_tensors()[0])
    assert states[0].keys() == states[1].keys()
    assert all(torch.equal(states[0][k], states[1][k]) for k in states[0])


def test_the_minibatch_is_given_once() -> None:
    with pytest.raises(ValueError, match="give one"):
        TrainConfig(minibatch_size=512)  # batch_size keeps its default of 64 per env
    with pytest.raises(ValueError, match="give one"):
        TrainConfig(batch_size=None)
    config = TrainConfig(num_envs=16, horizon=2048, batch_size=None, minibatch_size=512)
    assert config.minibatch == 512
    assert adam_steps_of(vars(config)) == 10 * 64


GRID = """\
name: readings
source: hopper
train:
  num_envs: 16
  horizon: 2048
{extra}evaluate:
  targets: [hopper]
"""


def test_a_grid_gives_the_minibatch_in_all_or_per_env() -> None:
    (run,) = parse_grid(GRID.format(extra="  minibatch_size: 512\n"), "g.yaml").runs
    assert (run.config["batch_size"], run.config["minibatch_size"]) == (None, 512)
    assert minibatch_of(run.config) == 512
    assert run.train_config().minibatch == 512
    (per_env,) = parse_grid(GRID.format(extra="  batch_size: 32\n"), "g.yaml").runs
    assert "minibatch_size" not in per_env.config and minibatch_of(per_env.config) == 512
    assert per_env.key != run.key  # the same arithmetic, two ways of saying it: two runs
    with pytest.raises(SpecError, match=r"train\.minibatch_size.*batch_size"):
        parse_grid(GRID.format(extra="  batch_size: 64\n  minibatch_size: 512\n"), "g.yaml")
    with pytest.raises(SpecError, match=r"train\.minibatch_size.*num_envs x horizon"):
        parse_grid(GRID.format(extra="  minibatch_size: 40000\n"), "g.yaml")


def _dry_run(tmp_path: Path, grid: str) -> dict[str, object]:
    from orchestrator.cli import app

    path = tmp_path / "g.yaml"
    path.write_text(grid)
    result = CliRunner().invoke(
        app,
        ["submit", str(path), "--dry-run", "--json"],
        env={"ORCH_DB_URL": f"sqlite:///{tmp_path / 'x.db'}"},
    )
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def test_dry_run_prints_the_minibatch_and_each_role_s_env_steps(tmp_path: Path) -> None:
    grid = GRID.format(
        extra="  algorithm: [ppo, acc-rarl]\n  minibatch_size: 512\n  total_timesteps: 65536\n"
        "  timesteps_counted: protagonist\n"
    )
    doc = _dry_run(tmp_path, grid)
    assert doc["minibatches"] == [
        {"minibatch": 512, "num_envs": 16, "adam_steps_per_iteration": 640, "runs": 2}
    ]
    # PPO: 2 iterations of 32,768; ACC-RARL: 2 protagonist and 2 adversary rollouts
    assert doc["train_timesteps_protagonist"] == 4 * 32768
    assert doc["train_timesteps_adversary"] == 2 * 32768
    assert doc["train_timesteps"] == 6 * 32768


# --- the RARL budget -------------------------------------------------------------------------------


def test_a_budget_of_protagonist_steps_gives_the_thesis_s_iterations() -> None:
    thesis = dict(algorithm="acc-rarl", num_envs=16, horizon=2048, total_timesteps=30_000_000)
    assert TrainConfig(**thesis).iterations == 458  # both phases' steps counted
    assert TrainConfig(**thesis, timesteps_counted="protagonist").iterations == 916
    assert TrainConfig(**{**thesis, "algorithm": "ppo"}).iterations == 916
    (rarl,) = parse_grid(
        GRID.format(
            extra="  algorithm: acc-rarl\n  total_timesteps: 30_000_000\n  timesteps_counted: protagonist\n"
        ),
        "g.yaml",
    ).runs
    assert rarl.total_iterations == 916
    assert rarl.protagonist_timesteps == rarl.adversary_timesteps == 916 * 32768
    assert rarl.total_timesteps == 2 * 916 * 32768


def test_a_ppo_run_ignores_the_rarl_budget_key() -> None:
    runs = parse_grid(
        GRID.format(extra="  algorithm: [ppo, acc-rarl]\n  timesteps_counted: protagonist\n"), "g.yaml"
    ).runs
    by_algorithm = {r.algorithm: r.config for r in runs}
    assert "timesteps_counted" not in by_algorithm["ppo"]  # the default, left out of the key
    assert by_algorithm["acc-rarl"]["timesteps_counted"] == "protagonist"


# --- where the adversary pushes ---------------------------------------------------------------------


@pytest.mark.parametrize("body", ["torso", "foot"])
def test_the_adversary_pushes_the_body_named(body: str) -> None:
    env = make("hopper", adversary=True, adversary_body=body)
    env.reset(seed=0)
    env.step(np.array([0.0, 0.0, 0.0, 1.0, -1.0]))
    data = env.unwrapped.data
    pushed = {
        env.unwrapped.model.body(i).name
        for i in range(env.unwrapped.model.nbody)
        if data.xfrc_applied[i].any()
    }
    assert pushed == {body}
    assert data.xfrc_applied[env.unwrapped.model.body(body).id, [0, 2]].tolist() == [5.0, -5.0]


def test_the_fast_path_pushes_the_torso_as_gymnasium_does() -> None:
    kwargs = {"adversary": True, "adversary_body": "torso", "adversary_max_force": 20.0}
    fast, slow = (VecEnv("hopper", 2, seed=3, env_kwargs=kwargs, fast=f, processes=1) for f in (True, False))
    rng = np.random.default_rng(0)
    try:
        fast.reset(seed=3)
        slow.reset(seed=3)
        for _ in range(200):
            action = rng.uniform(-1, 1, (2, 5))
            a, b = fast.step(action), slow.step(action)
            assert np.array_equal(a.obs, b.obs) and np.array_equal(a.rewards, b.rewards)
    finally:
        fast.close()
        slow.close()


def test_an_unknown_body_is_refused_by_the_grid_and_by_make() -> None:
    with pytest.raises(SpecError, match=r"train\.adversary_body.*torso, thigh, leg, foot"):
        parse_grid(GRID.format(extra="  algorithm: acc-rarl\n  adversary_body: head\n"), "g.yaml")
    with pytest.raises(EnvParamError, match="adversary_body"):
        make("hopper", adversary=True, adversary_body="head")


def test_rarl_trains_with_the_torso_pushed(tmp_path: Path) -> None:
    config = dataclasses.replace(TINY, algorithm="acc-rarl", adversary_body="torso", total_timesteps=128)
    with Trainer(config, f"file://{tmp_path}") as t:
        assert t.algorithm.vec_env.single_env.adversary_body == "torso"
        (_, last) = t.run_iterations(1)
        assert {s.role for s in last.snapshots} == {"protagonist", "adversary"}


# --- the episode time limit -------------------------------------------------------------------------


def test_training_episodes_end_at_max_episode_steps(tmp_path: Path) -> None:
    config = dataclasses.replace(TINY, max_episode_steps=5, total_timesteps=64)
    with Trainer(config, f"file://{tmp_path}") as t:
        metrics = t.run_iterations(1)[-1].metrics
    assert metrics["train_length"] <= 5
    assert metrics["train_episodes"] >= 2 * 32 // 5


def test_a_target_s_time_limit_ends_evaluation_episodes(tmp_path: Path) -> None:
    store = f"file://{tmp_path}"
    with Trainer(dataclasses.replace(TINY, total_timesteps=64), store) as t:
        uri = t.run_iterations(1)[-1].snapshots[0].uri
    capped, plain = (
        evaluate(store, [SnapshotToEvaluate(1, uri)], target, episodes=2, steps_per_seed=30)[0]
        for target in ("hopper?max_episode_steps=7", "hopper")
    )
    assert capped.mean_length <= 7 < plain.mean_length


def test_the_time_limit_is_given_once() -> None:
    with pytest.raises(SpecError, match=r"train\.max_episode_steps.*time limit of its own"):
        parse_grid(
            GRID.format(extra="  max_episode_steps: 2048\n").replace(
                "source: hopper", "source: hopper?max_episode_steps=1000"
            ),
            "g.yaml",
        )
    with pytest.raises(EnvParamError, match="whole number"):
        make("hopper?max_episode_steps=2.5")
    with pytest.raises(EnvParamError, match="time limit of its own"):
        make("hopper?max_episode_steps=9", max_episode_steps=10)
    assert make("hopper", max_episode_steps=2048).spec.max_episode_steps == 2048
