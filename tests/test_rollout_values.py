"""The critic's values of a rollout: block-wise normalisation and the two-thread split change no bit."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

from workers.algos import rollout
from workers.algos.networks import Critic
from workers.algos.normalizer import RunningMeanStd


def _normaliser(dim: int, rng: np.random.Generator) -> RunningMeanStd:
    rms = RunningMeanStd(dim)
    rms.update(rng.normal(1.0, 0.5, size=(64, dim)))
    return rms


@pytest.mark.parametrize("shape", [(1300, 3, 7), (5, 7), (7,), (0, 4, 7)])
def test_block_wise_normalisation_equals_one_pass(shape: tuple[int, ...]) -> None:
    rng = np.random.default_rng(0)
    rms = _normaliser(7, rng)
    obs = rng.normal(0.0, 20.0, size=shape)  # many values beyond the clip
    got = rollout.normalized_tensor(rms, obs)
    expected = torch.from_numpy(rms.normalize(obs).astype(np.float32))
    assert got.dtype == torch.float32 and got.shape == expected.shape
    assert torch.equal(got, expected)
    if obs.size:
        assert float(got.abs().max()) == 5.0


@pytest.mark.parametrize("threads", ["1", "2"])
def test_rollout_values_equal_the_critic_on_each_array(threads: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ORCH_ENV_THREADS", threads)
    rng = np.random.default_rng(1)
    rms = _normaliser(11, rng)
    critic = Critic(11, generator=torch.Generator().manual_seed(0))
    obs, next_obs = (torch.from_numpy(rng.normal(size=(700, 4, 11))) for _ in range(2))
    seen: list[str] = []
    forward = critic.forward

    def recording(x: torch.Tensor) -> torch.Tensor:
        seen.append(threading.current_thread().name)
        return forward(x)

    monkeypatch.setattr(critic, "forward", recording)
    values, next_values = rollout.rollout_values(critic, rms, obs, next_obs)
    with torch.no_grad():
        assert torch.equal(values, forward(torch.from_numpy(rms.normalize(obs.numpy()).astype(np.float32))))
        expected_next = forward(torch.from_numpy(rms.normalize(next_obs.numpy()).astype(np.float32)))
        assert torch.equal(next_values, expected_next)
    assert values.shape == (700, 4) and not values.requires_grad and not next_values.requires_grad
    helpers = [name for name in seen if name.startswith("orch-critic-values")]
    assert len(seen) == 2 and len(helpers) == (1 if threads == "2" else 0)


def test_a_failure_on_the_helper_thread_reaches_the_caller(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ORCH_ENV_THREADS", "2")
    rms = RunningMeanStd(3)
    critic = Critic(3)
    with pytest.raises(ValueError):
        rollout.rollout_values(critic, rms, torch.zeros(4, 2, 3), torch.zeros(4, 2, 5))  # wrong width
