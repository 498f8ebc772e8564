"""Guard rail: training and evaluation stay bit-identical to the values recorded when this test was
written.

A short run of the thesis configuration (Hopper, PPO and RARL, the fast env path, two env processes)
is trained for 3 iterations, and a hash of everything its snapshot holds (networks, normaliser, Adam,
generators) and of its deterministic metrics is compared with a recorded one; so is the evaluation
of that snapshot on a fixed target. The runs go through the paths training uses: the fast Hopper
stepping, the hand-written update with the critic's steps in an env process, SC-RARL's update of a
policy alone, and the autograd update. A change that moves any bit of any of these fails here; a
change meant to alter the numbers must say so and re-record them.

The bits depend on the platform as well as on the code (MuJoCo's and numpy's arithmetic, torch's
CPU kernels), so the hashes are recorded per platform fingerprint. On a platform with no record
the test trains twice and requires the two to agree to the bit, and prints the hashes to record
(`pytest -s`).
"""

from __future__ import annotations

import hashlib
import json
import platform
from collections.abc import Callable
from functools import cache
from pathlib import Path

import mujoco
import numpy
import pytest
import torch

from workers.algos.update import Backend
from workers.config import TrainConfig
from workers.evaluate import evaluate
from workers.jobs import SnapshotToEvaluate
from workers.train import Trainer

SHORT = {"num_envs": 16, "horizon": 64, "batch_size": 16, "epochs": 2, "snapshot_every": 3}
"""16 envs (two groups: two env processes) x 64 steps, 4 minibatches, 2 epochs"""
PPO = TrainConfig(**SHORT, total_timesteps=3 * 16 * 64, lr_schedule="linear", clip_schedule="linear")
RARL = TrainConfig(**SHORT, algorithm="rarl", total_timesteps=3 * 2 * 16 * 64)
SC_RARL = TrainConfig(**SHORT, algorithm="sc-rarl", total_timesteps=3 * 2 * 16 * 64, curriculum="last_t")
TIMES = ("steps_per_s", "rollout_s", "update_s")

RECORDED: dict[str, dict[str, str]] = {
    # recorded at c16c4c4's numbers, re-recorded when MuJoCo 4.2 moved them
    "AMD EPYC, x86_64, AVX2, torch 2.13.0+cpu, numpy 2.4, mujoco 4.2": {
        "ppo": "f4527543cb2806fcad6bcef9198eaf803e66e2cb2bcb66eea37c33caa4eb6033",
        "ppo-autograd": "6f5bb3f98066412552091cd98ed1e024d58f5ba887917913cecdf36664c1b320",
        "rarl": "a7407833baad9a32a9ce155aad34586700834836ff60ab69be17b91a6117465b",
        "sc-rarl": "5f5256e5042a35599ca19d26e6b0218812135d10ba24bab842705c7a46311d66",
        "evaluation": "76fbf5ae076158af3bb2d712fe06379662ea2c39698a6a705816dffcc1f4c02b",
    },
}


def _minor(version: str) -> str:
    return ".".join(version.split(".")[:2])


@cache
def platform_fingerprint() -> str:
    """What the recorded bits depend on besides the code: CPU, its vector unit as torch uses it,
    and the versions of torch, numpy and MuJoCo."""
    cpu = platform.processor() or platform.machine()
    try:
        names = [ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                 if ln.startswith("model name")]  # fmt: skip
        cpu = names[0] if names else cpu
    except OSError:
        pass
    return ", ".join((
        cpu, platform.machine(), torch.backends.cpu.get_cpu_capability(), f"torch {torch.__version__}",
        f"numpy {_minor(numpy.__version__)}", f"mujoco {_minor(mujoco.__version__)}",
    ))  # fmt: skip


def check(compute: Callable[[int], dict[str, str]]) -> None:
    """`compute(attempt)` gives named hashes: each equal to this platform's record or, where there is
    none, to a second computation's (and printed, to be recorded)."""
    digests = compute(0)
    recorded = RECORDED.get(platform_fingerprint(), {})
    if all(name in recorded for name in digests):
        assert digests == {name: recorded[name] for name in digests}, platform_fingerprint()
        return
    print(f"\nnot recorded for {platform_fingerprint()!r}: {digests}")
    assert compute(1) == digests, f"two identical runs differ on {platform_fingerprint()}"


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
    def ppo_and_evaluation(attempt: int) -> dict[str, str]:
        store_url = f"file://{tmp_path / str(attempt) / 'store'}"
        digest, uri = run(PPO, store_url)
        evaluation = evaluate(store_url, [SnapshotToEvaluate(1, uri)], "hopper?torso_mass=6", 3, 300)
        rows = [(e.seed, e.episode, e.return_.hex(), e.length, e.complete) for e in evaluation[0].episodes]
        return {"ppo": digest, "evaluation": hashlib.sha256(repr(rows).encode()).hexdigest()}

    check(ppo_and_evaluation)


@pytest.mark.usefixtures("two_env_processes")
def test_ppo_training_by_autograd_is_unchanged(tmp_path: Path) -> None:
    check(lambda n: {"ppo-autograd": run(PPO, f"file://{tmp_path / str(n)}", backend="autograd")[0]})


@pytest.mark.usefixtures("two_env_processes")
@pytest.mark.parametrize("config", [RARL, SC_RARL], ids=lambda c: c.algorithm)
def test_rarl_training_is_unchanged(tmp_path: Path, config: TrainConfig) -> None:
    check(lambda n: {config.algorithm: run(config, f"file://{tmp_path / str(n)}")[0]})


def test_the_fingerprint_names_cpu_vector_unit_and_versions() -> None:
    parts = platform_fingerprint().split(", ")
    assert len(parts) == 6 and parts[3].startswith("torch ") and parts[5].startswith("mujoco ")
