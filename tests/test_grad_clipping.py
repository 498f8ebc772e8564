"""`max_grad_norm`: each minibatch step's gradient, policy and critic together, clipped to a global
norm before Adam (SB3's `max_grad_norm`), on either backend; null, the default, clips nothing and
changes no bit."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from orchestrator.errors import SpecError
from orchestrator.grid.spec import parse_grid
from workers.algos import manual_update
from workers.algos import update as update_module
from workers.algos.batch import PPOBatch
from workers.algos.networks import Critic, GaussianPolicy
from workers.algos.update import UpdateSettings, plan_update, ppo_update
from workers.config import TrainConfig, recorded_config
from workers.train import Trainer

TINY = TrainConfig(num_envs=2, horizon=32, batch_size=16, epochs=2, total_timesteps=64, snapshot_every=1)
"""1 iteration of 2 envs x 32 steps: 2 epochs of 2 minibatches of 32"""

GRID = """\
name: clipped
source: hopper
train:
{extra}evaluate:
  targets: [hopper]
"""


def _recording_clip(monkeypatch: pytest.MonkeyPatch) -> dict[str, list[tuple[float, float, float]]]:
    """Wrap both backends' clipping as the update calls it: per backend, (max_norm, norm before,
    norm after) of each call."""
    calls: dict[str, list[tuple[float, float, float]]] = {"autograd": [], "manual": []}

    def global_norm(grads: list[torch.Tensor]) -> float:
        return float(torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads])))

    torch_clip = torch.nn.utils.clip_grad_norm_

    def recording_torch(params: list[torch.Tensor], max_norm: float) -> torch.Tensor:
        before = torch_clip(params, max_norm)
        calls["autograd"].append((max_norm, float(before), global_norm([p.grad for p in params])))
        return before

    manual_clip = manual_update.clip_global_norm

    def recording_manual(grads: list[torch.Tensor], max_norm: float) -> torch.Tensor:
        before = manual_clip(grads, max_norm)
        calls["manual"].append((max_norm, float(before), global_norm(grads)))
        return before

    monkeypatch.setattr(update_module.torch.nn.utils, "clip_grad_norm_", recording_torch)
    monkeypatch.setattr(manual_update, "clip_global_norm", recording_manual)
    return calls


def _assert_clipped(calls: list[tuple[float, float, float]], max_norm: float, steps: int) -> None:
    assert len(calls) == steps
    assert all(m == max_norm for m, _, _ in calls)
    assert any(before > max_norm for _, before, _ in calls)  # the norm does bind
    assert all(after <= max_norm * (1 + 1e-5) for _, _, after in calls)
    assert all(after == pytest.approx(min(before, max_norm), rel=1e-5) for _, before, after in calls)


@pytest.mark.parametrize("algorithm, phases", [("ppo", 1), ("acc-rarl", 2)])
def test_every_minibatch_step_is_clipped_to_the_norm(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, algorithm: str, phases: int
) -> None:
    """Training takes the manual backend, clipped; every step of every phase: 2 epochs x 2 minibatches."""
    calls = _recording_clip(monkeypatch)
    config = dataclasses.replace(TINY, algorithm=algorithm, max_grad_norm=0.05)
    with Trainer(config, f"file://{tmp_path}") as t:
        metrics = [r.metrics for r in t.run_iterations(1)]
    assert calls["autograd"] == []
    _assert_clipped(calls["manual"], 0.05, phases * 2 * 2)
    assert all(torch.isfinite(torch.tensor(m["approx_kl"])) for m in metrics)


def _learner_and_batch(seed: int = 0):
    torch.manual_seed(seed)
    policy, critic = GaussianPolicy(5, 2, (16, 16)), Critic(5, (16, 16))
    optimizer = torch.optim.Adam([*policy.parameters(), *critic.parameters()], lr=1e-3)
    g = torch.Generator().manual_seed(seed + 1)
    obs, actions = torch.randn(64, 5, generator=g), torch.randn(64, 2, generator=g)
    with torch.no_grad():
        logp = policy.distribution(obs).log_prob(actions).sum(-1)
    batch = PPOBatch(obs, actions, logp, torch.randn(64, generator=g), torch.randn(64, generator=g))
    return policy, critic, optimizer, batch


@pytest.mark.parametrize("backend", ["autograd", "manual"])
def test_both_backends_clip_every_step_of_policy_and_critic_together(
    monkeypatch: pytest.MonkeyPatch, backend: str
) -> None:
    calls = _recording_clip(monkeypatch)
    policy, critic, optimizer, batch = _learner_and_batch()
    settings = UpdateSettings(0.2, 2, 16, 0.0, 1.0, 0.1)
    ppo_update(policy, critic, optimizer, batch, settings, generator=torch.Generator(), backend=backend)
    _assert_clipped(calls[backend], 0.1, 2 * 4)
    assert calls["manual" if backend == "autograd" else "autograd"] == []


def test_the_manual_clip_is_torchs() -> None:
    g = torch.Generator().manual_seed(3)
    for scale in (1e-3, 1.0, 50.0):
        grads = [scale * torch.randn(n, generator=g) for n in (7, 130)]
        params = [torch.nn.Parameter(torch.zeros_like(t)) for t in grads]
        for p, t in zip(params, grads, strict=True):
            p.grad = t.clone()
        expected = torch.nn.utils.clip_grad_norm_(params, 0.5)
        assert torch.equal(manual_update.clip_global_norm(grads, 0.5), expected)
        for p, t in zip(params, grads, strict=True):
            torch.testing.assert_close(t, p.grad, rtol=1e-6, atol=0.0)


def test_a_clipped_update_cannot_run_the_critic_apart() -> None:
    policy, critic, optimizer, batch = _learner_and_batch()
    plan = plan_update(batch, UpdateSettings(0.2, 1, 16, 0.0, 1.0, 0.5), torch.Generator())
    with pytest.raises(ValueError, match="cannot run the critic apart"):
        manual_update.ManualRun(policy, critic, optimizer, plan, critic_apart=True)


def test_no_norm_leaves_the_update_as_it_was(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    calls = _recording_clip(monkeypatch)
    assert UpdateSettings.of(TINY, 0.2, 0.0).max_grad_norm is None
    with Trainer(TINY, f"file://{tmp_path}") as t:
        t.run_iterations(1)
    assert calls == {"autograd": [], "manual": []}


@pytest.mark.parametrize("backend", ["autograd", "manual"])
def test_a_norm_that_never_binds_changes_no_bit(backend: str) -> None:
    def trained(max_grad_norm: float | None) -> list[torch.Tensor]:
        policy, critic, optimizer, batch = _learner_and_batch()
        settings = UpdateSettings(0.2, 2, 16, 0.0, 1.0, max_grad_norm)
        g = torch.Generator().manual_seed(1)
        ppo_update(policy, critic, optimizer, batch, settings, generator=g, backend=backend)
        return [p.detach().clone() for p in (*policy.parameters(), *critic.parameters())]

    plain, huge, tight = trained(None), trained(1e6), trained(1e-3)
    assert all(torch.equal(a, b) for a, b in zip(plain, huge, strict=True))
    assert not all(torch.equal(a, b) for a, b in zip(plain, tight, strict=True))


def test_the_grid_takes_a_positive_norm_or_null_and_records_none_at_the_default() -> None:
    (run,) = parse_grid(GRID.format(extra="  max_grad_norm: 0.5\n"), "g.yaml").runs
    assert run.train_config().max_grad_norm == 0.5
    (plain,) = parse_grid(GRID.format(extra="  max_grad_norm: null\n"), "g.yaml").runs
    assert "max_grad_norm" not in recorded_config(plain.config)  # runs recorded before the key match
    assert plain.key != run.key
    for bad in ("0", "-1", "inf", "lots"):
        with pytest.raises(SpecError, match=r"train\.max_grad_norm"):
            parse_grid(GRID.format(extra=f"  max_grad_norm: {bad}\n"), "g.yaml")
