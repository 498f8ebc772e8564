"""The training configuration: every grid key declared once, with its type, default, range and doc.

Each field of `TrainConfig` is a grid key (except `source`, the grid's top-level env). Its metadata
holds a one-line doc and a `Range`, whose `why` says what physical or practical reason sets its bounds.
Grid validation (`orchestrator.spec`), `TrainConfig` itself and the README's key table all read
these declarations; nothing here imports torch, so `orch submit` validates without it.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

ALGORITHMS = ("ppo", "rarl", "sc-rarl", "acc-rarl")
RARL_ALGORITHMS = ("rarl", "sc-rarl", "acc-rarl")
IMPLEMENTED_ALGORITHMS = ALGORITHMS
"""what `workers.train.make_algorithm` can build; grid validation refuses the others"""
SCHEDULES = ("constant", "linear")
CURRICULA = ("none", "last_t", "ps")
UPDATE_NORMALIZERS = ("updated", "collected")

MAX_SAMPLES_PER_ITERATION = 2**20
"""num_envs * horizon: a Humanoid rollout buffer of 2^20 float64 observations (348 each) is ~2.9 GB"""
MAX_ITERATIONS = 1_000_000
"""iterations of one run: each writes a train_metrics row per phase, and a report plots them all"""


def format_bound(x: float) -> str:
    """A bound as written in docs and errors: 1024, 2147483647, 0.01, 1e10."""
    if float(x).is_integer():
        n = int(x)
        k = len(str(abs(n))) - 1
        return f"{'-' if n < 0 else ''}1e{k}" if k >= 6 and abs(n) == 10**k else str(n)
    return f"{x:g}"


@dataclass(frozen=True)
class Range:
    """The values a key takes: its kind, its bounds (open or closed) or choices, and why."""

    kind: Literal["int", "float", "choice", "str"]
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple[str, ...] = ()
    optional: bool = False
    """None is also accepted (and means "the env's default")"""
    why: str = ""

    @property
    def text(self) -> str:
        """E.g. "[1, 1024]", "(0, 1)", "ppo | rarl", "(0, 1000] or null"."""
        if self.kind == "choice":
            text = " | ".join(self.choices)
        elif self.kind == "str":
            text = "text"
        else:
            lo = "-inf" if self.lo is None else format_bound(self.lo)
            hi = "inf" if self.hi is None else format_bound(self.hi)
            left = "(" if self.lo_open or self.lo is None else "["
            right = ")" if self.hi_open or self.hi is None else "]"
            text = f"{left}{lo}, {hi}{right}"
            if self.kind == "int":
                text = f"integer in {text}"
        return f"{text} or null" if self.optional else text

    def check(self, value: Any) -> Any:
        """The value typed (int, float, str or None); ValueError saying what is allowed."""
        if value is None and self.optional:
            return None
        if self.kind in ("choice", "str"):
            if self.kind == "str" and not isinstance(value, str):
                raise ValueError(f"must be a string (got {_shown(value)})")
            if self.kind == "choice" and value not in self.choices:
                raise ValueError(f"must be one of {', '.join(self.choices)} (got {_shown(value)})")
            return value
        number = self._number(value)
        if self.lo is not None and (number <= self.lo if self.lo_open else number < self.lo):
            raise ValueError(f"must be in {self.text} (got {_shown(value)})")
        if self.hi is not None and (number >= self.hi if self.hi_open else number > self.hi):
            raise ValueError(f"must be in {self.text} (got {_shown(value)})")
        return number

    def _number(self, value: Any) -> int | float:
        if self.kind == "int":
            if isinstance(value, float) and value.is_integer():
                value = int(value)
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"expected an integer, got {_shown(value)}")
            return value
        if isinstance(value, bool) or not isinstance(value, int | float | str):
            raise ValueError(f"expected a number, got {_shown(value)}")
        try:
            number = float(value)
        except (ValueError, OverflowError):
            raise ValueError(f"expected a finite number, got {_shown(value)}") from None
        if not math.isfinite(number):
            raise ValueError(f"expected a finite number, got {_shown(value)}")
        return number


def _shown(value: Any, limit: int = 60) -> str:
    """repr() of a user value, cut to `limit` characters."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[: limit - 5]}...{text[-2:]}"


def key(default: Any, doc: str, valid: Range) -> Any:
    """A config field: its default, one-line doc and range, declared in one place."""
    return field(default=default, metadata={"doc": doc, "range": valid})


def _int(lo: int, hi: int, why: str) -> Range:
    return Range("int", lo, hi, why=why)


def _float(
    lo: float, hi: float, why: str, *, lo_open: bool = False, hi_open: bool = False, optional: bool = False
) -> Range:
    return Range("float", lo, hi, lo_open=lo_open, hi_open=hi_open, optional=optional, why=why)


def _choice(*choices: str) -> Range:
    return Range("choice", choices=choices)


_ENTROPY_WHY = "advantages are standardised to unit scale: at 1 the bonus outweighs the policy gradient"


ADVERSARY_FORCE_RANGE = _float(
    0,
    1000,
    "the Humanoid weighs 412 N: a push of more than 1000 N throws any robot over",
    lo_open=True,
    optional=True,
)


RUN_KEYS = ("init_from",)
"""keys of a run's config that are not training keys: where the run starts (`init_from`, resolved by
the orchestrator to a snapshot that the training job is handed), not how it trains"""


@dataclass(frozen=True)
class TrainConfig:
    """One training run (thesis Table 5.1); every field but `source` is a grid key."""

    source: str = key("hopper", "source env name, e.g. hopper or hopper?torso_mass=6", Range("str"))
    algorithm: str = key(
        "ppo", "the training algorithm (the RARL family: docs/rarl.md)", _choice(*ALGORITHMS)
    )
    seed: int = key(
        0,
        "seed of the networks, the sampling and (seed + i) of env i",
        _int(0, 2**31 - 1, "a 32-bit signed int: every RNG and the database's integer columns take it"),
    )
    clip: float = key(
        0.2,
        "PPO clipping parameter ε (strict clipping: down to 0.01)",
        _float(
            0,
            1,
            "ε = 0 stops learning; at ε = 1 the ratio is clipped to [0, 2], past it 1 - ε bounds nothing",
            lo_open=True,
        ),
    )
    clip_schedule: str = key(
        "constant", "clip constant, or decayed with the lr multiplier", _choice(*SCHEDULES)
    )
    lr: float = key(
        3e-4,
        "Adam step size α",
        _float(0, 1, "Adam moves each weight by about lr: past 1 it diverges", lo_open=True),
    )
    lr_schedule: str = key(
        "constant",
        "lr constant, or decayed linearly to lr/iterations at the end",
        _choice(*SCHEDULES),
    )
    num_envs: int = key(
        16,
        "seeded envs sampled in parallel (the thesis's 16 processes)",
        _int(1, 1024, "each env is a MuJoCo instance in the training job's memory; 16 in the thesis"),
    )
    horizon: int = key(
        2048,
        "steps per env per iteration",
        _int(1, 65536, "the rollout buffer is horizon x num_envs samples (at most 2^20 together)"),
    )
    batch_size: int = key(
        64,
        "minibatch size per env: a gradient step uses batch_size * num_envs samples",
        _int(1, 65536, "a minibatch is part of one rollout: at most horizon"),
    )
    epochs: int = key(
        10,
        "passes over each iteration's samples",
        _int(1, 1000, "cost grows linearly with epochs; PPO uses 3-30, past 1000 it only overfits one batch"),
    )
    gamma: float = key(0.99, "discount γ", _float(0, 1, "a discount: 0 < γ <= 1", lo_open=True))
    lam: float = key(0.95, "GAE λ", _float(0, 1, "GAE interpolates TD (0) and Monte Carlo (1)"))
    entropy_coef: float = key(0.0, "entropy bonus coefficient of the protagonist", _float(0, 1, _ENTROPY_WHY))
    vf_coef: float = key(
        1.0,
        "value loss coefficient (ppo1: 1)",
        _float(0, 100, "weights the value loss against the unit-scale policy loss; 0.5-1 is usual"),
    )
    update_normalizer: str = key(
        "updated",
        "observation statistics the update normalises its batch with: updated with the rollout (ppo1) "
        "or as the rollout was collected (SB3)",
        _choice(*UPDATE_NORMALIZERS),
    )
    total_timesteps: int = key(
        1_000_000,
        "env steps to train for, over all envs (rounded up to whole iterations)",
        _int(1, 10**10, "10^10 steps is about a core-year at the measured training speed"),
    )
    snapshot_every: int = key(
        10,
        "iterations between snapshots (the last iteration is always snapshotted)",
        _int(1, MAX_ITERATIONS, "no run has more iterations than 10^6"),
    )
    adversary_entropy_coef: float = key(
        0.0, "entropy bonus coefficient of the adversary (RARL family)", _float(0, 1, _ENTROPY_WHY)
    )
    iterations_pro: int = key(
        1, "protagonist iterations per RARL round", _int(1, 100, "RARL alternates phases: 1-10 in practice")
    )
    iterations_adv: int = key(
        1, "adversary iterations per RARL round", _int(1, 100, "RARL alternates phases: 1-10 in practice")
    )
    adversary_max_force: float | None = key(
        None,
        "bound on each component of the adversary's force in N; null: the env's default (5 or 13)",
        ADVERSARY_FORCE_RANGE,
    )
    curriculum: str = key(
        "none",
        "adversary of the protagonist's rollouts: none, last_t or ps (see docs/rarl.md)",
        _choice(*CURRICULA),
    )
    curriculum_last_t: int = key(
        10,
        "T of the last-T-adversaries curriculum",
        _int(1, 1000, "each past adversary is kept (in the store) to be drawn from"),
    )
    chi: float = key(
        0.5,
        "χ of the PS-Curriculum: the adversary of an iteration ~ Uniform(χ v, v), v the newest",
        _float(0, 1, "a fraction of the newest adversary's index", lo_open=True),
    )

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            try:
                value = f.metadata["range"].check(getattr(self, f.name))
            except ValueError as exc:
                raise ValueError(f"{f.name} {exc}") from None
            if value is not getattr(self, f.name):
                object.__setattr__(self, f.name, value)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TrainConfig:
        """Build from a mapping of field names (a run's config: `RUN_KEYS` are left out); an unknown
        key is a TypeError naming it."""
        names = [f.name for f in dataclasses.fields(cls)]
        d = {k: v for k, v in d.items() if k not in RUN_KEYS}
        unknown = sorted(set(d) - set(names))
        if unknown:
            raise TypeError(f"unknown training config key {unknown[0]!r} (known: {', '.join(names)})")
        return cls(**d)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @property
    def is_rarl(self) -> bool:
        return self.algorithm in RARL_ALGORITHMS

    @property
    def iteration_timesteps(self) -> int:
        """env steps one training iteration takes (see `iteration_timesteps_of`)"""
        return iteration_timesteps_of(vars(self))

    @property
    def iterations(self) -> int:
        return iterations_of(vars(self))


def iteration_timesteps_of(config: Mapping[str, Any]) -> int:
    """env steps one training iteration of `config` takes: an RARL iteration is iterations_pro
    protagonist rollouts and iterations_adv adversary rollouts"""
    rarl = config["algorithm"] in RARL_ALGORITHMS
    rollouts = config["iterations_pro"] + config["iterations_adv"] if rarl else 1
    return config["num_envs"] * config["horizon"] * rollouts


def iterations_of(config: Mapping[str, Any]) -> int:
    """Iterations a run of `config` trains for: total_timesteps rounded up to whole iterations."""
    return math.ceil(config["total_timesteps"] / iteration_timesteps_of(config))


@dataclass(frozen=True)
class KeySpec:
    """One grid key, as `TrainConfig` declares it."""

    name: str
    type: str
    default: Any
    doc: str
    range: Range

    def check(self, value: Any) -> Any:
        return self.range.check(value)


def grid_keys() -> dict[str, KeySpec]:
    """Every training key of a grid file, in declaration order."""
    return {
        f.name: KeySpec(f.name, str(f.type), f.default, f.metadata["doc"], f.metadata["range"])
        for f in dataclasses.fields(TrainConfig)
        if f.name != "source"
    }


ADDED_KEYS = ("update_normalizer",)
"""keys added after runs were first recorded: a resolved config leaves them out while they are at
their default (`without_added_defaults`), so the runs recorded before them keep their configs and
run keys, and a grid resubmitted unchanged matches them"""


def _defaults(names: Sequence[str]) -> dict[str, Any]:
    """The `TrainConfig` defaults of the keys `names`."""
    return {f.name: f.default for f in dataclasses.fields(TrainConfig) if f.name in names}


def without_added_defaults(config: Mapping[str, Any]) -> dict[str, Any]:
    """`config` without the `ADDED_KEYS` that are at their default."""
    defaults = _defaults(ADDED_KEYS)
    return {k: v for k, v in config.items() if not (k in defaults and v == defaults[k])}


def recorded_config(config: Mapping[str, Any]) -> dict[str, Any]:
    """A resolved run config as it is recorded and keyed: a PPO run's RARL-only keys at their
    defaults, and the `ADDED_KEYS` left out where they are at theirs."""
    config = dict(config)
    if config["algorithm"] == "ppo":
        config.update(_defaults(RARL_ONLY_KEYS))
    return without_added_defaults(config)


def with_added_defaults(config: Mapping[str, Any]) -> dict[str, Any]:
    """`config` with every absent `ADDED_KEYS` key at its default (what `TrainConfig.from_dict` reads)."""
    return {**_defaults(ADDED_KEYS), **config}


RARL_ONLY_KEYS = (
    "adversary_entropy_coef",
    "iterations_pro",
    "iterations_adv",
    "adversary_max_force",
    "curriculum",
    "curriculum_last_t",
    "chi",
)
"""keys that only the RARL family reads: a PPO run takes their defaults"""


def cross_key_problems(config: Mapping[str, Any]) -> list[tuple[str, str]]:
    """(key, message) for each limit that involves several keys of a resolved config."""
    problems = []
    if config["batch_size"] > config["horizon"]:
        problems.append(("batch_size", f"must be <= horizon ({config['batch_size']} > {config['horizon']})"))
    samples = config["num_envs"] * config["horizon"]
    if samples > MAX_SAMPLES_PER_ITERATION:
        problems.append(
            (
                "horizon",
                f"num_envs x horizon must be <= 2^20 = {MAX_SAMPLES_PER_ITERATION:,} samples per iteration "
                f"(got {config['num_envs']} x {config['horizon']}): the rollout buffer has to fit in memory",
            )
        )
    else:
        iterations = iterations_of(config)
        if iterations > MAX_ITERATIONS:
            problems.append(
                (
                    "total_timesteps",
                    f"gives {iterations:,} iterations, more than {MAX_ITERATIONS:,} "
                    f"(each writes a metrics row): raise num_envs or horizon",
                )
            )
    return problems
