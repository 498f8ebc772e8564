"""Snapshots as single safetensors files: tensors plus string metadata, never pickle.

Layout of a snapshot written by PPO (other algorithms add their own prefixed entries):

    policy.<param>              policy weights                     } what evaluation reads
    obs_rms.{mean,var,count}    observation normaliser (float64)   } (`load_policy`)
    critic.<param>              critic weights
    optimizer.state.<i>.<key>   Adam moments and step of parameter i
    reward_rms.{mean,var,count} running variance of the discounted return (reward_normalizer: return)
    rng.torch                   torch generator state (uint8)
    metadata: format, obs_dim, act_dim, hidden, activation (only where not tanh),
              optimizer.{param_groups,state_scalars}, rng.numpy (JSON),
              algorithm, role, iteration, timesteps, config (JSON of the TrainConfig)
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import torch
from torch import nn

from db.store import SnapshotStore, StoredObject
from workers.algos.adam import AnyAdam
from workers.algos.networks import GaussianPolicy
from workers.algos.normalizer import RunningMeanStd
from workers.algos.policy_spec import PolicySpec

SNAPSHOT_FORMAT = "orch-snapshot-1"

Tensors = dict[str, torch.Tensor]
Metadata = dict[str, str]


class SnapshotFormatError(ValueError):
    """A snapshot lacks entries it should have, or has entries that do not fit the model."""


def module_tensors(module: nn.Module, prefix: str) -> Tensors:
    return {f"{prefix}.{name}": t.detach().clone() for name, t in module.state_dict().items()}


def load_module_tensors(module: nn.Module, tensors: Tensors, prefix: str) -> None:
    """Load `<prefix>.<name>` entries into `module`; every parameter must be present."""
    start = prefix + "."
    state = {k[len(start) :]: v for k, v in tensors.items() if k.startswith(start)}
    missing = sorted(set(module.state_dict()) - set(state))
    if missing:
        raise SnapshotFormatError(f"snapshot has no {start}{missing[0]} (and {len(missing) - 1} more)")
    module.load_state_dict(state, strict=True)


def policy_state(
    policy: GaussianPolicy, obs_rms: RunningMeanStd, prefix: str = ""
) -> tuple[Tensors, Metadata]:
    """What evaluation needs: weights, normaliser and the architecture, under `<prefix>policy.` etc."""
    tensors = module_tensors(policy, f"{prefix}policy")
    tensors.update({f"{prefix}obs_rms.{k}": v for k, v in obs_rms.state_tensors().items()})
    metadata = {
        "format": SNAPSHOT_FORMAT,
        f"{prefix}obs_dim": str(policy.obs_dim),
        f"{prefix}act_dim": str(policy.act_dim),
        f"{prefix}hidden": json.dumps(list(policy.hidden)),
    }
    activation = policy.spec.activation
    if activation != "tanh":  # ppo1's, and what snapshots without the key hold
        metadata[f"{prefix}activation"] = activation
    return tensors, metadata


def policy_from_state(
    tensors: Tensors, metadata: Metadata, prefix: str = ""
) -> tuple[GaussianPolicy, RunningMeanStd]:
    """Rebuild the policy and normaliser that `policy_state` wrote; the policy is in eval mode."""
    if metadata.get("format") != SNAPSHOT_FORMAT:
        raise SnapshotFormatError(
            f"unknown snapshot format {metadata.get('format')!r}, expected {SNAPSHOT_FORMAT}"
        )
    try:
        obs_dim = int(metadata[f"{prefix}obs_dim"])
        act_dim = int(metadata[f"{prefix}act_dim"])
        hidden = tuple(int(h) for h in json.loads(metadata[f"{prefix}hidden"]))
        activation = metadata.get(f"{prefix}activation", "tanh")
        rms_tensors = {k: tensors[f"{prefix}obs_rms.{k}"] for k in ("mean", "var", "count")}
    except KeyError as exc:
        raise SnapshotFormatError(f"snapshot has no {exc.args[0]}") from exc
    try:
        policy = GaussianPolicy.from_spec(PolicySpec(obs_dim, act_dim, hidden, activation))
    except ValueError as exc:
        raise SnapshotFormatError(f"snapshot holds no policy this version can build: {exc}") from exc
    load_module_tensors(policy, tensors, f"{prefix}policy")
    policy.eval()
    return policy, RunningMeanStd.from_tensors(rms_tensors)


def normalizer_from_tensors(tensors: Tensors, prefix: str = "") -> RunningMeanStd:
    """The normaliser stored as `<prefix>obs_rms.{mean,var,count}`."""
    try:
        return RunningMeanStd.from_tensors(
            {k: tensors[f"{prefix}obs_rms.{k}"] for k in ("mean", "var", "count")}
        )
    except KeyError as exc:
        raise SnapshotFormatError(f"snapshot has no {exc.args[0]}") from exc


def optimizer_state(optimizer: AnyAdam, prefix: str = "optimizer") -> tuple[Tensors, Metadata]:
    """Flatten `optimizer.state_dict()`: per-parameter tensors as `<prefix>.state.<i>.<key>`,
    non-tensor per-parameter values and the param groups as JSON metadata."""
    state_dict = optimizer.state_dict()
    tensors: Tensors = {}
    scalars: dict[str, dict[str, Any]] = {}
    for index, param_state in state_dict["state"].items():
        for key, value in param_state.items():
            if isinstance(value, torch.Tensor):
                tensors[f"{prefix}.state.{index}.{key}"] = value.detach().clone()
            else:
                scalars.setdefault(str(index), {})[key] = value
    metadata = {
        f"{prefix}.param_groups": json.dumps(state_dict["param_groups"]),
        f"{prefix}.state_scalars": json.dumps(scalars),
    }
    return tensors, metadata


def load_optimizer_state(
    optimizer: AnyAdam, tensors: Tensors, metadata: Metadata, prefix: str = "optimizer"
) -> None:
    try:
        saved_groups = json.loads(metadata[f"{prefix}.param_groups"])
        scalars = json.loads(metadata[f"{prefix}.state_scalars"])
    except KeyError as exc:
        raise SnapshotFormatError(f"snapshot has no {exc.args[0]}") from exc
    live_groups = optimizer.state_dict()["param_groups"]
    if len(saved_groups) != len(live_groups):
        raise SnapshotFormatError(
            f"snapshot optimizer has {len(saved_groups)} param groups, expected {len(live_groups)}"
        )
    # JSON turned tuples (Adam's betas) into lists; give values back the type the optimiser uses.
    groups = [
        {k: tuple(v) if isinstance(live.get(k), tuple) else v for k, v in saved.items()}
        for saved, live in zip(saved_groups, live_groups, strict=True)
    ]
    state: dict[int, dict[str, Any]] = {int(i): dict(values) for i, values in scalars.items()}
    start = f"{prefix}.state."
    for name, tensor in tensors.items():
        if name.startswith(start):
            index, key = name[len(start) :].split(".", 1)
            state.setdefault(int(index), {})[key] = tensor.clone()
    optimizer.load_state_dict({"state": state, "param_groups": groups})


def rng_state(generator: torch.Generator, rng: np.random.Generator) -> tuple[Tensors, Metadata]:
    return {"rng.torch": generator.get_state()}, {"rng.numpy": json.dumps(rng.bit_generator.state)}


def load_rng_state(
    generator: torch.Generator, rng: np.random.Generator, tensors: Tensors, metadata: Metadata
) -> None:
    try:
        generator.set_state(tensors["rng.torch"])
        rng.bit_generator.state = json.loads(metadata["rng.numpy"])
    except KeyError as exc:
        raise SnapshotFormatError(f"snapshot has no {exc.args[0]}") from exc


def write_snapshot(store: SnapshotStore, tensors: Tensors, metadata: Metadata) -> StoredObject:
    """Store one snapshot file; the same contents always give the same object."""
    return store.put_tensors(dict(tensors), dict(metadata))


def load_policy(store: SnapshotStore, uri: str) -> tuple[GaussianPolicy, RunningMeanStd]:
    """The policy (eval mode) and frozen observation normaliser of the snapshot at `uri`."""
    tensors, metadata = store.get_tensors(uri)
    return policy_from_state(tensors, metadata)
