"""Tune files: a search space over training keys, validation and held-out targets, the study's settings.

A tune file reads like a grid file with `search` in place of axes::

    name: tune-quickstart
    source: hopper
    train: {algorithm: ppo, num_envs: 4, horizon: 512, total_timesteps: 10240, snapshot_every: 1}
    search:
      clip: {type: float, low: 0.01, high: 0.3, log: true}
      batch_size: {type: int, low: 32, high: 128, step: 32}
      algorithm: {type: categorical, choices: [ppo, rarl]}
    validation: [{env: hopper, torso_mass: 5}]     # the surrogate validation task(s)
    targets: [{env: hopper, torso_mass: [7, 8]}]   # held out: only the chosen snapshots see them
    objective: {metric: best_snapshot, episodes: 4, steps_per_seed: 1000}
    evaluate: {episodes: 32, steps_per_seed: 1000}  # the full protocol on the held-out targets
    n_trials: 8
    parallel: 2
    sampler: {type: tpe, seed: 0}                # tpe, random or cmaes (CMA-ES)
    pruner: {type: median, n_startup_trials: 2}  # median, successive_halving, hyperband or none

Every error names the file and the key (`SpecError`); nothing is written before the whole file is valid.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from orchestrator.errors import SpecError
from orchestrator.grid.keys import EVALUATE_KEYS, GridLimits
from orchestrator.grid.reading import (
    boolean,
    check_value,
    header,
    read_file,
    read_mapping,
    refuse_unavailable,
    refuse_unknown,
)
from orchestrator.grid.spec import (
    TRAIN_KEYS,
    EvaluateSpec,
    _parse_evaluate,
    _source_name,
    recorded_config,
    target_list,
    train_section,
)
from workers import strict_yaml
from workers.config import (
    ALGORITHMS,
    MAX_ITERATIONS,
    cross_key_problems,
    iteration_timesteps_of,
    iterations_of,
)


def _integer(lo: int | None = None, hi: int | None = None, why: str = "") -> Any:
    def check(v: Any) -> int:
        if isinstance(v, float) and v.is_integer():
            v = int(v)
        if isinstance(v, bool) or not isinstance(v, int):
            raise ValueError(f"expected an integer, got {strict_yaml.quoted(v)}")
        if lo is not None and v < lo:
            raise ValueError(f"must be >= {lo} (got {strict_yaml.quoted(v)})")
        if hi is not None and v > hi:
            reason = f": {why}" if why else ""
            raise ValueError(f"must be <= {hi:,} (got {strict_yaml.quoted(v)}){reason}")
        return v

    return check


MAX_SEED = 2**32 - 1
"""Optuna's samplers seed numpy, which takes 32-bit seeds"""
MAX_PARALLEL = 1024
"""trials trained at once: each is a run with its own training job"""
MAX_CORNERS = 4096
"""corners of the search space checked against the cross-key limits (2^12: twelve searched keys)"""


def _number() -> Any:
    def check(v: Any) -> float:
        if isinstance(v, bool) or not isinstance(v, int | float | str):
            raise ValueError(f"expected a number, got {v!r}")
        try:
            x = float(v)
        except ValueError:
            raise ValueError(f"expected a number, got {v!r}") from None
        if not math.isfinite(x):
            raise ValueError(f"expected a finite number, got {v!r}")
        return x

    return check


TOP_KEYS = {
    "name",
    "description",
    "source",
    "train",
    "search",
    "validation",
    "targets",
    "objective",
    "evaluate",
    "n_trials",
    "parallel",
    "sampler",
    "pruner",
}
METRICS = ("best_snapshot", "threshold_area")
SAMPLERS = ("tpe", "random", "cmaes")
PRUNERS = ("median", "successive_halving", "hyperband", "none")
SAMPLER_KEYS = {
    "tpe": {"type", "seed", "n_startup_trials"},
    "random": {"type", "seed"},
    "cmaes": {"type", "seed", "n_startup_trials"},
}
PRUNER_KEYS = {
    "median": {"type", "n_startup_trials", "n_warmup_steps"},
    "successive_halving": {"type", "min_resource", "reduction_factor", "min_early_stopping_rate"},
    "hyperband": {"type", "min_resource", "max_resource", "reduction_factor"},
    "none": {"type"},
}
SAMPLER_STARTUP = {"tpe": 10, "cmaes": 1}
"""Optuna's default number of random trials before each modelling sampler takes over"""
REDUCTION_FACTORS = {"successive_halving": 4, "hyperband": 3}
"""Optuna's default reduction factor of each halving pruner"""
AUTO = "auto"
PARAM_TYPES = ("float", "int", "categorical")

STRING_KEYS = frozenset(k for k, v in TRAIN_KEYS.items() if isinstance(v.default, str))
INT_KEYS = frozenset(
    k for k, v in TRAIN_KEYS.items() if isinstance(v.default, int) and not isinstance(v.default, bool)
)
"""the kind of each training key follows its default; a key without one (None) is a float"""


@dataclass(frozen=True)
class FloatParam:
    name: str
    low: float
    high: float
    log: bool = False


@dataclass(frozen=True)
class IntParam:
    name: str
    low: int
    high: int
    step: int = 1
    log: bool = False


@dataclass(frozen=True)
class CategoricalParam:
    name: str
    choices: tuple[Any, ...]


Param = FloatParam | IntParam | CategoricalParam


@dataclass(frozen=True)
class Objective:
    """What a trial is scored by, on the mean over the validation targets of each snapshot's return.

    best_snapshot: the best snapshot's validation return (its iteration is the trial's chosen snapshot).
    threshold_area: the area of the validation curve above `threshold` (see analysis.threshold_area).
    `episodes` and `steps_per_seed` are the validation budget per snapshot and validation target.
    """

    metric: str = "best_snapshot"
    threshold: float | None = None
    episodes: int = 4
    steps_per_seed: int = 1000
    deterministic: bool = True


@dataclass(frozen=True)
class TuneSpec:
    path: str
    name: str
    source: str
    spec_yaml: str
    fixed: dict[str, Any]
    """the training keys that every trial shares (defaults filled in, `source` included)"""
    search: tuple[Param, ...]
    validation: tuple[str, ...]
    targets: tuple[str, ...]
    """held-out targets"""
    objective: Objective
    evaluate: EvaluateSpec
    """the full protocol the chosen snapshots are evaluated with on the held-out targets"""
    n_trials: int
    parallel: int = 1
    sampler: str = "tpe"
    sampler_seed: int = 0
    pruner: str = "median"
    pruner_startup_trials: int = 2
    pruner_warmup_steps: int = 0
    description: str = ""
    sampler_startup_trials: int | None = None
    """trials the sampler draws at random before it models the others (None: Optuna's default, tpe 10 and
    cmaes 1)"""
    pruner_min_resource: int | None = None
    """the halving pruners' first rung, in iterations (None: successive_halving estimates it, "auto")"""
    pruner_max_resource: int | None = None
    """hyperband's largest resource, in iterations: the longest trial's unless the file says"""
    pruner_reduction_factor: int = 3
    pruner_min_early_stopping_rate: int = 0

    @property
    def sampler_options(self) -> dict[str, Any]:
        """The sampler as the tune file gives it, every option filled in (for the dry run)."""
        options: dict[str, Any] = {"type": self.sampler, "seed": self.sampler_seed}
        if self.sampler in SAMPLER_STARTUP:
            startup = self.sampler_startup_trials
            options["n_startup_trials"] = SAMPLER_STARTUP[self.sampler] if startup is None else startup
        return options

    @property
    def pruner_options(self) -> dict[str, Any]:
        """The pruner as the tune file gives it, every option filled in (for the dry run)."""
        if self.pruner == "median":
            return {
                "type": "median",
                "n_startup_trials": self.pruner_startup_trials,
                "n_warmup_steps": self.pruner_warmup_steps,
            }
        if self.pruner == "successive_halving":
            return {
                "type": self.pruner,
                "min_resource": AUTO if self.pruner_min_resource is None else self.pruner_min_resource,
                "reduction_factor": self.pruner_reduction_factor,
                "min_early_stopping_rate": self.pruner_min_early_stopping_rate,
            }
        if self.pruner == "hyperband":
            return {
                "type": self.pruner,
                "min_resource": self.pruner_min_resource,
                "max_resource": self.pruner_max_resource,
                "reduction_factor": self.pruner_reduction_factor,
            }
        return {"type": self.pruner}

    def trial_config(self, params: Mapping[str, Any]) -> dict[str, Any]:
        """A trial's resolved run config: the fixed keys, the sampled ones, RARL keys reset for PPO."""
        return recorded_config({**self.fixed, **params})


def load_tune(
    path: str | Path,
    *,
    available_algorithms: tuple[str, ...] | None = None,
    limits: GridLimits | None = None,
) -> TuneSpec:
    """Read and validate a tune file. Raises SpecError naming the file and the key."""
    text = read_file(path, "tune")
    return parse_tune(
        text, str(path), base_dir=Path(path).parent, available_algorithms=available_algorithms, limits=limits
    )


def parse_tune(
    text: str,
    path: str = "<tune>",
    *,
    base_dir: Path | None = None,
    available_algorithms: tuple[str, ...] | None = None,
    limits: GridLimits | None = None,
) -> TuneSpec:
    """A tune file, read as strictly as a grid file (no aliases, no key twice, bounded nesting) and
    held to the same limits: every training key's range, the cross-key limits at every corner of the
    search space, and the study's whole cost against `limits` (default `GridLimits.from_env()`; pass
    `GridLimits.none()` to re-read a study already recorded)."""
    limits = GridLimits.from_env() if limits is None else limits
    raw = read_mapping(
        text, path, TOP_KEYS, "a tune file must be a mapping with name, search, validation, targets"
    )
    name, description = header(raw, path)
    source = _source_name(raw.get("source", "hopper"), path)

    given = train_section(raw, path)
    for key, value in given.items():
        if isinstance(value, list):
            raise SpecError(path, f"train.{key}", "a tune file has no grid axes", hint="put it in `search`")
    fixed: dict[str, Any] = {k: spec.default for k, spec in TRAIN_KEYS.items()}
    fixed.update(given)
    fixed["source"] = source

    search = _parse_search(raw.get("search"), path, set(given))
    _check_algorithms(fixed, search, path, available_algorithms)
    largest = _check_corners(fixed, search, path)

    validation = target_list(raw.get("validation"), path, "validation", base_dir)
    targets = target_list(raw.get("targets"), path, "targets", base_dir)
    for i, t in enumerate(validation):
        if t in targets:
            raise SpecError(
                path,
                f"validation[{i}]",
                f"{t!r} is also a held-out target",
                hint="a validation target must not be one of `targets`",
            )
    evaluate_raw = raw.get("evaluate") or {}
    if not isinstance(evaluate_raw, dict):
        raise SpecError(path, "evaluate", "must be a mapping (episodes, steps_per_seed, ...)")
    if "targets" in evaluate_raw:
        raise SpecError(path, "evaluate.targets", "held-out targets go in the top-level `targets`")
    evaluate = _parse_evaluate({**evaluate_raw, "targets": list(targets)}, source, path, base_dir)
    objective = _parse_objective(raw.get("objective"), path)

    n_trials = check_value(_integer(1), raw.get("n_trials"), path, "n_trials") if "n_trials" in raw else None
    if n_trials is None:
        raise SpecError(path, "n_trials", "missing: how many trials the study runs in all")
    limits.refuse(path, "n_trials", "the study's trials (each a run)", n_trials, "runs")
    limits.refuse(
        path,
        "n_trials",
        "the study's training env steps (n_trials x its largest trial's)",
        n_trials * largest.train_steps,
        "train_steps",
    )
    eval_steps = n_trials * (
        largest.snapshots * len(validation) * objective.episodes * objective.steps_per_seed
        + len(targets) * evaluate.episodes * evaluate.steps_per_seed
    )
    limits.refuse(
        path,
        "n_trials",
        "the study's evaluation env steps (validation of every snapshot, held-out of the chosen)",
        eval_steps,
        "eval_steps",
    )
    parallel = check_value(
        _integer(1, MAX_PARALLEL, "each parallel trial is a training job"),
        raw.get("parallel", 1),
        path,
        "parallel",
    )
    sampler = _parse_sampler(raw.get("sampler"), path, search)
    pruner = _parse_pruner(raw.get("pruner"), path, largest.iterations)
    return TuneSpec(
        path=path,
        name=name,
        source=source,
        spec_yaml=text,
        fixed=fixed,
        search=search,
        validation=validation,
        targets=targets,
        objective=objective,
        evaluate=evaluate,
        n_trials=n_trials,
        parallel=parallel,
        description=description,
        **sampler,
        **pruner,
    )


def _parse_search(raw: Any, path: str, fixed_keys: set[str]) -> tuple[Param, ...]:
    if not isinstance(raw, dict) or not raw:
        raise SpecError(
            path, "search", "must map training keys to ranges", hint="e.g. clip: {low: 0.01, high: 0.3}"
        )
    refuse_unknown(raw, TRAIN_KEYS, path, "search.")
    params: list[Param] = []
    for key, entry in raw.items():
        where = f"search.{key}"
        if key in fixed_keys:
            raise SpecError(path, where, "is also fixed in `train`", hint="keep it in one of the two")
        if isinstance(entry, list):  # shorthand: a list is a categorical choice
            entry = {"type": "categorical", "choices": entry}
        if not isinstance(entry, dict):
            raise SpecError(path, where, "must be a mapping: {low, high[, log, step]} or {choices: [...]}")
        kind = entry.get("type") or ("categorical" if "choices" in entry else None)
        if kind is None:
            kind = "int" if key in INT_KEYS else "float"
        if kind not in PARAM_TYPES:
            raise SpecError(path, f"{where}.type", f"must be one of {', '.join(PARAM_TYPES)} (got {kind!r})")
        params.append(_parse_param(key, kind, entry, path, where))
    return tuple(params)


def _parse_param(key: str, kind: str, entry: dict[str, Any], path: str, where: str) -> Param:
    check = TRAIN_KEYS[key].check
    if kind == "categorical":
        refuse_unknown(entry, {"type", "choices"}, path, f"{where}.")
        choices = entry.get("choices")
        if not isinstance(choices, list) or not choices:
            raise SpecError(path, f"{where}.choices", "must be a non-empty list of values")
        checked = [check_value(check, v, path, f"{where}.choices[{i}]") for i, v in enumerate(choices)]
        return CategoricalParam(key, tuple(dict.fromkeys(checked)))
    if key in STRING_KEYS:
        raise SpecError(path, f"{where}.type", f"{key} takes names: use choices: [...]")
    if kind == "float" and key in INT_KEYS:
        raise SpecError(path, f"{where}.type", f"{key} is an integer key: use type int")
    allowed = {"type", "low", "high", "log"} | ({"step"} if kind == "int" else set())
    refuse_unknown(entry, allowed, path, f"{where}.")
    for bound in ("low", "high"):
        if bound not in entry:
            raise SpecError(path, f"{where}.{bound}", "missing")
    log = entry.get("log", False)
    if not isinstance(log, bool):
        raise SpecError(path, f"{where}.log", f"must be true or false (got {log!r})")
    if kind == "int":
        low = check_value(_integer(), entry["low"], path, f"{where}.low")
        high = check_value(_integer(), entry["high"], path, f"{where}.high")
    else:
        low = check_value(_number(), entry["low"], path, f"{where}.low")
        high = check_value(_number(), entry["high"], path, f"{where}.high")
    if low > high:
        raise SpecError(path, where, f"low > high ({low:g} > {high:g})")
    if low == high:
        raise SpecError(path, where, f"empty range (low = high = {low:g})", hint="fix the key in `train`")
    if log and low <= 0:
        raise SpecError(path, f"{where}.low", f"a log range needs low > 0 (got {low:g})")
    check_value(check, low, path, f"{where}.low")
    check_value(check, high, path, f"{where}.high")
    if kind == "float":
        return FloatParam(key, float(low), float(high), log)
    step = check_value(_integer(1), entry.get("step", 1), path, f"{where}.step")
    if log and step != 1:
        raise SpecError(path, f"{where}.step", "a log range of integers takes no step")
    if step > high - low:
        raise SpecError(path, f"{where}.step", f"larger than the range ({step} > {high - low})")
    return IntParam(key, int(low), int(high), step, log)


def _values(param: Param) -> list[Any]:
    if isinstance(param, CategoricalParam):
        return list(param.choices)
    return [param.low, param.high]


def _check_algorithms(
    fixed: Mapping[str, Any], search: tuple[Param, ...], path: str, available: tuple[str, ...] | None
) -> None:
    algo = next((p for p in search if p.name == "algorithm"), None)
    refuse_unavailable(
        _values(algo) if algo is not None else [fixed["algorithm"]],
        available if available is not None else ALGORITHMS,
        path,
        "search.algorithm" if algo is not None else "train.algorithm",
    )


@dataclass(frozen=True)
class TrialCost:
    """The most one trial of a study can cost, over the corners of its search space."""

    train_steps: int
    snapshots: int
    iterations: int = 0


def _corners(fixed: Mapping[str, Any], search: tuple[Param, ...]) -> Iterator[dict[str, Any]]:
    """Every combination of each searched key's extremes (a categorical key's every choice) over the
    fixed keys: the cross-key limits are monotone in each key, so a search space breaks one somewhere
    only if it breaks it at a corner."""
    names = [p.name for p in search]
    options = [_values(p) for p in search]
    for combo in itertools.product(*options):
        yield {**fixed, **dict(zip(names, combo, strict=True))}


def _check_corners(fixed: Mapping[str, Any], search: tuple[Param, ...], path: str) -> TrialCost:
    """Refuse a search space with a corner the grid would refuse (batch_size > horizon, too many
    samples or iterations per run, ...); the largest trial's env steps and snapshots."""
    if math.prod(len(_values(p)) for p in search) > MAX_CORNERS:
        raise SpecError(
            path,
            "search",
            f"has more than {MAX_CORNERS:,} corners (extremes x choices) to check",
            hint="search fewer keys or fewer choices at once",
        )
    searched = {p.name for p in search}
    train_steps = snapshots = most_iterations = 0
    for corner in _corners(fixed, search):
        config = recorded_config(corner)
        for key, problem in cross_key_problems(config):
            at = ", ".join(f"{k}={param_label(corner[k])}" for k in sorted(searched))
            where = f"search.{key}" if key in searched else f"train.{key}"
            raise SpecError(path, where, f"{problem} at the search's corner {at}")
        iterations = min(iterations_of(config), MAX_ITERATIONS)
        train_steps = max(train_steps, iterations * iteration_timesteps_of(config))
        snapshots = max(snapshots, math.ceil(iterations / config["snapshot_every"]))
        most_iterations = max(most_iterations, iterations)
    return TrialCost(train_steps, snapshots, most_iterations)


def trial_cost(spec: TuneSpec) -> TrialCost:
    """The most one trial of `spec` can cost (its largest corner): env steps, snapshots, iterations."""
    return _check_corners(spec.fixed, spec.search, spec.path)


def _parse_objective(raw: Any, path: str) -> Objective:
    if raw is None:
        return Objective()
    if isinstance(raw, str):
        raw = {"metric": raw}
    if not isinstance(raw, dict):
        raise SpecError(path, "objective", f"must be {' or '.join(METRICS)}, or a mapping with `metric`")
    refuse_unknown(
        raw, {"metric", "threshold", "episodes", "steps_per_seed", "deterministic"}, path, "objective."
    )
    metric = raw.get("metric", "best_snapshot")
    if metric not in METRICS:
        raise SpecError(path, "objective.metric", f"must be one of {', '.join(METRICS)} (got {metric!r})")
    threshold = raw.get("threshold")
    if threshold is not None:
        threshold = check_value(_number(), threshold, path, "objective.threshold")
    if metric == "threshold_area" and threshold is None:
        raise SpecError(path, "objective.threshold", "threshold_area needs a threshold (a return)")
    deterministic = boolean(raw.get("deterministic", True), path, "objective.deterministic")
    return Objective(
        metric=metric,
        threshold=threshold,
        episodes=check_value(
            EVALUATE_KEYS["episodes"].check, raw.get("episodes", 4), path, "objective.episodes"
        ),
        steps_per_seed=check_value(
            EVALUATE_KEYS["steps_per_seed"].check,
            raw.get("steps_per_seed", 1000),
            path,
            "objective.steps_per_seed",
        ),
        deterministic=deterministic,
    )


def _options(raw: Any, path: str, key: str, kinds: tuple[str, ...], default: str) -> dict[str, Any]:
    """A sampler or pruner entry as a mapping with its type: `name` alone is `{type: name}`."""
    if raw is None:
        raw = {"type": default}
    if isinstance(raw, str):
        raw = {"type": raw}
    if not isinstance(raw, dict):
        raise SpecError(path, key, f"must be one of {', '.join(kinds)} or a mapping with `type`")
    kind = raw.get("type", default)
    if kind not in kinds:
        nearest = strict_yaml.nearest(kind, kinds) if isinstance(kind, str) else None
        raise SpecError(
            path,
            f"{key}.type",
            f"must be one of {', '.join(kinds)} (got {strict_yaml.quoted(kind)})"
            + (f"; did you mean {nearest}?" if nearest else ""),
        )
    return {**raw, "type": kind}


def _parse_sampler(raw: Any, path: str, search: tuple[Param, ...]) -> dict[str, Any]:
    """The TuneSpec fields of the `sampler` entry."""
    entry = _options(raw, path, "sampler", SAMPLERS, "tpe")
    kind = entry["type"]
    refuse_unknown(entry, SAMPLER_KEYS[kind], path, "sampler.")
    seed = check_value(
        _integer(0, MAX_SEED, "numpy takes 32-bit seeds"), entry.get("seed", 0), path, "sampler.seed"
    )
    startup = None
    if "n_startup_trials" in entry:
        startup = check_value(
            _integer(0, GridLimits().runs, "no study has more trials"),
            entry["n_startup_trials"],
            path,
            "sampler.n_startup_trials",
        )
    numeric = [p.name for p in search if not isinstance(p, CategoricalParam)]
    if kind == "cmaes" and len(numeric) < 2:
        raise SpecError(
            path,
            "sampler.type",
            "cmaes needs two or more float or int keys in `search` "
            f"({len(numeric)} here: {', '.join(numeric) or 'none'}); with fewer it only draws at random",
            hint="use tpe or random, or search more numeric keys",
        )
    return {"sampler": kind, "sampler_seed": seed, "sampler_startup_trials": startup}


def _parse_pruner(raw: Any, path: str, iterations: int) -> dict[str, Any]:
    """The TuneSpec fields of the `pruner` entry; `iterations` is the longest trial's (hyperband's
    largest resource unless the file gives one)."""
    entry = _options(raw, path, "pruner", PRUNERS, "median")
    kind = entry["type"]
    refuse_unknown(entry, PRUNER_KEYS[kind], path, "pruner.")
    fields: dict[str, Any] = {"pruner": kind}
    if kind == "median":
        fields["pruner_startup_trials"] = check_value(
            _integer(0, GridLimits().runs, "no study has more trials"),
            entry.get("n_startup_trials", 2),
            path,
            "pruner.n_startup_trials",
        )
        fields["pruner_warmup_steps"] = check_value(
            _integer(0, MAX_ITERATIONS, "no run has more iterations"),
            entry.get("n_warmup_steps", 0),
            path,
            "pruner.n_warmup_steps",
        )
        return fields
    if kind == "none":
        return fields
    fields["pruner_reduction_factor"] = check_value(
        _integer(2, 1000, "each rung keeps 1/reduction_factor of the trials"),
        entry.get("reduction_factor", REDUCTION_FACTORS[kind]),
        path,
        "pruner.reduction_factor",
    )
    resource = _integer(1, MAX_ITERATIONS, "no run has more iterations")
    if kind == "successive_halving":
        low = entry.get("min_resource", AUTO)
        fields["pruner_min_resource"] = (
            None if low == AUTO else check_value(resource, low, path, "pruner.min_resource")
        )
        fields["pruner_min_early_stopping_rate"] = check_value(
            _integer(0, 64, "rungs past the 64th are never reached"),
            entry.get("min_early_stopping_rate", 0),
            path,
            "pruner.min_early_stopping_rate",
        )
        return fields
    low = check_value(resource, entry.get("min_resource", 1), path, "pruner.min_resource")
    high = entry.get("max_resource", AUTO)
    high = iterations if high == AUTO else check_value(resource, high, path, "pruner.max_resource")
    if low > high:
        raise SpecError(
            path,
            "pruner.min_resource",
            f"{low:,} iterations is more than the largest resource ({high:,}"
            + ("" if "max_resource" in entry else ": the longest trial's iterations")
            + ")",
            hint="a trial is pruned at rungs between min_resource and max_resource iterations",
        )
    fields["pruner_min_resource"] = low
    fields["pruner_max_resource"] = high
    return fields


def param_label(value: Any) -> str:
    """How a sampled value is shown: floats to 4 significant digits."""
    if isinstance(value, float) and math.isfinite(value):
        return f"{value:.4g}"
    return str(value)
