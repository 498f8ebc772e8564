from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import workers.sampling
from db.store import SnapshotStore
from workers.algos.networks import GaussianPolicy
from workers.algos.normalizer import RunningMeanStd
from workers.envs import make
from workers.evaluate import EpisodeResult, SnapshotToEvaluate, evaluate
from workers.snapshot import policy_state, write_snapshot


def lively_policy(seed: int) -> tuple[GaussianPolicy, RunningMeanStd]:
    """A random policy with large actions (a fresh one barely moves), and a non-trivial normaliser."""
    policy = GaussianPolicy(11, 3, generator=torch.Generator().manual_seed(seed))
    with torch.no_grad():
        policy.mean_net[-1].weight.mul_(100.0)
    rms = RunningMeanStd(11)
    rms.update(np.random.default_rng(seed).normal(scale=0.5, size=(64, 11)))
    return policy, rms


@pytest.fixture
def store_url(tmp_path: Path) -> str:
    return f"file://{tmp_path / 'store'}"


@pytest.fixture
def snapshots(store_url: str) -> list[SnapshotToEvaluate]:
    store = SnapshotStore(store_url)
    return [
        SnapshotToEvaluate(
            snapshot_id=10 + seed, uri=write_snapshot(store, *policy_state(*lively_policy(seed))).uri
        )
        for seed in range(2)
    ]


def naive_evaluation(
    policy: GaussianPolicy,
    rms: RunningMeanStd,
    make_env: Callable[[], gym.Env],
    episodes: int,
    steps_per_seed: int,
) -> list[EpisodeResult]:
    """One env at a time, one observation at a time."""
    rows = []
    for seed in range(episodes):
        env = make_env()
        obs, _ = env.reset(seed=seed)
        stream: list[EpisodeResult] = []
        episode_return, length = 0.0, 0
        for _ in range(steps_per_seed):
            normalized = torch.from_numpy(rms.normalize(obs[None]).astype(np.float32))
            with torch.no_grad():
                action = policy.mean_action(normalized, batch_invariant=True)[0].numpy().astype(np.float64)
            low, high = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
            obs, reward, terminated, truncated, _ = env.step(np.clip(action, low, high))
            episode_return += reward
            length += 1
            if terminated or truncated:
                stream.append(EpisodeResult(seed, len(stream), episode_return, length, complete=True))
                episode_return, length = 0.0, 0
                obs, _ = env.reset()
        if not stream:
            stream.append(EpisodeResult(seed, 0, episode_return, length, complete=False))
        rows.extend(stream)
        env.close()
    return rows


@pytest.mark.parametrize("target", ["hopper", "hopper?torso_mass=6"])
def test_equals_naive_one_env_at_a_time_evaluation(
    store_url: str, snapshots: list[SnapshotToEvaluate], target: str
) -> None:
    results = evaluate(store_url, snapshots, target, episodes=3, steps_per_seed=120)

    assert [r.snapshot_id for r in results] == [10, 11]
    for seed, result in zip(range(2), results, strict=True):
        policy, rms = lively_policy(seed)
        expected = naive_evaluation(policy, rms, lambda: make(target), episodes=3, steps_per_seed=120)
        assert result.target == target
        assert list(result.episodes) == expected
        assert all(row.complete for row in result.episodes), "a lively hopper falls within 120 steps"
        returns = [row.return_ for row in expected]
        assert result.mean_return == pytest.approx(np.mean(returns), rel=1e-12)
        assert result.std_return == pytest.approx(np.std(returns), rel=1e-12)
        assert result.mean_length == pytest.approx(np.mean([row.length for row in expected]), rel=1e-12)


def short_hopper(name: str, **kwargs: object) -> gym.Env:
    return gym.make("Hopper-v5", max_episode_steps=5)


def test_episodes_end_at_the_time_limit_and_the_cut_one_is_dropped(
    store_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    # A fresh policy's actions are tiny: the hopper stands until the 5-step limit, twice in 12 steps.
    store = SnapshotStore(store_url)
    policy, rms = GaussianPolicy(11, 3), RunningMeanStd(11)
    uri = write_snapshot(store, *policy_state(policy, rms)).uri
    monkeypatch.setattr(workers.sampling, "make_env", short_hopper)

    (result,) = evaluate(store_url, [SnapshotToEvaluate(1, uri)], "hopper", episodes=2, steps_per_seed=12)

    assert [(r.seed, r.episode, r.length, r.complete) for r in result.episodes] == [
        (0, 0, 5, True),
        (0, 1, 5, True),
        (1, 0, 5, True),
        (1, 1, 5, True),
    ]
    expected = naive_evaluation(policy, rms, lambda: short_hopper("hopper"), episodes=2, steps_per_seed=12)
    assert list(result.episodes) == expected


def test_a_stream_without_a_finished_episode_keeps_its_cut_episode(
    store_url: str, snapshots: list[SnapshotToEvaluate]
) -> None:
    (result,) = evaluate(store_url, snapshots[:1], "hopper", episodes=3, steps_per_seed=4)
    assert [(r.seed, r.episode, r.length, r.complete) for r in result.episodes] == [
        (0, 0, 4, False),
        (1, 0, 4, False),
        (2, 0, 4, False),
    ]
    assert result.mean_length == 4.0


def test_deterministic_and_seeds_differ(store_url: str, snapshots: list[SnapshotToEvaluate]) -> None:
    first = evaluate(store_url, snapshots, "hopper", episodes=3, steps_per_seed=60)
    second = evaluate(store_url, snapshots[::-1], "hopper", episodes=3, steps_per_seed=60)
    assert first == second[::-1], "a snapshot's result does not depend on what was evaluated before"
    first_episodes = {row.seed: row.return_ for row in first[0].episodes if row.episode == 0}
    assert len(set(first_episodes.values())) == 3


def test_stochastic_evaluation_is_reproducible(store_url: str, snapshots: list[SnapshotToEvaluate]) -> None:
    stochastic = evaluate(store_url, snapshots[:1], "hopper", 2, 60, deterministic=False)
    assert stochastic == evaluate(store_url, snapshots[:1], "hopper", 2, 60, deterministic=False)
    assert stochastic != evaluate(store_url, snapshots[:1], "hopper", 2, 60, deterministic=True)


def test_rejects_empty_budgets(store_url: str, snapshots: list[SnapshotToEvaluate]) -> None:
    with pytest.raises(ValueError, match="episodes"):
        evaluate(store_url, snapshots, "hopper", episodes=0, steps_per_seed=10)
