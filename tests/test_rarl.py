"""The RARL family as the Trainer runs it: phases, what each phase may change, snapshots, resuming."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest
import torch

from db.store import SnapshotStore
from workers.algos.critics import ADVERSARY, PROTAGONIST, critics_of, trained_critic
from workers.algos.ppo import PPOBatch, ppo_update
from workers.algos.rarl import RARL, PhaseIteration, load_adversary, summarize_phase
from workers.algos.update import UpdateSettings
from workers.config import RARL_ALGORITHMS, TrainConfig
from workers.snapshot import load_policy
from workers.train import Trainer, train

TINY = TrainConfig(
    algorithm="rarl",
    num_envs=2,
    horizon=32,
    batch_size=16,
    epochs=2,
    total_timesteps=2 * 128,
    snapshot_every=1,
)
"""2 outer iterations, each a protagonist and an adversary rollout of 2 envs x 32 steps."""


@pytest.fixture
def store_url(tmp_path: Path) -> str:
    return f"file://{tmp_path / 'store'}"


def parameters(algo: RARL) -> dict[str, torch.Tensor]:
    modules = {"protagonist policy": algo.protagonist, "adversary policy": algo.adversary}
    modules |= {f"{role} critic": critic for role, critic in algo.critics.items()}
    return {
        name: torch.cat([p.detach().flatten() for p in module.parameters()]).clone()
        for name, module in modules.items()
    }


def adam_steps(algo: RARL) -> dict[str, set[float]]:
    return {role: {s["step"].item() for s in opt.state.values()} for role, opt in algo.optimizers.items()}


# --- TrainConfig ------------------------------------------------------------------------------------


@pytest.mark.parametrize("pro, adv", [(1, 1), (2, 1), (3, 2)])
def test_an_rarl_iteration_counts_both_phases_env_steps(pro: int, adv: int) -> None:
    config = dataclasses.replace(TINY, iterations_pro=pro, iterations_adv=adv, total_timesteps=10_000)
    assert config.iteration_timesteps == 2 * 32 * (pro + adv)
    assert config.iterations == math.ceil(10_000 / (64 * (pro + adv)))
    ppo = dataclasses.replace(config, algorithm="ppo")
    assert ppo.iteration_timesteps == 64  # PPO ignores the RARL keys


@pytest.mark.parametrize(
    "key, value",
    [
        ("curriculum", "random"),
        ("iterations_pro", 0),
        ("iterations_adv", 0),
        ("curriculum_last_t", 0),
        ("chi", 0.0),
        ("chi", 1.5),
        ("adversary_max_force", 0.0),
        ("adversary_entropy_coef", -0.1),
    ],
)
def test_invalid_rarl_values_name_the_key(key: str, value: object) -> None:
    with pytest.raises(ValueError, match=key):
        dataclasses.replace(TINY, **{key: value})


# --- phases -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("phase", [PROTAGONIST, ADVERSARY])
@pytest.mark.parametrize("algorithm", RARL_ALGORITHMS)
def test_a_phase_changes_only_its_own_policy_and_critic(algorithm: str, phase: str) -> None:
    """rarl and acc-rarl: each phase trains its own critic; sc-rarl's adversary phase trains none."""
    algo = RARL(dataclasses.replace(TINY, algorithm=algorithm))
    try:
        algo.phase_iteration(PROTAGONIST, clip=0.2)  # so that Adam has state on the protagonist side
        before, steps_before = parameters(algo), adam_steps(algo)
        algo.phase_iteration(phase, clip=0.2)
        after, steps_after = parameters(algo), adam_steps(algo)
    finally:
        algo.close()
    changed = {name for name in before if not torch.equal(before[name], after[name])}
    critic = trained_critic(algorithm, phase)
    assert changed == {f"{phase} policy"} | ({f"{critic} critic"} if critic else set())
    other = ADVERSARY if phase == PROTAGONIST else PROTAGONIST
    assert steps_after[other] == steps_before[other]
    assert set(algo.critics) == set(critics_of(algorithm))


def test_sc_rarl_adversary_phase_leaves_every_critic_parameter_unchanged() -> None:
    algo = RARL(dataclasses.replace(TINY, algorithm="sc-rarl"))
    try:
        critic_before = {k: v.clone() for k, v in algo.critics[PROTAGONIST].state_dict().items()}
        for _ in range(2):
            result = algo.phase_iteration(ADVERSARY, clip=0.2)
        assert "value_loss" not in result.metrics
        for key, value in algo.critics[PROTAGONIST].state_dict().items():
            assert torch.equal(value, critic_before[key]), key
        assert list(algo.critics) == [PROTAGONIST]
    finally:
        algo.close()


def _phase_policy(config: TrainConfig, phase: str) -> torch.Tensor:
    algo = RARL(config)
    try:
        algo.phase_iteration(phase, clip=0.2)
        policy = algo.protagonist if phase == PROTAGONIST else algo.adversary
        return torch.cat([p.detach().flatten() for p in policy.parameters()])
    finally:
        algo.close()


@pytest.mark.parametrize("phase", [PROTAGONIST, ADVERSARY])
def test_entropy_coefficients_apply_to_their_own_side_only(phase: str) -> None:
    own, other = ("entropy_coef", "adversary_entropy_coef")[:: 1 if phase == PROTAGONIST else -1]
    base = _phase_policy(TINY, phase)
    assert torch.equal(base, _phase_policy(dataclasses.replace(TINY, **{other: 0.5}), phase))
    assert not torch.equal(base, _phase_policy(dataclasses.replace(TINY, **{own: 0.5}), phase))


def test_phase_metrics_average_inner_iterations_and_pool_episodes() -> None:
    iterations = [
        PhaseIteration(
            {"policy_loss": 1.0, "rollout_s": 0.5}, torch.tensor([10.0, 20.0]), torch.tensor([5, 7])
        ),
        PhaseIteration(
            {"policy_loss": 3.0, "rollout_s": 0.25},
            torch.tensor([60.0], dtype=torch.float64),
            torch.tensor([9]),
        ),
    ]
    summary = summarize_phase(iterations)
    assert summary["policy_loss"] == 2.0
    assert summary["rollout_s"] == 0.75
    assert summary["train_return"] == 30.0  # over the 3 episodes, not the mean of the 2 means
    assert summary["train_length"] == 7.0 and summary["train_episodes"] == 3.0
    empty = summarize_phase([PhaseIteration({}, torch.zeros(0), torch.zeros(0, dtype=torch.int64))])
    assert math.isnan(empty["train_return"]) and empty["train_episodes"] == 0.0


# --- the Trainer ------------------------------------------------------------------------------------


@pytest.mark.parametrize("algorithm", RARL_ALGORITHMS)
def test_train_reports_both_phases_and_snapshots_both_roles(store_url: str, algorithm: str) -> None:
    config = dataclasses.replace(TINY, algorithm=algorithm, iterations_pro=2, curriculum="ps")
    results = train(config, store_url)

    steps = 64  # one rollout
    assert [(r.iteration, r.phase, r.timesteps) for r in results] == [
        (1, PROTAGONIST, 2 * steps),
        (1, ADVERSARY, 3 * steps),
        (2, PROTAGONIST, 5 * steps),
        (2, ADVERSARY, 6 * steps),
    ]
    store = SnapshotStore(store_url)
    for pro_result, adv_result in zip(results[::2], results[1::2], strict=True):
        assert pro_result.snapshots == ()
        assert {"policy_loss", "entropy", "approx_kl", "train_return", "steps_per_s"} <= (
            pro_result.metrics.keys() & adv_result.metrics.keys()
        )
        assert ("value_loss" in adv_result.metrics) == (algorithm != "sc-rarl")
        assert pro_result.metrics["adversary_iteration"] <= pro_result.iteration - 1
        protagonist, adversary = adv_result.snapshots
        assert (protagonist.role, adversary.role) == (PROTAGONIST, ADVERSARY)
        assert protagonist.timesteps == adversary.timesteps == adv_result.timesteps
        assert protagonist.train_return == pro_result.metrics["train_return"]
        assert adversary.train_return == adv_result.metrics["train_return"]
        policy, _ = load_policy(store, protagonist.uri)  # evaluation's reader: the plain env's dims
        assert (policy.obs_dim, policy.act_dim) == (11, 3)
        adversary_policy, obs_rms = load_adversary(store, adversary.uri)
        assert adversary_policy.act_dim == 2
        assert load_adversary(store, protagonist.uri)[0].state_dict().keys() == (
            adversary_policy.state_dict().keys()
        )
        assert obs_rms.count > adv_result.timesteps - 1  # the shared normaliser saw both phases


def test_the_default_force_is_the_envs_and_is_recorded(store_url: str) -> None:
    with Trainer(TINY, store_url) as trainer:
        assert trainer.algorithm.adversary_max_force == 5.0  # hopper's default (docs/envs.md)
        assert trainer.algorithm.state_tensors(ADVERSARY)[1]["adversary_max_force"] == "5.0"
    with Trainer(dataclasses.replace(TINY, adversary_max_force=7.5), store_url) as trainer:
        assert trainer.algorithm.adversary_max_force == 7.5


@pytest.mark.parametrize("curriculum", ["last_t", "ps"])
def test_curricula_draw_stored_adversaries(store_url: str, curriculum: str) -> None:
    config = dataclasses.replace(
        TINY, curriculum=curriculum, curriculum_last_t=2, chi=0.5, total_timesteps=5 * 128, epochs=1
    )
    with Trainer(config, store_url) as trainer:
        results = trainer.run_iterations(5)
        algo = trainer.algorithm
        assert isinstance(algo, RARL)
        pool = algo.curriculum.pool
    drawn = [int(r.metrics["adversary_iteration"]) for r in results if r.phase == PROTAGONIST]
    for k, j in enumerate(drawn, start=1):
        v = k - 1
        low = max(0, v - 1) if curriculum == "last_t" else math.ceil(0.5 * v)
        assert low <= j <= v
    assert sorted(pool) == ([4, 5] if curriculum == "last_t" else [0, 1, 2, 3, 4, 5])
    # the curriculum's adversary of an iteration is that iteration's adversary snapshot, same object
    adversary_snapshots = {s.iteration: s.uri for r in results for s in r.snapshots if s.role == ADVERSARY}
    for iteration in pool.keys() & adversary_snapshots.keys():
        assert pool[iteration] == adversary_snapshots[iteration]


def synthetic_adversary_batch(n: int = 16) -> PPOBatch:
    g = torch.Generator().manual_seed(0)
    return PPOBatch(
        obs=torch.randn(n, 11, generator=g),
        actions=torch.randn(n, 2, generator=g),
        logp_old=torch.randn(n, generator=g) - 3.0,
        advantages=torch.randn(n, generator=g),
        returns=torch.randn(n, generator=g),
    )


def state_of(trainer: Trainer) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    return trainer.algorithm.state_tensors(PROTAGONIST)


def assert_same_state(a: Trainer, b: Trainer) -> None:
    (tensors_a, metadata_a), (tensors_b, metadata_b) = state_of(a), state_of(b)
    assert metadata_a == metadata_b
    assert tensors_a.keys() == tensors_b.keys()
    for key, value in tensors_a.items():
        assert torch.equal(value, tensors_b[key]), key


@pytest.mark.parametrize(
    "algorithm, curriculum", [("rarl", "last_t"), ("sc-rarl", "ps"), ("acc-rarl", "none")]
)
def test_resume_restores_both_policies_critics_optimisers_and_curriculum(
    store_url: str, algorithm: str, curriculum: str
) -> None:
    config = dataclasses.replace(
        TINY, algorithm=algorithm, curriculum=curriculum, curriculum_last_t=2, total_timesteps=3 * 128
    )
    with Trainer(config, store_url) as uninterrupted:
        snapshot = uninterrupted.run_iterations(2)[-1].snapshots[0]
        assert snapshot.role == PROTAGONIST
        with Trainer(config, store_url, resume_uri=snapshot.uri) as resumed:
            a, b = uninterrupted.algorithm, resumed.algorithm
            assert isinstance(a, RARL) and isinstance(b, RARL)
            assert (b.iteration, b.timesteps) == (2, 256)
            assert_same_state(uninterrupted, resumed)
            assert b.curriculum.pool == a.curriculum.pool
            if curriculum != "none":
                assert b.curriculum.draw(b.rng) == a.curriculum.draw(a.rng)

            # the same update from both states gives the same state: Adam moments came back too
            batch = synthetic_adversary_batch()
            for algo in (a, b):
                ppo_update(
                    algo.adversary,
                    algo.critics.get(ADVERSARY),
                    algo.optimizers[ADVERSARY],
                    batch,
                    UpdateSettings(0.2, 2, 8, 0.0, 1.0),
                    generator=algo.generator,
                )
            assert_same_state(uninterrupted, resumed)

            results = resumed.run_iterations(5)
            assert [(r.iteration, r.phase) for r in results] == [(3, PROTAGONIST), (3, ADVERSARY)]
            assert resumed.done


def test_resume_with_another_critic_structure_is_refused(store_url: str) -> None:
    snapshot = train(TINY, store_url)[-1].snapshots[0]
    with pytest.raises(ValueError, match="algorithm"):
        Trainer(dataclasses.replace(TINY, algorithm="acc-rarl"), store_url, resume_uri=snapshot.uri)


def test_training_is_deterministic(store_url: str) -> None:
    config = dataclasses.replace(TINY, algorithm="acc-rarl", curriculum="last_t")
    first = [s.sha256 for r in train(config, store_url) for s in r.snapshots]
    second = [s.sha256 for r in train(config, store_url) for s in r.snapshots]
    assert first == second
