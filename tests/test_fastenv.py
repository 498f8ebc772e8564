"""The fast path is the same env: bit-identical to Gymnasium's Hopper-v5 and Humanoid-v5, and to the
Gymnasium path of every target and adversary variant, through resets, terminations and truncations."""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import workers.sampling
from workers.envs import make
from workers.fastenv import default_threads, fast_spec
from workers.sampling import VecEnv


def random_actions(seed: int, steps: int, n: int, dim: int, scale: float = 0.8) -> np.ndarray:
    """Gaussian actions; some fall outside [-1, 1], so VecEnv's clipping is exercised too."""
    return np.random.default_rng(seed).normal(size=(steps, n, dim)) * scale


def assert_matches_gymnasium(vec: VecEnv, references: Sequence[gym.Env], actions: np.ndarray) -> set[str]:
    """Step `vec` and each reference env (seeded as VecEnv seeds env i) with the same actions; every
    observation, reward and flag must be equal to the bit. Returns the kinds of episode ends seen."""
    obs = vec.reset().copy()
    expected = [env.reset(seed=vec.seed + i)[0] for i, env in enumerate(references)]
    returns = np.zeros(len(references))
    events: set[str] = set()
    for t in range(actions.shape[0]):
        for i in range(len(references)):
            np.testing.assert_array_equal(obs[i], expected[i], err_msg=f"obs of env {i} at step {t}")
        step = vec.step(actions[t])
        for i, env in enumerate(references):
            low, high = env.action_space.low, env.action_space.high
            next_obs, reward, terminated, truncated, _ = env.step(np.clip(actions[t, i], low, high))
            returns[i] += reward
            where = f"env {i} at step {t}"
            np.testing.assert_array_equal(step.final_obs[i], next_obs, err_msg=f"final obs of {where}")
            assert step.rewards[i] == reward, where
            assert (step.terminated[i], step.truncated[i]) == (terminated, truncated), where
            if terminated or truncated:
                events.add("truncated" if truncated else "terminated")
                assert step.episode_returns[i] == returns[i], where
                returns[i] = 0.0
                next_obs, _ = env.reset()
            expected[i] = next_obs
        obs = step.obs.copy()
    return events


def test_hopper_equals_gymnasium_hopper_v5() -> None:
    with VecEnv("hopper", 3, seed=7, threads=2) as vec:
        assert vec.fast and vec.threads == 2
        refs = [gym.make("Hopper-v5") for _ in range(3)]
        events = assert_matches_gymnasium(vec, refs, random_actions(0, 400, 3, 3))
    assert events == {"terminated"}


def test_humanoid_equals_gymnasium_humanoid_v5() -> None:
    with VecEnv("humanoid", 2, seed=3, threads=2) as vec:
        assert vec.fast
        refs = [gym.make("Humanoid-v5") for _ in range(2)]
        events = assert_matches_gymnasium(vec, refs, random_actions(1, 120, 2, 17, scale=0.4))
    assert events == {"terminated"}


@pytest.mark.parametrize(
    "gym_id, steps, dim", [("Hopper-v5", 1100, 3), ("Humanoid-v5", 1010, 17)], ids=["hopper", "humanoid"]
)
def test_time_limit_truncation_equals_gymnasium(
    monkeypatch: pytest.MonkeyPatch, gym_id: str, steps: int, dim: int
) -> None:
    # Without termination every episode runs into Gymnasium's 1000-step TimeLimit.
    def immortal(name: str, **kwargs: object) -> gym.Env:
        return gym.make(gym_id, terminate_when_unhealthy=False)

    monkeypatch.setattr(workers.sampling, "make_env", immortal)
    with VecEnv("any", 1, seed=0) as vec:
        assert vec.fast
        refs = [immortal("any")]
        events = assert_matches_gymnasium(vec, refs, random_actions(2, steps, 1, dim, scale=0.3))
    assert events == {"truncated"}


VARIANTS = [
    ("hopper?torso_mass=6", {}),
    ("hopper?friction=0.5&gravity_scale=1.5", {}),
    ("hopper", {"adversary": True}),
    ("hopper?torso_mass=2", {"adversary": True, "adversary_max_force": 40.0}),
    ("humanoid?morphology=tall", {}),
    ("humanoid?delivery_mass=5&friction=3.5", {}),
    ("humanoid", {"adversary": True, "adversary_max_force": 100.0}),
]


@pytest.mark.parametrize("name, kwargs", VARIANTS, ids=[f"{n}-{sorted(k)}" for n, k in VARIANTS])
def test_target_and_adversary_variants_equal_their_gymnasium_envs(name: str, kwargs: dict) -> None:
    steps = 250 if name.startswith("hopper") else 80
    with VecEnv(name, 2, seed=11, env_kwargs=kwargs, threads=2) as vec:
        assert vec.fast
        refs = [make(name, **kwargs) for _ in range(2)]
        scale = 0.8 if name.startswith("hopper") else 0.4
        assert_matches_gymnasium(vec, refs, random_actions(3, steps, 2, vec.act_dim, scale))


def test_results_do_not_depend_on_the_number_of_threads() -> None:
    actions = random_actions(4, 200, 5, 3)
    outcomes = []
    for threads in (1, 2, 5):
        with VecEnv("hopper", 5, seed=0, threads=threads) as vec:
            assert vec.threads == threads
            vec.reset()
            rows = [vec.step(a) for a in actions]
            outcomes.append([(r.obs.copy(), r.rewards.copy(), r.terminated.copy()) for r in rows[-3:]])
    for other in outcomes[1:]:
        for (o1, r1, t1), (o2, r2, t2) in zip(outcomes[0], other, strict=True):
            assert np.array_equal(o1, o2) and np.array_equal(r1, r2) and np.array_equal(t1, t2)


def _wrapped(wrapper: Callable[[gym.Env], gym.Env]) -> Callable[..., gym.Env]:
    return lambda name, **kwargs: wrapper(gym.make("Hopper-v5"))


@pytest.mark.parametrize(
    "factory",
    [
        _wrapped(lambda env: gym.wrappers.ClipReward(env, -1.0, 1.0)),
        lambda name, **kwargs: gym.make("Walker2d-v5"),
        lambda name, **kwargs: gym.make("Humanoid-v5", include_cinert_in_observation=False),
    ],
    ids=["unknown-wrapper", "other-task", "other-observation"],
)
def test_what_the_fast_path_does_not_cover_falls_back_to_gymnasium(
    monkeypatch: pytest.MonkeyPatch, factory: Callable[..., gym.Env]
) -> None:
    assert fast_spec(factory("x")) is None
    monkeypatch.setattr(workers.sampling, "make_env", factory)
    with VecEnv("x", 2, seed=0) as vec:
        assert not vec.fast and len(vec.envs) == 2
    with pytest.raises(ValueError, match="no exact fast path"):
        VecEnv("x", 2, seed=0, fast=True)


def test_hopper_without_position_exclusion_is_covered(monkeypatch: pytest.MonkeyPatch) -> None:
    def factory(name: str, **kwargs: object) -> gym.Env:
        return gym.make("Hopper-v5", exclude_current_positions_from_observation=False)

    monkeypatch.setattr(workers.sampling, "make_env", factory)
    with VecEnv("x", 2, seed=1) as vec:
        assert vec.fast and vec.obs_dim == 12
        assert_matches_gymnasium(vec, [factory("x") for _ in range(2)], random_actions(5, 100, 2, 3))


def _stepping_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("orch-")]


def test_close_stops_the_stepping_threads() -> None:
    before = len(_stepping_threads())
    vec = VecEnv("hopper", 4, seed=0, threads=3)
    assert len(_stepping_threads()) == before + 2  # the caller's thread steps the first slice
    vec.close()
    vec.close()  # idempotent
    assert len(_stepping_threads()) == before


def test_an_unclosed_vec_env_stops_its_threads_when_collected() -> None:
    import gc

    before = len(_stepping_threads())
    vec = VecEnv("hopper", 4, seed=0, threads=2)
    vec.reset()
    vec.step(np.zeros((4, 3)))
    del vec
    gc.collect()
    assert len(_stepping_threads()) == before


def test_an_error_in_a_helper_thread_reaches_the_caller() -> None:
    with VecEnv("hopper", 2, seed=0, threads=2) as vec:
        vec.reset()
        vec._batches[1].q = None  # the helper's batch now fails inside step
        with pytest.raises(TypeError):
            vec.step(np.zeros((2, 3)))


def test_default_threads(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ORCH_ENV_THREADS", "3")
    assert default_threads(16) == 3 and default_threads(2) == 2
    monkeypatch.setenv("ORCH_ENV_THREADS", "zero")
    with pytest.raises(ValueError, match="ORCH_ENV_THREADS"):
        default_threads(4)


# --- the PPO update with policy and critic on two threads --------------------------------------------


def _update(seed: int, *, threads: str, parallel: bool, monkeypatch: pytest.MonkeyPatch) -> tuple:
    import torch

    import workers.algos.ppo as ppo
    from workers.algos.networks import Critic, GaussianPolicy

    monkeypatch.setenv("ORCH_ENV_THREADS", threads)
    calls: list[int] = []
    real = ppo._parallel_epochs
    monkeypatch.setattr(ppo, "_parallel_epochs", lambda *a: calls.append(1) or real(*a))
    if not parallel:
        monkeypatch.setattr(ppo, "_separate_adams", lambda *a: None)
    g = torch.Generator().manual_seed(seed)
    n = 256
    batch = ppo.PPOBatch(
        obs=torch.randn(n, 11, generator=g),
        actions=torch.randn(n, 3, generator=g),
        logp_old=torch.randn(n, generator=g) - 4.0,
        advantages=torch.randn(n, generator=g),
        returns=torch.randn(n, generator=g),
    )
    policy, critic = GaussianPolicy(11, 3, generator=g), Critic(11, generator=g)
    params = [*policy.parameters(), *critic.parameters()]
    optimizer = torch.optim.Adam(params, lr=3e-4, betas=ppo.ADAM_BETAS, eps=ppo.ADAM_EPS, foreach=True)
    metrics = {}
    for _ in range(2):  # the second call starts from moments the first left
        metrics = ppo.ppo_update(
            policy,
            critic,
            optimizer,
            batch,
            0.2,
            3,
            64,
            0.01,
            0.5,
            generator=torch.Generator().manual_seed(1),
        )
    # state_dict() keys moments by parameter index: what a snapshot stores
    saved = optimizer.state_dict()["state"]
    state = [saved[i][key] for i in sorted(saved) for key in sorted(saved[i])]
    return torch.cat([p.detach().flatten() for p in params]), metrics, state, len(calls)


def test_parallel_update_is_bit_identical_to_the_joint_update(monkeypatch: pytest.MonkeyPatch) -> None:
    import torch

    params, metrics, state, calls = _update(0, threads="2", parallel=True, monkeypatch=monkeypatch)
    assert calls == 2
    with monkeypatch.context() as m:
        joint_params, joint_metrics, joint_state, joint_calls = _update(
            0, threads="2", parallel=False, monkeypatch=m
        )
    assert joint_calls == 0
    assert torch.equal(params, joint_params)
    assert metrics == joint_metrics and list(metrics) == list(joint_metrics)
    assert all(torch.equal(a, b) for a, b in zip(state, joint_state, strict=True))


def test_update_stays_on_one_thread_with_one_cpu(monkeypatch: pytest.MonkeyPatch) -> None:
    *_, calls = _update(0, threads="1", parallel=True, monkeypatch=monkeypatch)
    assert calls == 0


def test_training_on_the_fast_path_gives_the_same_networks(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import functools

    import torch

    import workers.algos.ppo as ppo
    from workers.train import TrainConfig, Trainer

    config = TrainConfig(num_envs=2, horizon=64, batch_size=16, total_timesteps=3 * 128, snapshot_every=10)
    weights = []
    for fast in (True, False):
        monkeypatch.setattr(ppo, "VecEnv", functools.partial(VecEnv, fast=fast))
        with Trainer(config, f"file://{tmp_path}/{fast}") as trainer:
            assert trainer.algorithm.vec_env.fast is fast
            trainer.run_iterations(3)
            weights.append(torch.cat([p.detach().flatten() for p in trainer.algorithm.policy.parameters()]))
    assert torch.equal(weights[0], weights[1])
