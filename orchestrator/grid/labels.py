"""Configurations and their labels: what tells the runs of a grid apart, seeds left out."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from typing import Any

from workers.config import RARL_ONLY_KEYS, with_added_defaults

OFF_BY_DEFAULT = {
    "entropy_coef": 0.0,
    "adversary_entropy_coef": 0.0,
    "curriculum": "none",
    "update_normalizer": "updated",
    "init_from": None,
}
"""values that mean "this feature is off": left out of labels"""


def configuration_key(config: Mapping[str, Any]) -> str:
    """A configuration is a run's resolved config without its seed: runs sharing it differ by seed."""
    return json.dumps({k: v for k, v in config.items() if k != "seed"}, sort_keys=True, default=str)


def _relevant(key: str, config: Mapping[str, Any]) -> bool:
    if config.get("algorithm") == "ppo" and key in RARL_ONLY_KEYS:
        return False
    if key == "chi":
        return config.get("curriculum") == "ps"
    if key == "curriculum_last_t":
        return config.get("curriculum") == "last_t"
    return OFF_BY_DEFAULT.get(key, object()) != config.get(key)


def configuration_labels(configs: Sequence[Mapping[str, Any]]) -> list[str]:
    """One label per config: the algorithm, then the grid axes that tell its configuration apart.

    E.g. "ppo clip=0.01", "rarl chi=0.3 curriculum=ps". Runs that differ only by seed share a label
    (the seed is not part of it). A key is left out where it does not apply (RARL keys for PPO, chi
    without the PS-Curriculum, ...), where it is off (an entropy coefficient of 0, no curriculum), and
    where it only follows the algorithm (a budget that differs between PPO and RARL but not within
    either). Distinct configurations that would still share a label are numbered "#1", "#2", ...
    Linear in the number of configs.
    """
    keys_of = [configuration_key(c) for c in configs]
    unique: dict[str, Mapping[str, Any]] = {}
    for key, config in zip(keys_of, configs, strict=True):
        unique.setdefault(key, config)
    by_label: dict[str, list[str]] = {}
    for key, label in zip(unique, _labels(list(unique.values())), strict=True):
        by_label.setdefault(label, []).append(key)
    final: dict[str, str] = {}
    for label, keys in by_label.items():
        if len(keys) == 1:
            final[keys[0]] = label
        else:
            final.update({key: f"{label} #{i}" for i, key in enumerate(keys, 1)})
    return [final[key] for key in keys_of]


def _labels(configs: Sequence[Mapping[str, Any]]) -> list[str]:
    configs = [with_added_defaults(c) for c in configs]

    def value(c: Mapping[str, Any], k: str) -> str:
        return json.dumps(c.get(k), default=str)

    keys = sorted({k for c in configs for k in c} - {"seed", "algorithm"})
    varying = [k for k in keys if len({value(c, k) for c in configs}) > 1]
    by_algorithm: dict[str, list[Mapping[str, Any]]] = {}
    for c in configs:
        by_algorithm.setdefault(str(c.get("algorithm")), []).append(c)
    follows_algorithm = {
        k for k in varying if all(len({value(c, k) for c in group}) == 1 for group in by_algorithm.values())
    }
    labels = []
    for c in configs:
        parts = [str(c.get("algorithm", "?"))]
        for k in varying:
            if k in follows_algorithm or not _relevant(k, c):
                continue
            v = c.get(k)
            if k == "init_from":
                parts.append(f"from={init_label(v) if isinstance(v, Mapping) else v}")
            else:
                parts.append(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}")
        labels.append(" ".join(parts))
    return labels


def init_label(ref: Mapping[str, Any]) -> str:
    """A run config's `init_from` in short: EXP@last, EXP@150, EXP@best:TARGET (+adam: its Adam state)."""
    iteration = ref.get("iteration")
    if isinstance(iteration, dict):
        iteration = f"best:{iteration.get('best_on')}"
    return f"{ref.get('experiment')}@{iteration}{'' if ref.get('fresh_optimizer', True) else '+adam'}"
