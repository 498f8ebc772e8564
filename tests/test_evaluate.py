from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import workers.evaluate
from db.store import SnapshotStore
from workers.algos.networks import GaussianPolicy, batch_invariant_forward
from workers.algos.normalizer import RunningMeanStd
from workers.envs import make
from workers.evaluate import (
    EpisodeResult,
    FastStreams,
    GymStreams,
    SnapshotToEvaluate,
    StackedPolicies,
    evaluate,
    make_streams,
)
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
    monkeypatch.setattr(workers.evaluate, "make_env", short_hopper)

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


# --- batched evaluation: many snapshots and seeds stepped together ----------------------------------


def write_policy(store_url: str, policy: GaussianPolicy, rms: RunningMeanStd) -> str:
    return write_snapshot(SnapshotStore(store_url), *policy_state(policy, rms)).uri


def scaled_policy(
    seed: int, scale: float, obs_dim: int = 11, act_dim: int = 3, hidden: tuple[int, ...] = (64, 64)
) -> tuple[GaussianPolicy, RunningMeanStd]:
    policy = GaussianPolicy(obs_dim, act_dim, hidden, generator=torch.Generator().manual_seed(seed))
    with torch.no_grad():
        policy.mean_net[-1].weight.mul_(scale)
        policy.log_std.fill_(-1.0 + 0.1 * seed)
    rms = RunningMeanStd(obs_dim)
    rms.update(np.random.default_rng(seed).normal(loc=0.1 * seed, scale=0.3 + 0.1 * seed, size=(64, obs_dim)))
    return policy, rms


def test_batched_equals_each_snapshot_and_each_seed_alone(store_url: str) -> None:
    # different weights, normalisers and behaviours (falls fast .. stands long) in one batch
    policies = [scaled_policy(seed, scale) for seed, scale in enumerate((100.0, 3.0, 30.0))]
    snaps = [SnapshotToEvaluate(100 + i, write_policy(store_url, *p)) for i, p in enumerate(policies)]

    batched = evaluate(store_url, snaps, "hopper?gravity_scale=1.5", episodes=4, steps_per_seed=300)

    assert [r.snapshot_id for r in batched] == [100, 101, 102]
    for snap, (policy, rms), result in zip(snaps, policies, batched, strict=True):
        alone = evaluate(store_url, [snap], "hopper?gravity_scale=1.5", episodes=4, steps_per_seed=300)
        assert alone == [result]
        naive = naive_evaluation(policy, rms, lambda: make("hopper?gravity_scale=1.5"), 4, 300)
        assert list(result.episodes) == naive
    assert len({r.mean_return for r in batched}) == 3


@pytest.mark.parametrize("activation", ["tanh", "relu"])
def test_stacked_means_are_each_policys_batch_invariant_forward_to_the_bit(activation: str) -> None:
    g = torch.Generator().manual_seed(3)
    policies = [GaussianPolicy(11, 3, (32, 16), activation=activation, generator=g) for _ in range(3)]
    rms = RunningMeanStd(11)
    stacked = StackedPolicies.stack([(p, rms) for p in policies])
    results = []
    for streams in (5, 5, 2, 5):  # the buffers are reused, and remade when the batch changes
        x = torch.randn(3, streams, 11, generator=g) * 3
        with torch.no_grad():
            means = stacked.mean_actions(x)
            for s, policy in enumerate(policies):
                assert torch.equal(means[s], batch_invariant_forward(policy.mean_net, x[s]))
        results.append((means, means.clone()))
    for means, copy in results:  # no result is a buffer that a later call overwrote
        assert torch.equal(means, copy)


def test_stochastic_batched_equals_each_snapshot_alone(store_url: str) -> None:
    snaps = [SnapshotToEvaluate(i, write_policy(store_url, *scaled_policy(i, 10.0))) for i in range(3)]
    batched = evaluate(store_url, snaps, "hopper", 3, 150, deterministic=False)
    for snap, result in zip(snaps, batched, strict=True):
        assert evaluate(store_url, [snap], "hopper", 3, 150, deterministic=False) == [result]


def test_snapshots_of_different_architectures_keep_their_order(store_url: str) -> None:
    small = scaled_policy(0, 50.0, hidden=(32,))
    big = scaled_policy(1, 50.0)
    snaps = [
        SnapshotToEvaluate(1, write_policy(store_url, *big)),
        SnapshotToEvaluate(2, write_policy(store_url, *small)),
        SnapshotToEvaluate(3, write_policy(store_url, *scaled_policy(2, 5.0))),
    ]
    batched = evaluate(store_url, snaps, "hopper", 2, 100)
    assert [r.snapshot_id for r in batched] == [1, 2, 3]
    assert batched == [evaluate(store_url, [s], "hopper", 2, 100)[0] for s in snaps]
    assert list(batched[1].episodes) == naive_evaluation(*small, lambda: make("hopper"), 2, 100)


def test_a_policy_for_another_env_is_refused(store_url: str) -> None:
    snap = SnapshotToEvaluate(1, write_policy(store_url, *scaled_policy(0, 1.0, obs_dim=17, act_dim=6)))
    with pytest.raises(ValueError, match="obs_dim=17"):
        evaluate(store_url, [snap], "hopper", 2, 10)


@pytest.mark.parametrize(
    "target", ["hopper", "hopper?torso_mass=6", "hopper?gravity_scale=0.5", "hopper?friction=0.5"]
)
def test_fast_streams_step_exactly_as_gymnasium(target: str) -> None:
    rng = np.random.default_rng(0)
    fast = make_streams(target, 4)
    reference = GymStreams([make(target) for _ in range(4)])
    assert isinstance(fast, FastStreams)
    seeds = [0, 1, 0, 1]  # the same seed in two streams, as for two snapshots
    fast.reset(seeds)
    reference.reset(seeds)
    assert np.array_equal(fast.obs, reference.obs)
    ends = 0
    for _ in range(600):
        actions = np.clip(rng.normal(scale=0.6, size=(4, 3)), -1.0, 1.0)
        rewards, ended = fast.step(actions)
        ref_rewards, ref_ended = reference.step(actions)
        assert np.array_equal(fast.obs, reference.obs)
        assert np.array_equal(rewards, ref_rewards)
        assert np.array_equal(ended, ref_ended)
        ends += int(ended.sum())
    assert ends > 5


def test_envs_the_fast_path_does_not_cover_step_in_gymnasium(monkeypatch: pytest.MonkeyPatch) -> None:
    assert isinstance(make_streams("hopper?torso_mass=3", 1), FastStreams)
    assert isinstance(make_streams("humanoid", 1), FastStreams)
    monkeypatch.setattr(
        workers.evaluate, "make_env", lambda name: gym.wrappers.ClipReward(make(name), -1.0, 1.0)
    )
    assert isinstance(make_streams("hopper", 1), GymStreams)


def test_humanoid_batched_equals_naive(store_url: str) -> None:
    policies = [scaled_policy(seed, 30.0, obs_dim=348, act_dim=17) for seed in range(2)]
    snaps = [SnapshotToEvaluate(i, write_policy(store_url, *p)) for i, p in enumerate(policies)]
    batched = evaluate(store_url, snaps, "humanoid?gravity_scale=1.5", episodes=2, steps_per_seed=40)
    for (policy, rms), result in zip(policies, batched, strict=True):
        naive = naive_evaluation(policy, rms, lambda: make("humanoid?gravity_scale=1.5"), 2, 40)
        assert list(result.episodes) == naive
        assert all(row.complete for row in result.episodes), "a pushed humanoid falls within 40 steps"


def test_gymnasium_streams_give_the_same_evaluation(
    store_url: str, snapshots: list[SnapshotToEvaluate], monkeypatch: pytest.MonkeyPatch
) -> None:
    fast = evaluate(store_url, snapshots, "hopper?torso_mass=2", episodes=3, steps_per_seed=150)
    monkeypatch.setattr(workers.evaluate, "fast_spec", lambda env: None)
    assert evaluate(store_url, snapshots, "hopper?torso_mass=2", episodes=3, steps_per_seed=150) == fast


def test_a_job_bigger_than_one_pass_gives_the_same_results(
    store_url: str, snapshots: list[SnapshotToEvaluate], monkeypatch: pytest.MonkeyPatch
) -> None:
    three = [*snapshots, SnapshotToEvaluate(12, write_policy(store_url, *scaled_policy(5, 20.0)))]
    one_pass = evaluate(store_url, three, "hopper", episodes=3, steps_per_seed=80)
    monkeypatch.setattr(workers.evaluate, "MAX_STREAMS", 4)  # one snapshot (3 streams) per pass
    assert evaluate(store_url, three, "hopper", episodes=3, steps_per_seed=80) == one_pass


def test_the_callers_torch_threads_are_restored(store_url: str, snapshots: list[SnapshotToEvaluate]) -> None:
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        evaluate(store_url, snapshots[:1], "hopper", episodes=1, steps_per_seed=5)
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


# --- faults: a corrupt snapshot, non-finite returns -----------------------------------------------


def corrupt(uri: str) -> None:
    path = Path(uri.removeprefix("file://"))
    data = bytearray(path.read_bytes())
    data[-1] ^= 0xFF
    path.write_bytes(bytes(data))


def test_one_corrupt_snapshot_does_not_fail_its_batch(store_url: str) -> None:
    snaps = [SnapshotToEvaluate(i, write_policy(store_url, *scaled_policy(i, 10.0))) for i in range(8)]
    corrupt(snaps[3].uri)

    results = evaluate(store_url, snaps, "hopper", episodes=2, steps_per_seed=30)

    assert [r.snapshot_id for r in results] == list(range(8))
    bad = results[3]
    assert bad.episodes == () and bad.error is not None
    assert "snapshot 3" in bad.error and snaps[3].uri[-76:-12] in bad.error and "corrupt" in bad.error
    healthy = [r for r in results if r.snapshot_id != 3]
    assert all(r.error is None and len(r.episodes) >= 2 for r in healthy)
    alone = evaluate(store_url, snaps[4:5], "hopper", episodes=2, steps_per_seed=30)
    assert alone == [results[4]], "the healthy ones are evaluated exactly as without the corrupt one"


def test_a_missing_or_malformed_snapshot_is_an_error_result(store_url: str) -> None:
    missing = SnapshotToEvaluate(1, write_policy(store_url, *scaled_policy(0, 1.0)))
    Path(missing.uri.removeprefix("file://")).unlink()
    not_a_policy = SnapshotToEvaluate(2, SnapshotStore(store_url).put_tensors({"w": torch.ones(2)}, {}).uri)
    results = evaluate(store_url, [missing, not_a_policy], "hopper", episodes=1, steps_per_seed=5)
    assert [r.snapshot_id for r in results] == [1, 2]
    assert "missing" in (results[0].error or "") and "format" in (results[1].error or "")


def test_non_finite_returns_are_data(store_url: str) -> None:
    policy, rms = scaled_policy(0, 1.0)
    with torch.no_grad():  # a diverged policy: NaN actions, NaN rewards
        policy.mean_net[-1].bias.fill_(float("nan"))
    diverged = SnapshotToEvaluate(1, write_policy(store_url, policy, rms))
    sound = SnapshotToEvaluate(2, write_policy(store_url, *scaled_policy(1, 10.0)))

    results = evaluate(store_url, [diverged, sound], "hopper", episodes=2, steps_per_seed=20)

    assert all(r.error is None and r.episodes for r in results)
    assert np.isnan(results[0].mean_return) and all(np.isnan(e.return_) for e in results[0].episodes)
    assert results[1] == evaluate(store_url, [sound], "hopper", episodes=2, steps_per_seed=20)[0]
