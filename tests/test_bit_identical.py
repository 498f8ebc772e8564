"""Guard rail: training and evaluation stay bit-identical to the values recorded when this test was
written.

A short run of the thesis configuration (Hopper, PPO and RARL, the fast env path, two env processes)
is trained for 3 iterations, and a hash of everything its snapshot holds (networks, normaliser, Adam,
generators) and of its deterministic metrics is compared with a recorded one; so is the evaluation
of that snapshot on a fixed target. The runs go through the paths training uses: the fast Hopper
stepping, the hand-written update with the critic's steps in an env process, SC-RARL's update of a
policy alone, and the autograd update. A change that moves any bit of any of these fails here; a
change meant to alter the numbers must say so and re-record them.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest
import torch

from workers.algos.update import Backend
from workers.evaluate import SnapshotToEvaluate, evaluate
from workers.train import TrainConfig, Trainer

SHORT = {"num_envs": 16, "horizon": 64, "batch_size": 16, "epochs": 2, "snapshot_every": 3}
"""16 envs (two groups: two env processes) x 64 steps, 4 minibatches, 2 epochs"""
PPO = TrainConfig(**SHORT, total_timesteps=3 * 16 * 64, lr_schedule="linear", clip_schedule="linear")
RARL = TrainConfig(**SHORT, algorithm="rarl", total_timesteps=3 * 2 * 16 * 64)
SC_RARL = TrainConfig(**SHORT, algorithm="sc-rarl", total_timesteps=3 * 2 * 16 * 64, curriculum="last_t")
TIMES = ("steps_per_s", "rollout_s", "update_s")

RECORDED = {  # at c16c4c4, on Linux x86-64 with torch as installed
    "ppo": "9edb3b583729a00f88598bd570950f7e37562ab0ec581e0afa6287a3421566d6",
    "ppo-autograd": "65740810d7134daf5d75dfab622fd3610db2a5fb71366c77d12a79a4087c0034",
    "rarl": "6cb65aac3456d99a5100d22f8ff5c3552c97c3882c6bb57cf617dc4fb041397e",
    "sc-rarl": "56773734d1a432e3873871fbb857bb8138a363228f6d0493ba779ecefeb27dd6",
    "evaluation": "6ff18b88de5a8f411d975cdde79e804e8bfc10f1f9c169126e6f24f977f6b9e5",
}


def state_hash(
    tensors: dict[str, torch.Tensor], metadata: dict[str, str], metrics: list[dict], store_url: str
) -> str:
    """sha256 of the tensors' bytes, the metadata (the store's location taken out of the curriculum's
    uris) and the metrics other than times."""
    digest = hashlib.sha256()
    for name in sorted(tensors):
        tensor = tensors[name]
        digest.update(f"{name} {tensor.dtype} {tuple(tensor.shape)}".encode())
        digest.update(tensor.detach().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    digest.update(json.dumps(metadata, sort_keys=True).replace(store_url, "<store>").encode())
    kept = [{k: v for k, v in sorted(m.items()) if k not in TIMES} for m in metrics]
    digest.update(repr(kept).encode())
    return digest.hexdigest()


def run(config: TrainConfig, store_url: str, backend: Backend = "auto") -> tuple[str, str]:
    """Train `config` to its end (3 iterations) with the update's `backend`; (hash, uri of the last
    protagonist snapshot)."""
    with Trainer(config, store_url) as trainer:
        assert trainer.algorithm.vec_env.fast and trainer.algorithm.vec_env.processes == 2
        trainer.algorithm.backend = backend
        results = trainer.run_iterations(3)
        assert trainer.done
        tensors, metadata = trainer.algorithm.state_tensors("protagonist")
    uri = next(s.uri for s in results[-1].snapshots if s.role == "protagonist")
    return state_hash(tensors, metadata, [r.metrics for r in results], store_url), uri


@pytest.fixture
def two_env_processes(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ORCH_ENV_THREADS", "2")


@pytest.mark.usefixtures("two_env_processes")
def test_ppo_training_and_evaluation_are_unchanged(tmp_path: Path) -> None:
    store_url = f"file://{tmp_path / 'store'}"
    digest, uri = run(PPO, store_url)
    evaluation = evaluate(store_url, [SnapshotToEvaluate(1, uri)], "hopper?torso_mass=6", 3, 300)
    rows = [(e.seed, e.episode, e.return_.hex(), e.length, e.complete) for e in evaluation[0].episodes]
    assert digest == RECORDED["ppo"]
    assert hashlib.sha256(repr(rows).encode()).hexdigest() == RECORDED["evaluation"]


@pytest.mark.usefixtures("two_env_processes")
def test_ppo_training_by_autograd_is_unchanged(tmp_path: Path) -> None:
    assert run(PPO, f"file://{tmp_path / 'store'}", backend="autograd")[0] == RECORDED["ppo-autograd"]


@pytest.mark.usefixtures("two_env_processes")
@pytest.mark.parametrize("config", [RARL, SC_RARL], ids=lambda c: c.algorithm)
def test_rarl_training_is_unchanged(tmp_path: Path, config: TrainConfig) -> None:
    assert run(config, f"file://{tmp_path / 'store'}")[0] == RECORDED[config.algorithm]
