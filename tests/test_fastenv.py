"""The fast path is the same env: bit-identical to Gymnasium's Hopper-v5 and Humanoid-v5, and to the
Gymnasium path of every target and adversary variant, through resets, terminations and truncations."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import workers.envgroups
import workers.sampling
from workers.actors import NumpyActor
from workers.algos.networks import GaussianPolicy
from workers.algos.normalizer import RunningMeanStd
from workers.algos.rollout import actor_params
from workers.envgroups import EnvProcessError
from workers.envs import make
from workers.fastenv import default_threads, fast_spec
from workers.fastenv.hopper import HopperBatch
from workers.sampling import LearnerBuffers, VecEnv


@pytest.fixture
def small_groups(monkeypatch: pytest.MonkeyPatch) -> None:
    """Groups of 1 env, so that even 2- or 3-env VecEnvs step in several processes."""
    monkeypatch.setattr(workers.sampling, "GROUP_SIZE", 1)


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


def test_hopper_equals_gymnasium_hopper_v5(small_groups: None) -> None:
    with VecEnv("hopper", 3, seed=7, processes=2) as vec:
        assert vec.fast and vec.processes == 2
        refs = [gym.make("Hopper-v5") for _ in range(3)]
        events = assert_matches_gymnasium(vec, refs, random_actions(0, 400, 3, 3))
    assert events == {"terminated"}


def test_humanoid_equals_gymnasium_humanoid_v5(small_groups: None) -> None:
    with VecEnv("humanoid", 2, seed=3, processes=2) as vec:
        assert vec.fast and vec.processes == 2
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


class ContactCosts(gym.Wrapper):
    """The contact costs (clipped, as the reward subtracts them) of the env's steps."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.costs: list[float] = []

    def step(self, action: np.ndarray) -> tuple:
        out = super().step(action)
        self.costs.append(-float(out[4]["reward_contact"]))
        return out


def test_humanoid_contact_cost_clipped_at_both_ends_equals_gymnasium(monkeypatch: pytest.MonkeyPatch) -> None:
    low, high = 0.05, 0.3  # the default range starts at 0 and a step's cost rarely reaches its 10

    def narrow(name: str, **kwargs: object) -> gym.Env:
        return gym.make("Humanoid-v5", contact_cost_range=(low, high))

    monkeypatch.setattr(workers.sampling, "make_env", narrow)
    with VecEnv("any", 2, seed=5) as vec:
        assert vec.fast
        refs = [ContactCosts(narrow("any")) for _ in range(2)]
        assert_matches_gymnasium(vec, refs, random_actions(6, 200, 2, 17, scale=0.3))
    costs = [c for ref in refs for c in ref.costs]
    assert low in costs and high in costs and any(low < c < high for c in costs)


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
def test_target_and_adversary_variants_equal_their_gymnasium_envs(
    small_groups: None, name: str, kwargs: dict
) -> None:
    steps = 250 if name.startswith("hopper") else 80
    with VecEnv(name, 2, seed=11, env_kwargs=kwargs, processes=2) as vec:
        assert vec.fast
        refs = [make(name, **kwargs) for _ in range(2)]
        scale = 0.8 if name.startswith("hopper") else 0.4
        assert_matches_gymnasium(vec, refs, random_actions(3, steps, 2, vec.act_dim, scale))


def test_results_do_not_depend_on_the_number_of_processes(small_groups: None) -> None:
    actions = random_actions(4, 200, 5, 3)
    outcomes = []
    for processes in (1, 2, 5):
        with VecEnv("hopper", 5, seed=0, processes=processes) as vec:
            assert vec.processes == processes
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


def test_a_hopper_auto_reset_leaves_gymnasiums_integration_state() -> None:
    # HopperBatch resets by setting mj_resetData's state and skips mj_forward; the whole integration
    # state (warm start, time, controls, applied forces included) must still be Gymnasium's.
    spec = int(mujoco.mjtState.mjSTATE_INTEGRATION)
    with VecEnv("hopper?torso_mass=2", 1, seed=5, env_kwargs={"adversary": True}, processes=1) as vec:
        (batch,) = vec.local_steppers
        assert isinstance(batch, HopperBatch)
        ref = make("hopper?torso_mass=2", adversary=True)
        vec.reset()
        ref.reset(seed=5)
        raw = ref.unwrapped
        resets = 0
        for action in random_actions(6, 300, 1, vec.act_dim, scale=1.5):
            step = vec.step(action)
            _, _, terminated, truncated, _ = ref.step(np.clip(action[0], -1.0, 1.0))
            if terminated or truncated:
                ref.reset()
                resets += 1
            ours = np.empty(mujoco.mj_stateSize(batch.model, spec))
            theirs = np.empty_like(ours)
            mujoco.mj_getState(batch.model, batch.datas[0], ours, spec)
            mujoco.mj_getState(raw.model, raw.data, theirs, spec)
            np.testing.assert_array_equal(ours, theirs)
            assert (bool(step.terminated[0]), bool(step.truncated[0])) == (terminated, truncated)
    assert resets >= 3


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie (exited, not yet reaped) counts as gone
    with open(f"/proc/{pid}/stat") as f:
        return f.read().split(")")[-1].split()[0] != "Z"


def _wait_gone(pids: Sequence[int], timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if not any(_alive(pid) for pid in pids):
            return True
        time.sleep(0.05)
    return False


def test_close_stops_the_env_processes() -> None:
    vec = VecEnv("hopper", 24, seed=0, processes=3)
    pids = vec.env_pids
    assert vec.processes == 3 and len(pids) == 2  # this process steps the first share
    assert all(_alive(pid) for pid in pids)
    vec.close()
    vec.close()  # idempotent
    assert _wait_gone(pids)


def test_an_unclosed_vec_env_stops_its_processes_when_collected() -> None:
    import gc

    vec = VecEnv("hopper", 16, seed=0, processes=2)
    pids = vec.env_pids
    vec.reset()
    vec.step(np.zeros((16, 3)))
    del vec
    gc.collect()
    assert _wait_gone(pids)


def test_env_processes_exit_when_their_parent_is_killed() -> None:
    script = (
        "import sys, os, time; sys.path.insert(0, sys.argv[1]);"
        "from workers.sampling import VecEnv;"
        "v = VecEnv('hopper', 16, seed=0, processes=2); v.reset();"
        "print(v.env_pids[0], flush=True); time.sleep(60)"
    )
    root = str(Path(__file__).resolve().parents[1])
    proc = subprocess.Popen([sys.executable, "-c", script, root], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        child = int(proc.stdout.readline())
        assert _alive(child)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        assert _wait_gone([child])
    finally:
        proc.kill()


def test_an_error_in_an_env_process_reaches_the_caller(monkeypatch: pytest.MonkeyPatch) -> None:
    parent = os.getpid()
    real = HopperBatch._observe_step

    def broken(self: HopperBatch) -> None:
        if os.getpid() != parent:
            raise ArithmeticError("broken in the env process")
        real(self)

    monkeypatch.setattr(HopperBatch, "_observe_step", broken)  # forked children inherit it
    with VecEnv("hopper", 16, seed=0, processes=2) as vec:
        vec.reset()
        with pytest.raises(EnvProcessError, match="ArithmeticError: broken in the env process"):
            vec.step(np.zeros((16, 3)))


def test_a_dead_env_process_is_a_clear_error() -> None:
    with VecEnv("hopper", 16, seed=0, processes=2) as vec:
        vec.reset()
        os.kill(vec.env_pids[0], signal.SIGKILL)
        _wait_gone(vec.env_pids)
        with pytest.raises(EnvProcessError, match="died"):
            vec.step(np.zeros((16, 3)))


# --- collect: whole rollouts inside the env processes ---------------------------------------------


def _policy(seed: int, obs_dim: int, act_dim: int) -> tuple[GaussianPolicy, RunningMeanStd]:
    import torch

    g = torch.Generator().manual_seed(seed)
    policy = GaussianPolicy(obs_dim, act_dim, generator=g)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.3)  # actions well away from zero
    rms = RunningMeanStd(obs_dim)
    rms.mean = np.random.default_rng(seed).normal(size=obs_dim)
    rms.var = np.random.default_rng(seed + 1).uniform(0.5, 2.0, size=obs_dim)
    return policy, rms


def _collect(name: str, n: int, horizon: int, processes: int, **kwargs: object) -> tuple:
    import torch

    with VecEnv(name, n, seed=5, processes=processes, horizon=horizon, **kwargs) as vec:  # type: ignore[arg-type]
        policy, rms = _policy(0, vec.obs_dim, vec.act_dim)
        noise = torch.randn(horizon, n, vec.act_dim, generator=torch.Generator().manual_seed(1))
        vec.reset()
        first = vec.collect([actor_params(policy, rms)], noise)
        second = vec.collect([actor_params(policy, rms)], noise)  # goes on from where the first ended
        return first, second, vec.processes


@pytest.mark.parametrize(
    "name, env_kwargs",
    [("hopper", {}), ("hopper?torso_mass=2", {"adversary": True})],
    ids=["plain", "adversary"],
)
def test_collect_does_not_depend_on_processes_or_on_the_path(name: str, env_kwargs: dict) -> None:
    import torch

    reference = _collect(name, 20, 300, processes=1, env_kwargs=env_kwargs)
    assert reference[2] == 1
    for kwargs in ({"processes": 3}, {"processes": 1, "fast": False}):
        other = _collect(name, 20, 300, env_kwargs=env_kwargs, **kwargs)  # type: ignore[arg-type]
        for ours, theirs in zip(reference[:2], other[:2], strict=True):
            assert all(torch.equal(a, b) for a, b in zip(ours, theirs, strict=True)), kwargs
    assert reference[0].episode_returns.numel() > 0  # episodes ended inside the rollout


def test_a_held_rollout_is_never_overwritten_and_a_dropped_ones_arrays_are_reused() -> None:
    import torch

    def rollouts(hold_all: bool) -> tuple[list, int]:
        with VecEnv("hopper", 4, seed=5, processes=1, horizon=60) as vec:
            policy, rms = _policy(0, vec.obs_dim, vec.act_dim)
            actors = [actor_params(policy, rms)]
            g = torch.Generator().manual_seed(1)
            vec.reset()
            held = [vec.collect(actors, torch.randn(60, 4, vec.act_dim, generator=g))]
            view, kept = held[0].obs[10:20], [t.clone() for t in held[0]]
            # the first is held (a view of its obs, too): the second gets fresh arrays
            held.append(vec.collect(actors, torch.randn(60, 4, vec.act_dim, generator=g)))
            assert all(torch.equal(a, b) for a, b in zip(held[0], kept, strict=True))
            assert torch.equal(view, kept[0][10:20])
            second = [t.clone() for t in held[1]]
            if not hold_all:
                first = held.pop(0)
                del first, view
            held.append(vec.collect(actors, torch.randn(60, 4, vec.act_dim, generator=g)))
            assert all(torch.equal(a, b) for a, b in zip(held[-2], second, strict=True))
            assert not np.shares_memory(held[-1].obs.numpy(), held[-2].obs.numpy())
            return [[t.clone() for t in r] for r in held], vec._copies.reused

    everything, none_reused = rollouts(hold_all=True)
    assert none_reused == 0
    dropped, reused = rollouts(hold_all=False)
    assert reused == 6  # the first's obs, next_obs, actions, rewards, terminated and dones
    for ours, theirs in zip(everything[1:], dropped, strict=True):  # into reused arrays, the same bits
        assert all(torch.equal(a, b) for a, b in zip(ours, theirs, strict=True))


def test_rollout_copies_refuse_reuse_where_references_go_uncounted(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(workers.sampling, "_FREE_REFERENCES", 10**6)  # everything looks free
    copies = workers.sampling.RolloutCopies()
    assert not copies.counts_references
    source = np.arange(4.0)
    first = copies.copy("x", source)
    assert copies.copy("x", source) is not first and copies.reused == 0


def test_collect_equals_stepping_with_the_same_actions() -> None:
    import torch

    horizon, n = 120, 10
    with VecEnv("hopper", n, seed=5, processes=2, horizon=horizon) as vec:
        policy, rms = _policy(0, vec.obs_dim, vec.act_dim)
        noise = torch.randn(horizon, n, vec.act_dim, generator=torch.Generator().manual_seed(1))
        vec.reset()
        rollout = vec.collect([actor_params(policy, rms)], noise)
    groups = [
        slice(a, min(a + workers.sampling.GROUP_SIZE, n)) for a in range(0, n, workers.sampling.GROUP_SIZE)
    ]
    actors = [NumpyActor(actor_params(policy, rms), g.stop - g.start) for g in groups]
    returns: list[float] = []
    with VecEnv("hopper", n, seed=5, processes=1) as vec:
        obs = vec.reset()
        for t in range(horizon):
            assert np.array_equal(rollout.obs[t].numpy(), obs), t
            actions = np.empty((n, vec.act_dim), dtype=np.float32)
            for g, actor in zip(groups, actors, strict=True):
                actor.sample(obs[g], noise[t, g].numpy(), out=actions[g])
            assert np.array_equal(rollout.actions[t].numpy(), actions), t
            step = vec.step(actions.astype(np.float64))
            assert np.array_equal(rollout.next_obs[t].numpy(), step.final_obs), t
            assert np.array_equal(rollout.rewards[t].numpy(), step.rewards.astype(np.float32)), t
            done = step.terminated | step.truncated
            assert np.array_equal(rollout.dones[t].numpy(), done), t
            returns += step.episode_returns[done].tolist()
            obs = step.obs
    assert rollout.episode_returns.tolist() == returns and returns


def test_a_failed_collect_leaves_steps_computing_their_rewards(monkeypatch: pytest.MonkeyPatch) -> None:
    import torch

    with VecEnv("hopper", 2, seed=0, processes=1, horizon=30) as vec:
        policy, rms = _policy(0, vec.obs_dim, vec.act_dim)
        vec.reset()
        rewards = vec.step(np.zeros((2, 3))).rewards  # the VecEnv's own buffer, which steps write
        calls = {"n": 0}
        simulate = HopperBatch._simulate

        def fail_on_the_tenth(self: HopperBatch) -> None:
            calls["n"] += 1
            if calls["n"] == 10:
                raise FloatingPointError("mid-rollout")
            simulate(self)

        monkeypatch.setattr(HopperBatch, "_simulate", fail_on_the_tenth)
        with pytest.raises(FloatingPointError):
            vec.collect([actor_params(policy, rms)], torch.zeros(30, 2, 3))
        monkeypatch.setattr(HopperBatch, "_simulate", simulate)
        rewards[:] = np.nan
        step = vec.step(np.zeros((2, 3)))
        assert step.rewards is rewards
        assert np.isfinite(step.rewards).all()  # the step computed its reward; nothing was recorded
        rollout = vec.collect([actor_params(policy, rms)], torch.zeros(30, 2, 3))
        assert torch.isfinite(rollout.rewards).all()


def test_numpy_actor_is_the_policy() -> None:
    import torch

    policy, rms = _policy(3, 11, 3)
    obs = np.random.default_rng(0).normal(size=(8, 11)) * 3
    noise = torch.randn(8, 3, generator=torch.Generator().manual_seed(0))
    out = np.empty((8, 3), dtype=np.float32)
    NumpyActor(actor_params(policy, rms), 8).sample(obs, noise.numpy(), out=out)
    normalized = torch.from_numpy(rms.normalize(obs).astype(np.float32))
    with torch.no_grad():
        expected = policy.sample(normalized, noise).numpy()
    np.testing.assert_allclose(out, expected, rtol=1e-5, atol=1e-6)


def test_collect_with_two_actors_fills_their_columns() -> None:
    import torch

    horizon, n = 50, 16
    with VecEnv("hopper", n, seed=2, env_kwargs={"adversary": True}, horizon=horizon) as vec:
        assert vec.act_dim == 5
        pro, rms = _policy(0, vec.obs_dim, 3)
        adv, _ = _policy(1, vec.obs_dim, 2)
        noise = torch.zeros(horizon, n, 5)
        vec.reset()
        rollout = vec.collect([actor_params(pro, rms), actor_params(adv, rms, first_column=3)], noise)
        normalized = torch.from_numpy(rms.normalize(rollout.obs[0].numpy()).astype(np.float32))
        with torch.no_grad():
            np.testing.assert_allclose(
                rollout.actions[0, :, :3], pro.mean_action(normalized), rtol=1e-5, atol=1e-6
            )
            np.testing.assert_allclose(
                rollout.actions[0, :, 3:], adv.mean_action(normalized), rtol=1e-5, atol=1e-6
            )
        with pytest.raises(ValueError, match="cover"):
            vec.collect([actor_params(pro, rms)], noise)
        with pytest.raises(ValueError, match="noise must be shaped"):
            vec.collect([actor_params(pro, rms), actor_params(adv, rms, first_column=3)], noise[:10])
    with VecEnv("hopper", 2, seed=0) as vec, pytest.raises(ValueError, match="without a horizon"):
        vec.reset()
        vec.collect([actor_params(pro, rms)], torch.zeros(1, 2, 3))


def _where_and_sum(buffers: LearnerBuffers, offset: float) -> tuple[int, float]:
    return os.getpid(), float(buffers.returns.sum()) + offset


def _fail(buffers: LearnerBuffers) -> None:
    raise LookupError("failed beside the envs")


def test_work_beside_the_envs_runs_in_an_env_process_on_the_shared_buffers() -> None:
    with VecEnv("hopper", 16, seed=0, processes=2, horizon=4) as vec:
        executor = vec.executor
        assert executor is not None
        obs, returns = executor.buffers
        assert obs.shape == (64, 11) and returns.shape == (64,)
        returns[:] = 0.5
        vec.reset()
        pending = executor.start(_where_and_sum, 1.0)
        with pytest.raises(RuntimeError, match="still running"):
            vec.step(np.zeros((16, 3)))
        pid, total = pending.result()
        assert pid == vec.env_pids[0] and total == 33.0
        vec.step(np.zeros((16, 3)))  # the envs take commands again
        with pytest.raises(EnvProcessError, match="LookupError: failed beside the envs"):
            executor.start(_fail).result()
        vec.step(np.zeros((16, 3)))
    with VecEnv("hopper", 16, seed=0, processes=1, horizon=4) as vec:
        assert vec.executor is None  # no env process to run it: the caller does the work


def test_default_threads(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ORCH_ENV_THREADS", "3")
    assert default_threads(16) == 3 and default_threads(2) == 2
    monkeypatch.setenv("ORCH_ENV_THREADS", "zero")
    with pytest.raises(ValueError, match="ORCH_ENV_THREADS"):
        default_threads(4)


def test_training_on_the_fast_path_gives_the_same_networks(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import functools

    import torch

    import workers.algos.ppo as ppo
    from workers.config import TrainConfig
    from workers.train import Trainer

    config = TrainConfig(num_envs=2, horizon=64, batch_size=16, total_timesteps=3 * 128, snapshot_every=10)
    weights = []
    for fast in (True, False):
        monkeypatch.setattr(ppo, "VecEnv", functools.partial(VecEnv, fast=fast))
        with Trainer(config, f"file://{tmp_path}/{fast}") as trainer:
            assert trainer.algorithm.vec_env.fast is fast
            trainer.run_iterations(3)
            weights.append(torch.cat([p.detach().flatten() for p in trainer.algorithm.policy.parameters()]))
    assert torch.equal(weights[0], weights[1])
