"""Named target sets (`configs/targets/*.yaml`) and the expansion of target entries into names.

A target entry is what a grid's `evaluate.targets` list holds: `{env: base, param: value-or-list}`;
list-valued parameters expand into one target per value (Cartesian product when several are lists).
A set file is `{name: ..., description: ..., targets: [entry, ...]}`; its name is its file's stem.
"""

from __future__ import annotations

import itertools
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from workers import strict_yaml
from workers.envs.errors import EnvParamError, shown
from workers.envs.names import canonical_name

_SET_NAME = re.compile(r"[A-Za-z0-9_-]{1,128}")
MAX_TARGETS = 10_000
"""targets one entry may expand to: each is evaluated for every snapshot of the grid"""
_SET_KEYS = {"name", "description", "targets"}


class TargetSetError(EnvParamError):
    """A target set file is malformed; the message names the file and the key."""


@dataclass(frozen=True)
class TargetSet:
    """One named set of target envs."""

    name: str
    description: str
    targets: tuple[dict[str, Any], ...]
    """Raw entries, as in the file."""
    names: tuple[str, ...]
    """Canonical names the entries expand to, in order, without duplicates."""
    path: Path


def expand_target_entry(entry: Mapping[str, Any]) -> list[str]:
    """Canonical names of one entry; raises EnvParamError naming the env and the parameter.

    `{env: hopper, torso_mass: [1, 2], gravity_scale: 1.5}` ->
    `["hopper?gravity_scale=1.5&torso_mass=1", "hopper?gravity_scale=1.5&torso_mass=2"]`.
    """
    if not isinstance(entry, Mapping):
        raise EnvParamError(f"a target entry must be a mapping like {{env: hopper}} (got {shown(entry)})")
    if "env" not in entry:
        keys = shown(", ".join(map(str, entry)) or "nothing")
        raise EnvParamError(f"a target entry needs an 'env' key (got {keys})")
    base = entry["env"]
    axes: list[tuple[str, list[Any]]] = []
    for key, value in entry.items():
        if key == "env":
            continue
        values = list(value) if isinstance(value, list | tuple) else [value]
        if not values:
            raise EnvParamError(f"{base}: {key} is an empty list")
        axes.append((key, values))
    count = math.prod(len(values) for _, values in axes)
    if count > MAX_TARGETS:
        raise EnvParamError(
            f"{shown(base)}: the entry expands to {count:,} targets, more than {MAX_TARGETS:,}"
        )
    names: list[str] = []
    for combination in itertools.product(*(values for _, values in axes)):
        params = {key: v for (key, _), v in zip(axes, combination, strict=True)}
        names.append(canonical_name(base, params))
    return list(dict.fromkeys(names))


def expand_targets(
    entries: Sequence[Mapping[str, Any]],
    target_sets: Mapping[str, Sequence[Mapping[str, Any]]],
) -> list[str]:
    """Canonical names of a target list whose items are entries or `{set: NAME}` includes.

    Order is kept and duplicates dropped; an unknown set name is an EnvParamError.
    """
    names: list[str] = []
    for entry in entries:
        if isinstance(entry, Mapping) and "set" in entry:
            if set(entry) != {"set"}:
                raise EnvParamError(f"a set include takes only the 'set' key (got {shown(dict(entry))})")
            set_name = entry["set"]
            if set_name not in target_sets:
                known = ", ".join(sorted(target_sets)) or "none"
                raise EnvParamError(f"unknown target set {shown(set_name)} (known: {known})")
            for included in target_sets[set_name]:
                names.extend(expand_target_entry(included))
        else:
            names.extend(expand_target_entry(entry))
    return list(dict.fromkeys(names))


def read_target_set(path: Path) -> TargetSet:
    """Read and validate one set file; raises TargetSetError naming the file."""
    try:
        doc = strict_yaml.load(path.read_text())
    except (OSError, UnicodeDecodeError, strict_yaml.StrictYAMLError) as e:
        raise TargetSetError(f"{path}: cannot read target set: {strict_yaml.shorten(str(e), 200)}") from None
    if not isinstance(doc, dict):
        raise TargetSetError(f"{path}: a target set is a mapping with 'name' and 'targets'")
    unknown = sorted(set(map(str, doc)) - _SET_KEYS)
    if unknown:
        nearest = strict_yaml.nearest(unknown[0], _SET_KEYS)
        raise TargetSetError(
            f"{path}: unknown key {shown(unknown[0])} (allowed: description, name, targets)"
            + (f"; did you mean {nearest}?" if nearest else "")
        )
    name = doc.get("name", path.stem)
    if not isinstance(name, str) or not _SET_NAME.fullmatch(name) or name != path.stem:
        raise TargetSetError(
            f"{path}: 'name' must equal the file name {path.stem!r} (letters, digits, - and _)"
        )
    description = doc.get("description", "")
    if not isinstance(description, str):
        raise TargetSetError(f"{path}: 'description' must be a string")
    targets = doc.get("targets")
    if not isinstance(targets, list) or not targets:
        raise TargetSetError(f"{path}: 'targets' must be a non-empty list of entries")
    names: list[str] = []
    for i, entry in enumerate(targets):
        try:
            names.extend(expand_target_entry(entry))
        except EnvParamError as e:
            raise TargetSetError(f"{path}: targets[{i}]: {e}") from e
    return TargetSet(
        name=name,
        description=description,
        targets=tuple(dict(t) for t in targets),
        names=tuple(dict.fromkeys(names)),
        path=path,
    )


def read_target_sets(directory: Path) -> list[TargetSet]:
    """Every `*.yaml` set in `directory`, sorted by name; a missing directory has none."""
    if not directory.is_dir():
        return []
    return [read_target_set(p) for p in sorted(directory.glob("*.yaml"))]


def load_target_sets(directory: Path) -> dict[str, list[dict[str, Any]]]:
    """Set name -> its raw target entries, for grids that include sets by name."""
    return {s.name: [dict(t) for t in s.targets] for s in read_target_sets(directory)}


def default_sets_dir() -> Path:
    """`configs/targets` of the working directory if there is one, else the repository's."""
    here = Path.cwd() / "configs" / "targets"
    if here.is_dir():
        return here
    return Path(__file__).resolve().parents[2] / "configs" / "targets"
