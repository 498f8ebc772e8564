"""Grid files: parse, validate (every error names the file and the key), expand into runs and targets."""

from __future__ import annotations

import functools
import hashlib
import itertools
import json
import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from orchestrator.errors import SpecError

NAME_RE = re.compile(r"^[A-Za-z0-9_-]{1,128}$")
ALGORITHMS = ("ppo", "rarl", "sc-rarl", "acc-rarl")
RARL_ONLY_KEYS = (
    "adversary_entropy_coef",
    "iterations_pro",
    "iterations_adv",
    "adversary_max_force",
    "curriculum",
    "curriculum_last_t",
    "chi",
)
BUILTIN_TARGET_SETS = Path(__file__).resolve().parent.parent / "configs" / "targets"

Check = Callable[[Any], Any]


def _number(
    lo: float | None = None, hi: float | None = None, *, lo_open: bool = False, hi_open: bool = False
) -> Check:
    def check(v: Any) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float, str)):
            raise ValueError(f"expected a number, got {v!r}")
        try:
            x = float(v)
        except ValueError:
            raise ValueError(f"expected a number, got {v!r}") from None
        if not math.isfinite(x):
            raise ValueError(f"expected a finite number, got {v!r}")
        if lo is not None and (x <= lo if lo_open else x < lo):
            raise ValueError(f"must be {'>' if lo_open else '>='} {lo:g} (got {v!r})")
        if hi is not None and (x >= hi if hi_open else x > hi):
            raise ValueError(f"must be {'<' if hi_open else '<='} {hi:g} (got {v!r})")
        return x

    return check


def _integer(lo: int | None = None) -> Check:
    def check(v: Any) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            if isinstance(v, float) and v.is_integer():
                v = int(v)
            else:
                raise ValueError(f"expected an integer, got {v!r}")
        if lo is not None and v < lo:
            raise ValueError(f"must be >= {lo} (got {v!r})")
        return v

    return check


def _choice(*options: str) -> Check:
    def check(v: Any) -> str:
        if not isinstance(v, str) or v not in options:
            raise ValueError(f"must be one of {', '.join(options)} (got {v!r})")
        return v

    return check


def _optional(inner: Check) -> Check:
    def check(v: Any) -> Any:
        return None if v is None else inner(v)

    return check


@dataclass(frozen=True)
class TrainKey:
    check: Check
    default: Any
    doc: str


TRAIN_KEYS: dict[str, TrainKey] = {
    "algorithm": TrainKey(_choice(*ALGORITHMS), "ppo", "ppo | rarl | sc-rarl | acc-rarl"),
    "seed": TrainKey(_integer(0), 0, "seed of envs, network initialisation and minibatch shuffling"),
    "clip": TrainKey(_number(0, 1, lo_open=True, hi_open=True), 0.2, "PPO clip parameter ε"),
    "clip_schedule": TrainKey(_choice("constant", "linear"), "constant", "clip constant or decayed with lr"),
    "lr": TrainKey(_number(0, 1, lo_open=True), 3e-4, "Adam step size α"),
    "lr_schedule": TrainKey(_choice("constant", "linear"), "constant", "constant | linear decay to 0"),
    "num_envs": TrainKey(_integer(1), 16, "seeded envs sampled in parallel"),
    "horizon": TrainKey(_integer(1), 2048, "steps per env per iteration"),
    "batch_size": TrainKey(_integer(1), 64, "minibatch size per env (a step uses batch_size*num_envs)"),
    "epochs": TrainKey(_integer(1), 10, "optimisation epochs per iteration"),
    "gamma": TrainKey(_number(0, 1, lo_open=True), 0.99, "discount γ"),
    "lam": TrainKey(_number(0, 1), 0.95, "GAE λ"),
    "entropy_coef": TrainKey(_number(0), 0.0, "entropy bonus coefficient (protagonist)"),
    "vf_coef": TrainKey(_number(0), 1.0, "value loss coefficient"),
    "total_timesteps": TrainKey(_integer(1), 1_000_000, "env steps of training, all envs together"),
    "snapshot_every": TrainKey(_integer(1), 10, "iterations between snapshots"),
    "adversary_entropy_coef": TrainKey(_number(0), 0.0, "entropy bonus coefficient (adversary)"),
    "iterations_pro": TrainKey(_integer(1), 1, "protagonist iterations per outer iteration"),
    "iterations_adv": TrainKey(_integer(1), 1, "adversary iterations per outer iteration"),
    "adversary_max_force": TrainKey(
        _optional(_number(0, lo_open=True)), None, "bound of the adversary's force (N)"
    ),
    "curriculum": TrainKey(_choice("none", "last_t", "ps"), "none", "adversary curriculum"),
    "curriculum_last_t": TrainKey(_integer(1), 10, "T of the last-T curriculum"),
    "chi": TrainKey(_number(0, 1, lo_open=True), 0.5, "χ of the PS-Curriculum"),
}

TOP_KEYS = {"name", "description", "source", "train", "variants", "evaluate"}
EVALUATE_KEYS = {"episodes", "steps_per_seed", "deterministic", "targets", "groups", "threshold", "batch"}


@dataclass(frozen=True)
class RunSpec:  # not slotted: caches its TrainConfig
    key: str
    config: dict[str, Any]

    @property
    def algorithm(self) -> str:
        return str(self.config["algorithm"])

    @property
    def clip(self) -> float:
        return float(self.config["clip"])

    @property
    def seed(self) -> int:
        return int(self.config["seed"])

    @property
    def total_iterations(self) -> int:
        """As the training job counts them (an RARL iteration is a protagonist and an adversary phase)."""
        return self._train_config.iterations

    @property
    def total_timesteps(self) -> int:
        return self._train_config.iteration_timesteps * self.total_iterations

    @functools.cached_property
    def _train_config(self):  # type: ignore[no-untyped-def]
        from workers.train import TrainConfig

        return TrainConfig.from_dict(self.config)

    @property
    def snapshots(self) -> int:
        n = self.total_iterations
        every = self.config["snapshot_every"]
        return n // every + (0 if n % every == 0 else 1)


@dataclass(frozen=True)
class EvaluateSpec:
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

    def same_protocol(self, other: EvaluateSpec) -> bool:
        """Whether results of the two are comparable (targets and groups may differ)."""
        return (self.episodes, self.steps_per_seed, self.deterministic) == (
            other.episodes,
            other.steps_per_seed,
            other.deterministic,
        )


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


def load_grid(path: str | Path, *, available_algorithms: tuple[str, ...] | None = None) -> GridSpec:
    """Read and validate a grid file. Raises SpecError naming the file and the key."""
    p = Path(path)
    shown = str(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise SpecError(shown, None, "no such file", hint="check the path") from None
    except IsADirectoryError:
        raise SpecError(shown, None, "is a directory, not a grid file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SpecError(shown, None, f"cannot read: {exc}") from None
    return parse_grid(text, shown, base_dir=p.parent, available_algorithms=available_algorithms)


def parse_grid(
    text: str,
    path: str = "<grid>",
    *,
    base_dir: Path | None = None,
    available_algorithms: tuple[str, ...] | None = None,
) -> GridSpec:
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or "invalid YAML"
        raise SpecError(path, None, f"malformed YAML{where}: {problem}") from None
    if not isinstance(raw, dict):
        raise SpecError(path, None, "a grid file must be a mapping with name, source, train and evaluate")
    _unknown(raw, TOP_KEYS, path, "")

    name = raw.get("name")
    if name is None:
        raise SpecError(path, "name", "missing (letters, digits, - and _ only)")
    if not isinstance(name, str) or not NAME_RE.match(name):
        raise SpecError(path, "name", f"must be 1-128 letters, digits, - or _ (got {name!r})")
    description = raw.get("description") or ""
    if not isinstance(description, str):
        raise SpecError(path, "description", "must be a string")

    source = _target_name(raw.get("source", "hopper"), path, "source")
    runs = _expand_train(raw, source, path, available_algorithms)
    evaluate = _parse_evaluate(raw.get("evaluate"), source, path, base_dir)
    return GridSpec(
        path=path,
        name=name,
        source=source,
        spec_yaml=text,
        runs=runs,
        evaluate=evaluate,
        description=description,
    )


def _unknown(d: Mapping[str, Any], allowed: set[str] | Mapping[str, Any], path: str, prefix: str) -> None:
    for k in d:
        if k not in allowed:
            options = ", ".join(sorted(allowed))
            raise SpecError(path, f"{prefix}{k}", "unknown key", hint=f"known keys: {options}")


def _expand_train(
    raw: Mapping[str, Any], source: str, path: str, available: tuple[str, ...] | None
) -> tuple[RunSpec, ...]:
    """The runs of the grid: the product of `train`'s axes, or the union of one product per variant."""
    train = raw.get("train") or {}
    if not isinstance(train, dict):
        raise SpecError(path, "train", "must be a mapping of training keys")
    shared = _train_values(train, path, "train")
    variants = raw.get("variants")
    if variants is None:
        return tuple(_product(shared, {}, source, path, "train", available).values())
    if not isinstance(variants, list) or not variants:
        raise SpecError(path, "variants", "must be a non-empty list of mappings of training keys")
    runs: dict[str, RunSpec] = {}
    for i, variant in enumerate(variants):
        where = f"variants[{i}]"
        if not isinstance(variant, dict):
            raise SpecError(path, where, "must be a mapping of training keys")
        for key, spec in _product(
            shared, _train_values(variant, path, where), source, path, where, available
        ).items():
            runs.setdefault(key, spec)
    return tuple(runs.values())


def _train_values(train: Mapping[str, Any], path: str, where: str) -> dict[str, list[Any] | Any]:
    """Checked values: a list for an axis, a plain value otherwise."""
    _unknown(train, TRAIN_KEYS, path, f"{where}.")
    values: dict[str, list[Any] | Any] = {}
    for key, value in train.items():
        check = TRAIN_KEYS[key].check
        if isinstance(value, list):
            if not value:
                raise SpecError(path, f"{where}.{key}", "empty axis: the grid would have no runs")
            checked = [_check(check, v, path, f"{where}.{key}[{i}]") for i, v in enumerate(value)]
            values[key] = list(dict.fromkeys(checked))
        elif isinstance(value, dict):
            raise SpecError(path, f"{where}.{key}", "must be a value or a list of values, not a mapping")
        else:
            values[key] = _check(check, value, path, f"{where}.{key}")
    return values


def _product(
    shared: Mapping[str, Any],
    variant: Mapping[str, Any],
    source: str,
    path: str,
    where: str,
    available: tuple[str, ...] | None,
) -> dict[str, RunSpec]:
    merged = {**shared, **variant}
    axes = {k: v for k, v in merged.items() if isinstance(v, list)}
    fixed: dict[str, Any] = {k: spec.default for k, spec in TRAIN_KEYS.items()}
    fixed.update({k: v for k, v in merged.items() if not isinstance(v, list)})
    key_of = {k: (where if k in variant else "train") for k in merged}

    if available is not None:
        for a in axes.get("algorithm", [fixed["algorithm"]]):
            if a not in available:
                raise SpecError(
                    path,
                    f"{key_of.get('algorithm', 'train')}.algorithm",
                    f"{a!r} is not available in this version",
                    hint=f"available: {', '.join(available)}",
                )

    runs: dict[str, RunSpec] = {}
    names = list(axes)
    for combo in itertools.product(*(axes[n] for n in names)):
        config = dict(fixed)
        config.update(zip(names, combo, strict=True))
        config["source"] = source
        if config["algorithm"] == "ppo":
            for k in RARL_ONLY_KEYS:
                config[k] = TRAIN_KEYS[k].default
        if config["batch_size"] > config["horizon"]:
            raise SpecError(
                path,
                f"{key_of.get('batch_size', 'train')}.batch_size",
                f"must be <= horizon ({config['batch_size']} > {config['horizon']})",
            )
        key = run_key(config)
        runs.setdefault(key, RunSpec(key=key, config=config))
    return runs


def _check(check: Check, value: Any, path: str, key: str) -> Any:
    try:
        return check(value)
    except ValueError as exc:
        raise SpecError(path, key, str(exc)) from None


def _target_name(value: Any, path: str, key: str) -> str:
    from workers.envs import EnvParamError, parse_target

    if not isinstance(value, str):
        raise SpecError(path, key, f"must be an env name such as 'hopper' (got {value!r})")
    try:
        return parse_target(value).name
    except EnvParamError as exc:
        raise SpecError(path, key, str(exc)) from None


def _parse_evaluate(raw: Any, source: str, path: str, base_dir: Path | None) -> EvaluateSpec:
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise SpecError(path, "evaluate", "must be a mapping")
    _unknown(raw, EVALUATE_KEYS, path, "evaluate.")
    episodes = _check(_integer(1), raw.get("episodes", 32), path, "evaluate.episodes")
    steps = _check(_integer(1), raw.get("steps_per_seed", 2048), path, "evaluate.steps_per_seed")
    deterministic = raw.get("deterministic", True)
    if not isinstance(deterministic, bool):
        raise SpecError(path, "evaluate.deterministic", f"must be true or false (got {deterministic!r})")
    batch = _check(_integer(1), raw.get("batch", 8), path, "evaluate.batch")
    threshold = raw.get("threshold")
    if threshold is not None:
        threshold = _check(_number(), threshold, path, "evaluate.threshold")

    entries = raw.get("targets", [source])
    if not isinstance(entries, list):
        raise SpecError(path, "evaluate.targets", "must be a list of targets")
    if not entries:
        raise SpecError(path, "evaluate.targets", "empty: give at least one target env")
    targets: list[str] = []
    for i, entry in enumerate(entries):
        targets.extend(_expand_target(entry, path, f"evaluate.targets[{i}]", base_dir))
    targets = list(dict.fromkeys(targets))

    groups_raw = raw.get("groups") or {}
    if not isinstance(groups_raw, dict):
        raise SpecError(path, "evaluate.groups", "must map group names to lists of targets")
    groups: dict[str, tuple[str, ...]] = {}
    for gname, members in groups_raw.items():
        key = f"evaluate.groups.{gname}"
        if not isinstance(gname, str) or not NAME_RE.match(gname):
            raise SpecError(path, key, "group names are letters, digits, - and _")
        if not isinstance(members, list) or not members:
            raise SpecError(path, key, "must be a non-empty list of target names")
        canon = [_target_name(m, path, key) for m in members]
        for m in canon:
            if m not in targets:
                raise SpecError(path, key, f"{m!r} is not one of the evaluated targets")
        groups[gname] = tuple(canon)
    return EvaluateSpec(
        episodes=episodes,
        steps_per_seed=steps,
        deterministic=deterministic,
        targets=tuple(targets),
        groups=groups,
        threshold=threshold,
        batch=batch,
    )


def _expand_target(entry: Any, path: str, key: str, base_dir: Path | None) -> list[str]:
    from workers.envs import EnvParamError
    from workers.envs.sets import expand_target_entry, load_target_sets

    if isinstance(entry, str):
        return [_target_name(entry, path, key)]
    if not isinstance(entry, dict):
        raise SpecError(path, key, f"must be an env name or a mapping with 'env' (got {entry!r})")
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
                f"unknown target set {set_name!r}",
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


def configuration_key(config: Mapping[str, Any]) -> str:
    """A configuration is a run's resolved config without its seed: runs sharing it differ by seed."""
    return json.dumps({k: v for k, v in config.items() if k != "seed"}, sort_keys=True, default=str)


OFF_BY_DEFAULT = {"entropy_coef": 0.0, "adversary_entropy_coef": 0.0, "curriculum": "none"}
"""values that mean "this feature is off": left out of labels"""


def _relevant(key: str, config: Mapping[str, Any]) -> bool:
    if config.get("algorithm") == "ppo" and key in RARL_ONLY_KEYS:
        return False
    if key == "chi":
        return config.get("curriculum") == "ps"
    if key == "curriculum_last_t":
        return config.get("curriculum") == "last_t"
    return OFF_BY_DEFAULT.get(key, object()) != config.get(key)


def configuration_labels(configs: Sequence[Mapping[str, Any]]) -> list[str]:
    """Short labels: the algorithm, then the grid axes that tell this configuration apart.

    E.g. "ppo clip=0.01", "rarl chi=0.3 curriculum=ps". A key is left out of a configuration's label
    where it does not apply (RARL keys for PPO, chi without the PS-Curriculum, ...), where it is off
    (an entropy coefficient of 0, no curriculum), and where it only follows the algorithm (a budget
    that differs between PPO and RARL but not within either).
    """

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
            parts.append(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}")
        labels.append(" ".join(parts))
    # configs that differ only in keys left out above would share a label: number them
    seen: dict[str, int] = {}
    for i, label in enumerate(labels):
        if labels.count(label) > 1:
            seen[label] = seen.get(label, 0) + 1
            labels[i] = f"{label} #{seen[label]}"
    return labels
