"""`max_grad_norm`: each minibatch step's gradient, policy and critic together, clipped to a global
norm before Adam (SB3's `max_grad_norm`); null, the default, clips nothing and changes no bit."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from orchestrator.errors import SpecError
from orchestrator.grid.spec import parse_grid
from workers.algos import update as update_module
from workers.algos.update import UpdateSettings, ppo_update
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


def _recording_clip(monkeypatch: pytest.MonkeyPatch) -> list[tuple[float, float, float]]:
    """Wrap torch's clip_grad_norm_ as the update calls it: (max_norm, norm before, norm after)."""
    calls: list[tuple[float, float, float]] = []
    original = torch.nn.utils.clip_grad_norm_

    def recording(params: list[torch.Tensor], max_norm: float) -> torch.Tensor:
        before = original(params, max_norm)
        after = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(p.grad) for p in params]))
        calls.append((max_norm, float(before), float(after)))
        return before

    monkeypatch.setattr(update_module.torch.nn.utils, "clip_grad_norm_", recording)
    return calls


@pytest.mark.parametrize("algorithm, phases", [("ppo", 1), ("acc-rarl", 2)])
def test_every_minibatch_step_is_clipped_to_the_norm(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, algorithm: str, phases: int
) -> None:
    calls = _recording_clip(monkeypatch)
    config = dataclasses.replace(TINY, algorithm=algorithm, max_grad_norm=0.05)
    with Trainer(config, f"file://{tmp_path}") as t:
        metrics = [r.metrics for r in t.run_iterations(1)]
    assert len(calls) == phases * 2 * 2  # every step of every phase: 2 epochs x 2 minibatches
    assert all(max_norm == 0.05 for max_norm, _, _ in calls)
    assert any(before > 0.05 for _, before, _ in calls)  # the tiny norm does bind
    assert all(after <= 0.05 * (1 + 1e-5) for _, _, after in calls)
    assert all(torch.isfinite(torch.tensor(m["approx_kl"])) for m in metrics)


def test_no_norm_leaves_the_update_as_it_was(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    calls = _recording_clip(monkeypatch)
    assert UpdateSettings.of(TINY, 0.2, 0.0).max_grad_norm is None
    with Trainer(TINY, f"file://{tmp_path}") as t:
        t.run_iterations(1)
    assert calls == []


def test_a_norm_that_never_binds_changes_no_bit() -> None:
    from workers.algos.batch import PPOBatch
    from workers.algos.networks import Critic, GaussianPolicy

    def trained(max_grad_norm: float | None) -> list[torch.Tensor]:
        torch.manual_seed(0)
        policy, critic = GaussianPolicy(5, 2, (16, 16)), Critic(5, (16, 16))
        optimizer = torch.optim.Adam([*policy.parameters(), *critic.parameters()], lr=1e-3)
        g = torch.Generator().manual_seed(1)
        obs, actions = torch.randn(64, 5, generator=g), torch.randn(64, 2, generator=g)
        with torch.no_grad():
            logp = policy.distribution(obs).log_prob(actions).sum(-1)
        batch = PPOBatch(obs, actions, logp, torch.randn(64, generator=g), torch.randn(64, generator=g))
        settings = UpdateSettings(0.2, 2, 16, 0.0, 1.0, max_grad_norm)
        ppo_update(policy, critic, optimizer, batch, settings, generator=g, backend="autograd")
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
