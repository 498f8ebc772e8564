"""Starting a run from another run's snapshot (the grid's `init_from:`): what carries over, and whether
a snapshot fits the run it would start.

A fine-tuned run takes the snapshot's protagonist policy, its critic and its observation normaliser
(statistics included: they go on being updated on the new env), and with `fresh_optimizer: false` its
Adam moments too. Everything else starts as a run from scratch would: iteration 0, the lr and clip
schedules from their first iteration, the run's own seed for sampling and envs, a fresh adversary
for the RARL family.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

from workers.algos.adam import AnyAdam
from workers.algos.networks import Critic, GaussianPolicy
from workers.algos.normalizer import RunningMeanStd
from workers.snapshot import (
    SNAPSHOT_FORMAT,
    Metadata,
    Tensors,
    load_module_tensors,
    load_optimizer_state,
    normalizer_from_tensors,
)

PARTS = ("policy", "critic", "obs_rms")
"""the snapshot entries every start takes (by prefix)"""


def expected_shapes(obs_dim: int, act_dim: int) -> dict[str, tuple[int, ...]]:
    """The shape of every policy, critic and normaliser entry a run on this env builds."""
    shapes: dict[str, tuple[int, ...]] = {}
    for prefix, module in (("policy", GaussianPolicy(obs_dim, act_dim)), ("critic", Critic(obs_dim))):
        shapes.update({f"{prefix}.{k}": tuple(v.shape) for k, v in module.state_dict().items()})
    shapes.update({"obs_rms.mean": (obs_dim,), "obs_rms.var": (obs_dim,), "obs_rms.count": (1,)})
    return shapes


def init_problem(
    tensors: Mapping[str, torch.Tensor],
    metadata: Mapping[str, str],
    obs_dim: int,
    act_dim: int,
    *,
    fresh_optimizer: bool,
) -> str | None:
    """Why this snapshot cannot start a run on an env of these dimensions; None when it can."""
    if metadata.get("format") != SNAPSHOT_FORMAT:
        return f"it is not a training snapshot (format {metadata.get('format')!r})"
    if not any(k.startswith("policy.") for k in tensors):
        return "it holds no protagonist policy"
    have_obs, have_act = metadata.get("obs_dim"), metadata.get("act_dim")
    if (have_obs, have_act) != (str(obs_dim), str(act_dim)):
        return (
            f"its policy takes {have_obs} observations and gives {have_act} actions; "
            f"the run's env has {obs_dim} and {act_dim}"
        )
    if metadata.get("activation", "tanh") != "tanh":
        return f"its policy uses {metadata['activation']} activations; a run builds tanh ones"
    expected = expected_shapes(obs_dim, act_dim)
    for name, shape in expected.items():
        if name not in tensors:
            return f"it has no {name}"
        if tuple(tensors[name].shape) != shape:
            have = list(tensors[name].shape)
            return f"its {name} is {have}, a run's is {list(shape)} (another network shape)"
    extra = sorted(k for k in tensors if k.split(".", 1)[0] in ("policy", "critic") and k not in expected)
    if extra:
        return f"its networks have entries a run's do not ({extra[0]}: another network shape)"
    if not fresh_optimizer and "optimizer.param_groups" not in metadata:
        return "it has no optimizer state (use fresh_optimizer: true)"
    return None


def start_parts(
    tensors: Tensors, metadata: Metadata, policy: GaussianPolicy, *, fresh_optimizer: bool
) -> tuple[Tensors, Metadata]:
    """The entries of the snapshot a run with this protagonist `policy` takes (the protagonist's
    optimizer too unless `fresh_optimizer`); SnapshotFormatError if the snapshot does not fit it."""
    from workers.snapshot import SnapshotFormatError

    problem = init_problem(tensors, metadata, policy.obs_dim, policy.act_dim, fresh_optimizer=fresh_optimizer)
    if problem is not None:
        raise SnapshotFormatError(f"the snapshot cannot start this run: {problem}")
    keep = PARTS if fresh_optimizer else (*PARTS, "optimizer")
    picked = {k: v for k, v in tensors.items() if k.split(".", 1)[0] in keep}
    meta = {k: v for k, v in metadata.items() if k.startswith("optimizer.")} if not fresh_optimizer else {}
    return picked, meta


def load_start(
    policy: GaussianPolicy,
    critic: Critic,
    optimizer: AnyAdam,
    tensors: Tensors,
    metadata: Metadata,
    *,
    fresh_optimizer: bool,
) -> RunningMeanStd:
    """Load the start's protagonist policy and critic into these modules (and its Adam into `optimizer`
    unless `fresh_optimizer`); returns its normaliser. SnapshotFormatError if the snapshot does not fit."""
    tensors, metadata = start_parts(tensors, metadata, policy, fresh_optimizer=fresh_optimizer)
    load_module_tensors(policy, tensors, "policy")
    load_module_tensors(critic, tensors, "critic")
    if "optimizer.param_groups" in metadata:
        load_optimizer_state(optimizer, tensors, metadata)
    return normalizer_from_tensors(tensors)
