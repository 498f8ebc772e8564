"""Grid files: parse, validate (every error names the file and the key), expand into runs and targets."""

from __future__ import annotations

import functools
import hashlib
import itertools
import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from db.models import PROTOCOL
from orchestrator.errors import SpecError
from orchestrator.grid.init_from import InitRef, parse_init_from
from orchestrator.grid.keys import EVALUATE_KEYS, GridLimits
from orchestrator.grid.reading import (
    NAME_RE,
    boolean,
    check_value,
    header,
    read_file,
    read_mapping,
    refuse_unavailable,
    refuse_unknown,
)
from workers import strict_yaml
from workers.config import (
    KeySpec,
    TrainConfig,
    adversary_timesteps_of,
    cross_key_problems,
    grid_keys,
    iteration_timesteps_of,
    iterations_of,
    protagonist_timesteps_of,
    recorded_config,
)

BUILTIN_TARGET_SETS = Path(__file__).resolve().parents[2] / "configs" / "targets"

TRAIN_KEYS: dict[str, KeySpec] = grid_keys()
"""the grid's `train:` keys, as `workers.config.TrainConfig` declares them"""

TOP_KEYS = {"name", "description", "source", "train", "variants", "evaluate", "init_from"}
INIT_FROM = "init_from"
"""the grid key (top level, or in a variant) that starts its runs from a stored snapshot"""


@dataclass(frozen=True)
class RunSpec:  # not slotted: caches its iteration count
    key: str
    config: dict[str, Any]
    init_from: InitRef | None = None
    """where the run starts (`orchestrator.grid.init_from`); None: from scratch. The config holds it too
    (`config["init_from"]`), so a fine-tuned run and its from-scratch twin are two runs"""

    @property
    def algorithm(self) -> str:
        return str(self.config["algorithm"])

    @property
    def clip(self) -> float:
        return float(self.config["clip"])

    @property
    def seed(self) -> int:
        return int(self.config["seed"])

    @functools.cached_property
    def total_iterations(self) -> int:
        """As the training job counts them (an RARL iteration is a protagonist and an adversary phase)."""
        return iterations_of(self.config)

    @property
    def total_timesteps(self) -> int:
        return iteration_timesteps_of(self.config) * self.total_iterations

    @property
    def protagonist_timesteps(self) -> int:
        """env steps of the protagonist's rollouts (all of a PPO run's)"""
        return protagonist_timesteps_of(self.config) * self.total_iterations

    @property
    def adversary_timesteps(self) -> int:
        """env steps of the adversary's rollouts (RARL family; 0 for PPO)"""
        return adversary_timesteps_of(self.config) * self.total_iterations

    def train_config(self) -> TrainConfig:
        """The config as the training job takes it."""
        return TrainConfig.from_dict(self.config)

    @property
    def snapshots(self) -> int:
        n = self.total_iterations
        every = self.config["snapshot_every"]
        return n // every + (0 if n % every == 0 else 1)


BUDGET_KEY = re.compile(r"e(?P<episodes>\d+)-s(?P<steps>\d+)-(?P<mode>det|sto)")
"""evaluations.budget of a requested evaluation (`Budget.key`)"""


@dataclass(frozen=True)
class Budget:
    """How an evaluation is run: the experiment's own protocol (its `evaluate:` section), a request's
    (`orch select`'s validation, a study's held-out targets), each with its purpose."""

    episodes: int
    """episodes per snapshot and target (one env seed each)"""
    steps_per_seed: int
    """the most env steps an episode runs"""
    deterministic: bool
    """the policy's mean action (True) or a sampled one"""
    purpose: str = PROTOCOL
    """evaluations.purpose: PROTOCOL, or what a request is for ('validation', 'heldout')"""

    @property
    def key(self) -> str:
        """evaluations.budget: '' for the experiment's protocol"""
        if self.purpose == PROTOCOL:
            return ""
        return f"e{self.episodes}-s{self.steps_per_seed}-{'det' if self.deterministic else 'sto'}"

    @classmethod
    def from_key(cls, key: str | None, purpose: str) -> Budget | None:
        """The requested budget a recorded `key` stands for; None for one that is not a request's."""
        m = BUDGET_KEY.fullmatch(key or "")
        if m is None:
            return None
        return cls(int(m["episodes"]), int(m["steps"]), m["mode"] == "det", purpose)


@dataclass(frozen=True)
class EvaluateSpec:
    """A grid's `evaluate:` section: its protocol's numbers (`protocol`), the targets and groups."""

    episodes: int = 32
    steps_per_seed: int = 2048
    deterministic: bool = True
    targets: tuple[str, ...] = ()
    groups: dict[str, tuple[str, ...]] = field(default_factory=dict)
    threshold: float | None = None
    batch: int = 8

    def to_json(self) -> str:
        return json.dumps(
            {
                "episodes": self.episodes,
                "steps_per_seed": self.steps_per_seed,
                "deterministic": self.deterministic,
                "targets": list(self.targets),
                "groups": {k: list(v) for k, v in self.groups.items()},
                "threshold": self.threshold,
                "batch": self.batch,
            },
            sort_keys=True,
        )

    @classmethod
    def from_json(cls, text: str) -> EvaluateSpec:
        d = json.loads(text)
        return cls(
            episodes=d["episodes"],
            steps_per_seed=d["steps_per_seed"],
            deterministic=d["deterministic"],
            targets=tuple(d["targets"]),
            groups={k: tuple(v) for k, v in d["groups"].items()},
            threshold=d["threshold"],
            batch=d.get("batch", 8),
        )

    @property
    def protocol(self) -> Budget:
        """The budget of the experiment's own evaluations."""
        return Budget(self.episodes, self.steps_per_seed, self.deterministic, PROTOCOL)

    def same_protocol(self, other: EvaluateSpec) -> bool:
        """Whether results of the two are comparable (targets and groups may differ)."""
        return self.protocol == other.protocol


@dataclass(frozen=True)
class GridSpec:
    path: str
    name: str
    source: str
    spec_yaml: str
    runs: tuple[RunSpec, ...]
    evaluate: EvaluateSpec
    description: str = ""

    @property
    def train_timesteps(self) -> int:
        return sum(r.total_timesteps for r in self.runs)

    @property
    def protagonist_timesteps(self) -> int:
        return sum(r.protagonist_timesteps for r in self.runs)

    @property
    def adversary_timesteps(self) -> int:
        return sum(r.adversary_timesteps for r in self.runs)

    @property
    def snapshots(self) -> int:
        return sum(r.snapshots for r in self.runs)

    @property
    def eval_episodes(self) -> int:
        return self.snapshots * len(self.evaluate.targets) * self.evaluate.episodes

    @property
    def eval_timesteps(self) -> int:
        return self.eval_episodes * self.evaluate.steps_per_seed


def run_key(config: Mapping[str, Any]) -> str:
    """A run's identity: the hash of its resolved config."""
    canonical = json.dumps(dict(config), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canonical.encode()).hexdigest()[:16]


def load_grid(
    path: str | Path,
    *,
    available_algorithms: tuple[str, ...] | None = None,
    limits: GridLimits | None = None,
) -> GridSpec:
    """Read and validate a grid file. Raises SpecError naming the file and the key.

    `limits` defaults to `GridLimits.from_env()`.
    """
    text = read_file(path, "grid")
    return parse_grid(
        text, str(path), base_dir=Path(path).parent, available_algorithms=available_algorithms, limits=limits
    )


def parse_grid(
    text: str,
    path: str = "<grid>",
    *,
    base_dir: Path | None = None,
    available_algorithms: tuple[str, ...] | None = None,
    limits: GridLimits | None = None,
) -> GridSpec:
    limits = GridLimits.from_env() if limits is None else limits
    raw = read_mapping(
        text, path, TOP_KEYS, "a grid file must be a mapping with name, source, train and evaluate"
    )
    name, description = header(raw, path)
    source = _source_name(raw.get("source", "hopper"), path)
    runs = _expand_train(raw, source, path, available_algorithms, limits)
    evaluate = _parse_evaluate(raw.get("evaluate"), source, path, base_dir)
    grid = GridSpec(
        path=path,
        name=name,
        source=source,
        spec_yaml=text,
        runs=runs,
        evaluate=evaluate,
        description=description,
    )
    limits.refuse(path, "train", "the grid's training env steps", grid.train_timesteps, "train_steps")
    limits.refuse(path, "evaluate", "the grid's evaluation env steps", grid.eval_timesteps, "eval_steps")
    return grid


def _expand_train(
    raw: Mapping[str, Any], source: str, path: str, available: tuple[str, ...] | None, limits: GridLimits
) -> tuple[RunSpec, ...]:
    """The runs of the grid: the product of `train`'s axes, or the union of one product per variant."""
    shared = train_section(raw, path)
    init = parse_init_from(raw.get(INIT_FROM), path, INIT_FROM)
    variants = raw.get("variants")
    if variants is None:
        limits.refuse(path, "train", "the grid's runs", _combinations(shared), "runs")
        return tuple(_product(shared, {}, source, path, "train", available, init).values())
    if not isinstance(variants, list) or not variants:
        raise SpecError(path, "variants", "must be a non-empty list of mappings of training keys")
    checked: list[tuple[str, dict[str, Any], InitRef | None]] = []
    for i, variant in enumerate(variants):
        where = f"variants[{i}]"
        if not isinstance(variant, dict):
            raise SpecError(path, where, "must be a mapping of training keys")
        own = init
        if INIT_FROM in variant:  # a variant's own start (null: from scratch) replaces the grid's
            variant = dict(variant)
            own = parse_init_from(variant.pop(INIT_FROM), path, f"{where}.{INIT_FROM}")
        checked.append((where, _train_values(variant, path, where), own))
    count = sum(_combinations({**shared, **values}) for _, values, _ in checked)
    limits.refuse(path, "variants", "the grid's runs", count, "runs")
    runs: dict[str, RunSpec] = {}
    for where, values, own in checked:
        for key, spec in _product(shared, values, source, path, where, available, own).items():
            runs.setdefault(key, spec)
    return tuple(runs.values())


def _combinations(values: Mapping[str, Any]) -> int:
    """Runs a product of these axes has (before duplicates are dropped)."""
    return math.prod(len(v) for v in values.values() if isinstance(v, list))


def train_section(raw: Mapping[str, Any], path: str) -> dict[str, list[Any] | Any]:
    """The file's `train:` keys, checked: a list for an axis, a plain value otherwise."""
    train = raw.get("train") or {}
    if not isinstance(train, dict):
        raise SpecError(path, "train", "must be a mapping of training keys")
    return _train_values(train, path, "train")


def _train_values(train: Mapping[str, Any], path: str, where: str) -> dict[str, list[Any] | Any]:
    """Checked values: a list for an axis, a plain value otherwise."""
    refuse_unknown(train, TRAIN_KEYS, path, f"{where}.")
    values: dict[str, list[Any] | Any] = {}
    for key, value in train.items():
        check = TRAIN_KEYS[key].range.check
        if isinstance(value, list):
            if not value:
                raise SpecError(path, f"{where}.{key}", "empty axis: the grid would have no runs")
            checked = [check_value(check, v, path, f"{where}.{key}[{i}]") for i, v in enumerate(value)]
            values[key] = list(dict.fromkeys(checked))
        elif isinstance(value, dict):
            raise SpecError(path, f"{where}.{key}", "must be a value or a list of values, not a mapping")
        else:
            values[key] = check_value(check, value, path, f"{where}.{key}")
    return values


def _product(
    shared: Mapping[str, Any],
    variant: Mapping[str, Any],
    source: str,
    path: str,
    where: str,
    available: tuple[str, ...] | None,
    init: InitRef | None = None,
) -> dict[str, RunSpec]:
    merged = {**shared, **variant}
    axes = {k: v for k, v in merged.items() if isinstance(v, list)}
    fixed: dict[str, Any] = {k: spec.default for k, spec in TRAIN_KEYS.items()}
    fixed.update({k: v for k, v in merged.items() if not isinstance(v, list)})
    key_of = {k: (where if k in variant else "train") for k in merged}

    if available is not None:
        algorithms = axes.get("algorithm", [fixed["algorithm"]])
        refuse_unavailable(algorithms, available, path, f"{key_of.get('algorithm', 'train')}.algorithm")

    runs: dict[str, RunSpec] = {}
    names = list(axes)
    for combo in itertools.product(*(axes[n] for n in names)):
        config = dict(fixed)
        config.update(zip(names, combo, strict=True))
        config["source"] = source
        if "batch_size" in merged and config.get("minibatch_size") is not None:
            raise SpecError(
                path,
                f"{key_of['minibatch_size']}.minibatch_size",
                "is given with batch_size: give one (batch_size is per env, minibatch_size in all)",
            )
        config = recorded_config(config)
        for name, problem in cross_key_problems(config):
            raise SpecError(path, f"{key_of.get(name, 'train')}.{name}", problem)
        if init is not None:
            config[INIT_FROM] = init.as_config()
        key = run_key(config)
        runs.setdefault(key, RunSpec(key=key, config=config, init_from=init))
    return runs


def _target_name(value: Any, path: str, key: str) -> str:
    from workers.envs import EnvParamError, parse_target

    if not isinstance(value, str):
        raise SpecError(
            path,
            key,
            f"must be an env name such as 'hopper' (got {strict_yaml.quoted(value)})",
            hint="parameters go in the name, e.g. 'hopper?torso_mass=6' (`orch envs` lists them)",
        )
    try:
        return parse_target(value).name
    except EnvParamError as exc:
        raise SpecError(path, key, str(exc)) from None


def _source_name(value: Any, path: str) -> str:
    """The source env: a name, or a mapping with 'env' and one value per parameter, as targets are
    written."""
    if isinstance(value, dict) and "env" in value and "set" not in value:
        names = _expand_target(value, path, "source", None)
        if len(names) != 1:
            raise SpecError(
                path,
                "source",
                f"is one env, but the mapping gives {len(names)}",
                hint="lists of values make several targets, not a source",
            )
        return names[0]
    return _target_name(value, path, "source")


def _parse_evaluate(raw: Any, source: str, path: str, base_dir: Path | None) -> EvaluateSpec:
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise SpecError(path, "evaluate", "must be a mapping")
    refuse_unknown(raw, EVALUATE_KEYS, path, "evaluate.")

    def number(key: str) -> Any:
        spec = EVALUATE_KEYS[key]
        return check_value(spec.range.check, raw.get(key, spec.default), path, f"evaluate.{key}")

    episodes, steps, batch, threshold = (
        number(k) for k in ("episodes", "steps_per_seed", "batch", "threshold")
    )
    deterministic = boolean(raw.get("deterministic", True), path, "evaluate.deterministic")
    targets = target_list(raw.get("targets", [source]), path, "evaluate.targets", base_dir)

    groups_raw = raw.get("groups") or {}
    if not isinstance(groups_raw, dict):
        raise SpecError(path, "evaluate.groups", "must map group names to lists of targets")
    groups: dict[str, tuple[str, ...]] = {}
    for gname, members in groups_raw.items():
        key = f"evaluate.groups.{gname}"
        if not isinstance(gname, str) or not NAME_RE.fullmatch(gname):
            raise SpecError(path, strict_yaml.quoted(gname), "group names are 1-128 letters, digits, - and _")
        if not isinstance(members, list) or not members:
            raise SpecError(path, key, "must be a non-empty list of target names")
        canon = [_target_name(m, path, key) for m in members]
        for m in canon:
            if m not in targets:
                raise SpecError(path, key, f"{strict_yaml.quoted(m)} is not one of the evaluated targets")
        groups[gname] = tuple(canon)
    return EvaluateSpec(
        episodes=episodes,
        steps_per_seed=steps,
        deterministic=deterministic,
        targets=targets,
        groups=groups,
        threshold=threshold,
        batch=batch,
    )


def target_list(raw: Any, path: str, key: str, base_dir: Path | None) -> tuple[str, ...]:
    """The canonical names of a list of targets (names, mappings with 'env', target sets), once each."""
    if raw is None:
        raise SpecError(path, key, "missing: a list of target envs")
    if not isinstance(raw, list):
        raise SpecError(path, key, "must be a list of target envs")
    if not raw:
        raise SpecError(path, key, "empty: give at least one target env")
    names: list[str] = []
    for i, entry in enumerate(raw):
        names.extend(_expand_target(entry, path, f"{key}[{i}]", base_dir))
    return tuple(dict.fromkeys(names))


def _expand_target(entry: Any, path: str, key: str, base_dir: Path | None) -> list[str]:
    from workers.envs import EnvParamError
    from workers.envs.sets import expand_target_entry, load_target_sets

    if isinstance(entry, str):
        return [_target_name(entry, path, key)]
    if not isinstance(entry, dict):
        raise SpecError(
            path, key, f"must be an env name or a mapping with 'env' (got {strict_yaml.quoted(entry)})"
        )
    if "set" in entry:
        if len(entry) != 1:
            raise SpecError(path, key, "a target set entry has only the key 'set'")
        set_name = entry["set"]
        sets: dict[str, list[dict[str, Any]]] = {}
        for directory in (base_dir / "targets" if base_dir else None, BUILTIN_TARGET_SETS):
            if directory is not None and directory.is_dir():
                for k, v in load_target_sets(directory).items():
                    sets.setdefault(k, v)
        if set_name not in sets:
            raise SpecError(
                path,
                f"{key}.set",
                f"unknown target set {strict_yaml.quoted(set_name)}",
                hint=f"known sets: {', '.join(sorted(sets)) or 'none'} (see `orch envs`)",
            )
        names: list[str] = []
        for sub in sets[set_name]:
            names.extend(_expand_target(sub, path, f"{key}.set", base_dir))
        return names
    if "env" not in entry:
        raise SpecError(path, key, "a target mapping needs 'env' (or 'set')")
    for pname, value in entry.items():
        if isinstance(value, list) and not value:
            raise SpecError(path, f"{key}.{pname}", "empty list: no targets")
    try:
        return expand_target_entry(entry)
    except EnvParamError as exc:
        raise SpecError(path, key, str(exc)) from None
