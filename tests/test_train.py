"""The training pipeline: vectorised sampling, PPO's collect and update, the Trainer and resuming."""

import dataclasses
import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import workers.sampling
from db.store import SnapshotStore
from workers.algos.common import schedule_multiplier
from workers.algos.ppo import (
    PPOBatch,
    collect_rollout,
    make_ppo_batch,
    ppo_update,
)
from workers.algos.update import UpdateSettings
from workers.config import TrainConfig
from workers.envs import make
from workers.jobs import IterationResult
from workers.sampling import VecEnv
from workers.snapshot import load_policy
from workers.train import Trainer, train

TINY = TrainConfig(num_envs=2, horizon=64, total_timesteps=2 * 128, snapshot_every=1)
"""2 iterations of 2 envs x 64 steps; a minibatch (64 per env) is the whole batch."""

METRIC_KEYS = {
    "train_return",
    "train_length",
    "policy_loss",
    "value_loss",
    "entropy",
    "approx_kl",
    "clip_fraction",
    "clip",
    "lr",
    "steps_per_s",
    "rollout_s",
    "update_s",
}


@pytest.fixture
def store_url(tmp_path: Path) -> str:
    return f"file://{tmp_path / 'store'}"


# --- TrainConfig ------------------------------------------------------------------------------------


def test_from_dict_rejects_unknown_keys() -> None:
    with pytest.raises(TypeError, match="'clip_param'"):
        TrainConfig.from_dict({"clip": 0.1, "clip_param": 0.1})


def test_from_dict_takes_ints_for_floats() -> None:
    config = TrainConfig.from_dict({"clip": 1, "lr": 0.001, "seed": 3, "adversary_max_force": 5})
    assert config == TrainConfig(clip=1.0, lr=0.001, seed=3, adversary_max_force=5.0)
    assert isinstance(config.clip, float) and isinstance(config.adversary_max_force, float)


@pytest.mark.parametrize(
    "key, value",
    [
        ("algorithm", "trpo"),
        ("clip_schedule", "cosine"),
        ("lr_schedule", "exp"),
        ("num_envs", 0),
        ("horizon", 0),
        ("clip", 0.0),
        ("lr", -1e-4),
        ("gamma", 1.5),
        ("snapshot_every", 0),
    ],
)
def test_invalid_values_name_the_key(key: str, value: object) -> None:
    with pytest.raises(ValueError, match=key):
        TrainConfig.from_dict({key: value})


@pytest.mark.parametrize(
    "total_timesteps, num_envs, horizon, iterations",
    [(1_000_000, 16, 2048, 31), (32768, 16, 2048, 1), (32769, 16, 2048, 2), (256, 2, 64, 2)],
)
def test_iterations_round_up(total_timesteps: int, num_envs: int, horizon: int, iterations: int) -> None:
    config = TrainConfig(total_timesteps=total_timesteps, num_envs=num_envs, horizon=horizon)
    assert config.iterations == iterations


@pytest.mark.parametrize(
    "schedule, iteration, total, expected",
    [
        ("constant", 1, 4, 1.0),
        ("constant", 4, 4, 1.0),
        ("linear", 1, 4, 1.0),
        ("linear", 2, 4, 0.75),
        ("linear", 4, 4, 0.25),
    ],
)
def test_schedule_multiplier(schedule: str, iteration: int, total: int, expected: float) -> None:
    assert schedule_multiplier(schedule, iteration, total) == expected


# --- VecEnv -----------------------------------------------------------------------------------------


def test_reset_seeds_env_i_with_seed_plus_i() -> None:
    with VecEnv("hopper", 3, seed=10) as vec_env:
        obs = vec_env.reset().copy()
        assert obs.shape == (3, 11)
        for i in range(3):
            assert np.array_equal(obs[i], make("hopper").reset(seed=10 + i)[0])
        assert np.array_equal(vec_env.reset(seed=20)[0], make("hopper").reset(seed=20)[0])


def short_hopper(name: str, **kwargs: object) -> gym.Env:
    assert name == "hopper"
    return gym.make("Hopper-v5", max_episode_steps=25)


def test_step_matches_separate_envs_through_termination_and_truncation(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(workers.sampling, "make_env", short_hopper)
    vec_env = VecEnv("hopper", 2, seed=0)
    references = [short_hopper("hopper") for _ in range(2)]
    obs = vec_env.reset().copy()
    expected_obs = [env.reset(seed=i)[0] for i, env in enumerate(references)]
    returns, lengths = [0.0, 0.0], [0, 0]
    events = set()
    rng = np.random.default_rng(0)
    for _ in range(80):
        actions = rng.uniform(-2.0, 2.0, size=(2, 3))  # outside the action space: VecEnv clips
        step = vec_env.step(actions)
        for i, env in enumerate(references):
            assert np.array_equal(obs[i], expected_obs[i])
            next_obs, reward, terminated, truncated, _ = env.step(np.clip(actions[i], -1.0, 1.0))
            returns[i] += reward
            lengths[i] += 1
            assert step.rewards[i] == reward
            assert (step.terminated[i], step.truncated[i]) == (terminated, truncated)
            assert np.array_equal(step.final_obs[i], next_obs)
            if terminated or truncated:
                events.add("terminated" if terminated else "truncated")
                assert (step.episode_returns[i], step.episode_lengths[i]) == (returns[i], lengths[i])
                returns[i], lengths[i] = 0.0, 0
                next_obs, _ = env.reset()
                assert not np.array_equal(step.obs[i], step.final_obs[i])
            expected_obs[i] = next_obs
        obs = step.obs.copy()
    assert events == {"terminated", "truncated"}
    vec_env.close()


def test_step_before_reset_and_bad_shapes_are_errors() -> None:
    with VecEnv("hopper", 2, seed=0) as vec_env:
        with pytest.raises(RuntimeError, match="reset"):
            vec_env.step(np.zeros((2, 3)))
        vec_env.reset()
        with pytest.raises(ValueError, match="shaped"):
            vec_env.step(np.zeros((3, 3)))


# --- PPO collect and update -------------------------------------------------------------------------


def test_collect_rollout_shapes_and_bootstrap_values() -> None:
    from workers.algos.networks import Critic, GaussianPolicy
    from workers.algos.normalizer import RunningMeanStd

    with VecEnv("hopper", 2, seed=0, horizon=50) as vec_env:
        vec_env.reset()
        policy, critic, rms = GaussianPolicy(11, 3), Critic(11), RunningMeanStd(11)
        rollout = collect_rollout(vec_env, policy, critic, rms, horizon=50)
    assert rollout.obs.shape == (50, 2, 11) and rollout.actions.shape == (50, 2, 3)
    for tensor in (rollout.rewards, rollout.values, rollout.next_values, rollout.terminated, rollout.dones):
        assert tensor.shape == (50, 2)
    assert rollout.dones.any(), "random Hopper actions end an episode within 50 steps"
    assert rollout.episode_returns.numel() == rollout.dones.sum()
    # Where the episode goes on, V(s_{t+1}) is the value of the next row's observation.
    continuing = ~rollout.dones[:-1]
    torch.testing.assert_close(rollout.next_values[:-1][continuing], rollout.values[1:][continuing])


def synthetic_batch(seed: int, n: int = 96) -> PPOBatch:
    g = torch.Generator().manual_seed(seed)
    return PPOBatch(
        obs=torch.randn(n, 11, generator=g),
        actions=torch.randn(n, 3, generator=g),
        logp_old=torch.randn(n, generator=g) - 4.0,
        advantages=torch.randn(n, generator=g),
        returns=torch.randn(n, generator=g),
    )


def fresh_learner(seed: int = 0):
    from workers.algos.networks import Critic, GaussianPolicy

    g = torch.Generator().manual_seed(seed)
    policy, critic = GaussianPolicy(11, 3, generator=g), Critic(11, generator=g)
    optimizer = torch.optim.Adam([*policy.parameters(), *critic.parameters()], lr=3e-4, eps=1e-5)
    return policy, critic, optimizer


@pytest.mark.parametrize(
    "n, minibatch_size, epochs, steps", [(96, 32, 3, 9), (96, 40, 2, 4), (96, 500, 2, 2)]
)
def test_ppo_update_minibatch_count(n: int, minibatch_size: int, epochs: int, steps: int) -> None:
    policy, critic, optimizer = fresh_learner()
    metrics = ppo_update(
        policy,
        critic,
        optimizer,
        synthetic_batch(0, n),
        UpdateSettings(0.2, epochs, minibatch_size, 0.0, 1.0),
    )
    assert {s["step"].item() for s in optimizer.state.values()} == {steps}
    assert {"policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction"} <= metrics.keys()


def test_ppo_update_standardises_advantages() -> None:
    batch = synthetic_batch(1)
    scaled = batch._replace(advantages=10.0 * batch.advantages + 3.0)
    results = []
    for b in (batch, scaled):
        policy, critic, optimizer = fresh_learner()
        ppo_update(
            policy,
            critic,
            optimizer,
            b,
            UpdateSettings(0.2, 2, 32, 0.0, 1.0),
            generator=torch.Generator().manual_seed(0),
        )
        results.append(torch.cat([p.detach().flatten() for p in policy.parameters()]))
    torch.testing.assert_close(results[0], results[1], rtol=1e-4, atol=1e-6)


def test_make_ppo_batch_flattens_time_major() -> None:
    from workers.algos.networks import Critic, GaussianPolicy
    from workers.algos.normalizer import RunningMeanStd

    with VecEnv("hopper", 2, seed=0, horizon=8) as vec_env:
        vec_env.reset()
        policy, rms = GaussianPolicy(11, 3), RunningMeanStd(11)
        rollout = collect_rollout(vec_env, policy, Critic(11), rms, horizon=8)
    advantages = torch.arange(16.0).reshape(8, 2)
    batch = make_ppo_batch(rollout, advantages, advantages + 1, policy, rms)
    assert batch.obs.shape == (16, 11) and batch.obs.dtype == torch.float32
    assert torch.equal(batch.actions[3], rollout.actions[1, 1])
    assert batch.advantages[3] == advantages[1, 1]
    torch.testing.assert_close(batch.logp_old, policy.log_prob(batch.obs, batch.actions))


# --- Trainer ----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "snapshot_every, total_iterations, snapshot_iterations",
    [(1, 2, [1, 2]), (2, 3, [2, 3]), (10, 2, [2])],
)
def test_train_end_to_end(
    store_url: str, snapshot_every: int, total_iterations: int, snapshot_iterations: list[int]
) -> None:
    config = dataclasses.replace(TINY, snapshot_every=snapshot_every, total_timesteps=128 * total_iterations)
    seen: list[IterationResult] = []
    results = train(config, store_url, on_iteration=seen.append)

    assert results == seen
    assert [r.iteration for r in results] == list(range(1, total_iterations + 1))
    assert [r.timesteps for r in results] == [128 * i for i in range(1, total_iterations + 1)]
    for result in results:
        assert METRIC_KEYS <= result.metrics.keys()
        assert all(math.isfinite(v) for v in result.metrics.values()), result.metrics
        assert result.metrics["clip"] == 0.2 and result.metrics["lr"] == 3e-4
    snapshots = [s for r in results for s in r.snapshots]
    assert [s.iteration for s in snapshots] == snapshot_iterations
    store = SnapshotStore(store_url)
    for snapshot in snapshots:
        assert snapshot.role == "protagonist"
        assert snapshot.timesteps == 128 * snapshot.iteration
        assert snapshot.train_return == results[snapshot.iteration - 1].metrics["train_return"]
        assert snapshot.uri.endswith(snapshot.sha256 + ".safetensors")
        assert len(store.get(snapshot.uri)) == snapshot.bytes
        policy, obs_rms = load_policy(store, snapshot.uri)
        assert (policy.obs_dim, policy.act_dim) == (11, 3)
        assert obs_rms.count > 128 * snapshot.iteration - 1


def test_training_is_deterministic(store_url: str) -> None:
    first = train(TINY, store_url)
    second = train(TINY, store_url)
    assert [s.sha256 for r in first for s in r.snapshots] == [s.sha256 for r in second for s in r.snapshots]
    other_seed = train(dataclasses.replace(TINY, seed=1), store_url)
    assert other_seed[0].snapshots[0].sha256 != first[0].snapshots[0].sha256


def test_linear_schedules_decay_clip_and_lr(store_url: str) -> None:
    config = dataclasses.replace(TINY, clip_schedule="linear", lr_schedule="linear")
    results = train(config, store_url)
    assert [r.metrics["clip"] for r in results] == [0.2, 0.1]
    assert [r.metrics["lr"] for r in results] == [3e-4, 1.5e-4]


def test_run_iterations_stops_at_the_end(store_url: str) -> None:
    with Trainer(TINY, store_url) as trainer:
        assert (trainer.iteration, trainer.done, trainer.total_iterations) == (0, False, 2)
        assert [r.iteration for r in trainer.run_iterations(5)] == [1, 2]
        assert trainer.done
        assert trainer.run_iterations(1) == []


def test_ppo_reports_one_protagonist_phase_per_iteration(store_url: str) -> None:
    with Trainer(TINY, store_url) as trainer:
        results = trainer.run_iterations(2)
    assert [(r.iteration, r.phase) for r in results] == [(1, "protagonist"), (2, "protagonist")]
    assert all(len(r.snapshots) == 1 for r in results)


def state_of(trainer: Trainer) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    return trainer.algorithm.state_tensors("protagonist")


def assert_same_state(a: Trainer, b: Trainer) -> None:
    (tensors_a, metadata_a), (tensors_b, metadata_b) = state_of(a), state_of(b)
    assert metadata_a == metadata_b
    assert tensors_a.keys() == tensors_b.keys()
    for key, value in tensors_a.items():
        assert torch.equal(value, tensors_b[key]), key


def test_resume_restores_the_training_state_exactly(store_url: str) -> None:
    """Resuming restores weights, Adam state, normaliser, RNGs and counters bit for bit.

    The envs are reset on resume (a MuJoCo state mid-episode is not in a snapshot), so the next
    rollout differs from an uninterrupted run's; what must agree is everything else, which we check by
    applying the same update to both states and comparing the results.
    """
    config = dataclasses.replace(TINY, total_timesteps=4 * 128)
    with Trainer(config, store_url) as uninterrupted:
        snapshot = uninterrupted.run_iterations(2)[-1].snapshots[0]
        with Trainer(config, store_url, resume_uri=snapshot.uri) as resumed:
            assert (resumed.iteration, resumed.algorithm.timesteps, resumed.done) == (2, 256, False)
            assert_same_state(uninterrupted, resumed)

            batch = synthetic_batch(2)
            for trainer in (uninterrupted, resumed):
                algo = trainer.algorithm
                ppo_update(
                    algo.policy,
                    algo.critic,
                    algo.optimizer,
                    batch,
                    UpdateSettings(0.2, 3, 32, 0.01, 1.0),
                    generator=algo.generator,
                )
            assert_same_state(uninterrupted, resumed)

            assert [r.iteration for r in resumed.run_iterations(5)] == [3, 4]
            assert resumed.done


def test_resume_with_another_config_is_refused(store_url: str) -> None:
    snapshot = train(TINY, store_url)[-1].snapshots[0]
    with pytest.raises(ValueError, match="clip"):
        Trainer(dataclasses.replace(TINY, clip=0.1), store_url, resume_uri=snapshot.uri)


# --- non-finite training ------------------------------------------------------------------------


def test_a_diverging_run_stops_with_a_non_finite_error(tmp_path: Path) -> None:
    from workers.errors import NonFiniteError

    with Trainer(TINY, f"file://{tmp_path / 'store'}") as trainer:
        with torch.no_grad():  # a policy whose update blew its weights up
            trainer.algorithm.policy.mean_net[0].weight.fill_(math.nan)  # type: ignore[attr-defined]
        with pytest.raises(NonFiniteError, match=r"iteration 1: the protagonist's \w+ is nan"):
            trainer.run_iterations(1)
    assert not (tmp_path / "store" / "objects").exists(), "no snapshot of a diverged policy is written"


def test_a_non_finite_parameter_stops_the_run_before_its_snapshot(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from workers.errors import NonFiniteError

    with Trainer(TINY, f"file://{tmp_path / 'store'}") as trainer:
        state_tensors = trainer.algorithm.state_tensors

        def poisoned(role: str) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
            tensors, metadata = state_tensors(role)
            tensors["policy.log_std"] = torch.full_like(tensors["policy.log_std"], math.inf)
            return tensors, metadata

        monkeypatch.setattr(trainer.algorithm, "state_tensors", poisoned)
        message = r"iteration 1: the protagonist's policy\.log_std is not finite"
        with pytest.raises(NonFiniteError, match=message):
            trainer.run_iterations(1)
