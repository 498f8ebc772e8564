import json
import struct
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load, save

from db.store import CorruptObjectError, SnapshotStore, encode_tensors
from workers.algos.networks import Critic, GaussianPolicy
from workers.algos.normalizer import RunningMeanStd
from workers.snapshot import (
    SnapshotFormatError,
    load_optimizer_state,
    load_policy,
    load_rng_state,
    optimizer_state,
    policy_from_state,
    policy_state,
    rng_state,
    write_snapshot,
)


def through_safetensors(tensors: dict[str, torch.Tensor], metadata: dict[str, str]):
    data = save(tensors, metadata=metadata)
    (header_len,) = struct.unpack("<Q", data[:8])
    return load(data), json.loads(data[8 : 8 + header_len])["__metadata__"]


def trained_policy(seed: int = 0) -> tuple[GaussianPolicy, RunningMeanStd]:
    policy = GaussianPolicy(11, 3, generator=torch.Generator().manual_seed(seed))
    with torch.no_grad():
        policy.log_std.copy_(torch.tensor([0.1, -0.2, 0.3]))
    rms = RunningMeanStd(11)
    rms.update(np.random.default_rng(seed).normal(size=(20, 11)))
    return policy, rms


def stepped_adam(seed: int) -> tuple[torch.optim.Adam, list[torch.nn.Module]]:
    policy = GaussianPolicy(11, 3, generator=torch.Generator().manual_seed(seed))
    critic = Critic(11, generator=torch.Generator().manual_seed(seed + 1))
    optimizer = torch.optim.Adam(
        [*policy.parameters(), *critic.parameters()], lr=1e-3, betas=(0.9, 0.999), eps=1e-5
    )
    return optimizer, [policy, critic]


def test_optimizer_state_roundtrip_is_exact() -> None:
    optimizer, (policy, critic) = stepped_adam(0)
    obs = torch.randn(16, 11, generator=torch.Generator().manual_seed(5))
    for _ in range(3):
        optimizer.zero_grad()
        (policy(obs).square().mean() + critic(obs).square().mean()).backward()
        optimizer.step()
    tensors, metadata = through_safetensors(*optimizer_state(optimizer))
    assert all(isinstance(v, str) for v in metadata.values())

    fresh, _ = stepped_adam(1)
    load_optimizer_state(fresh, tensors, metadata)

    saved, restored = optimizer.state_dict(), fresh.state_dict()
    assert restored["param_groups"] == saved["param_groups"]
    assert saved["state"].keys() == restored["state"].keys()
    for index, values in saved["state"].items():
        assert values.keys() == restored["state"][index].keys()
        for key, value in values.items():
            assert torch.equal(value, restored["state"][index][key]), (index, key)


def test_policy_roundtrip_is_exact() -> None:
    policy, rms = trained_policy()
    restored, restored_rms = policy_from_state(*through_safetensors(*policy_state(policy, rms)))
    assert (restored.obs_dim, restored.act_dim, restored.hidden) == (11, 3, (64, 64))
    for (name, a), (_, b) in zip(policy.state_dict().items(), restored.state_dict().items(), strict=True):
        assert torch.equal(a, b), name
    assert np.array_equal(restored_rms.mean, rms.mean) and np.array_equal(restored_rms.var, rms.var)
    assert restored_rms.count == rms.count
    assert not restored.training


def test_policy_state_with_prefix_keeps_roles_apart() -> None:
    protagonist, rms = trained_policy(0)
    adversary, adversary_rms = trained_policy(1)
    tensors, metadata = policy_state(protagonist, rms)
    adv_tensors, adv_metadata = policy_state(adversary, adversary_rms, prefix="adversary.")
    assert not tensors.keys() & adv_tensors.keys()
    restored, _ = policy_from_state(tensors | adv_tensors, metadata | adv_metadata, prefix="adversary.")
    assert torch.equal(restored.mean_net[0].weight, adversary.mean_net[0].weight)


def test_rng_roundtrip_continues_the_same_streams() -> None:
    generator, rng = torch.Generator().manual_seed(3), np.random.default_rng(3)
    torch.randn(5, generator=generator), rng.normal(size=5)
    tensors, metadata = through_safetensors(*rng_state(generator, rng))
    expected_torch, expected_numpy = torch.randn(4, generator=generator), rng.normal(size=4)

    other_generator, other_rng = torch.Generator().manual_seed(99), np.random.default_rng(99)
    load_rng_state(other_generator, other_rng, tensors, metadata)
    assert torch.equal(torch.randn(4, generator=other_generator), expected_torch)
    assert np.array_equal(other_rng.normal(size=4), expected_numpy)


def test_load_policy_from_store(store: SnapshotStore) -> None:
    policy, rms = trained_policy()
    stored = write_snapshot(store, *policy_state(policy, rms))
    restored, restored_rms = load_policy(store, stored.uri)
    obs = torch.randn(4, 11, generator=torch.Generator().manual_seed(0))
    assert torch.equal(restored.mean_action(obs), policy.mean_action(obs))
    assert np.array_equal(restored_rms.mean, rms.mean)


def test_snapshot_file_is_plain_safetensors(store: SnapshotStore) -> None:
    stored = write_snapshot(store, *policy_state(*trained_policy()))
    data = store.get(stored.uri)
    (header_len,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + header_len])  # a JSON header, then raw tensor bytes: no pickle
    assert header["__metadata__"]["format"] == "orch-snapshot-1"
    assert {"policy.log_std", "obs_rms.mean", "obs_rms.var", "obs_rms.count"} <= header.keys()


def test_corrupt_snapshot_is_refused(store: SnapshotStore) -> None:
    stored = write_snapshot(store, *policy_state(*trained_policy()))
    path = Path(stored.uri.removeprefix("file://"))
    data = bytearray(path.read_bytes())
    data[-1] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CorruptObjectError):
        load_policy(store, stored.uri)


@pytest.mark.parametrize("drop", ["format", "obs_dim", "obs_rms.mean", "policy.log_std"])
def test_incomplete_snapshot_is_a_format_error(drop: str) -> None:
    tensors, metadata = policy_state(*trained_policy())
    tensors.pop(drop, None)
    metadata.pop(drop, None)
    with pytest.raises(SnapshotFormatError):
        policy_from_state(tensors, metadata)


def test_encoding_is_deterministic_and_readable(store: SnapshotStore) -> None:
    tensors, metadata = policy_state(*trained_policy())
    shuffled_tensors = dict(reversed(list(tensors.items())))
    shuffled_metadata = dict(reversed(list(metadata.items())))
    data = encode_tensors(tensors, metadata)
    assert encode_tensors(shuffled_tensors, shuffled_metadata) == data
    assert write_snapshot(store, tensors, metadata) == write_snapshot(store, shuffled_tensors, metadata)

    loaded = load(data)
    assert loaded.keys() == tensors.keys()
    assert all(torch.equal(loaded[k], v) for k, v in tensors.items())
    _, stored_metadata = store.get_tensors(write_snapshot(store, tensors, metadata).uri)
    assert stored_metadata == metadata
