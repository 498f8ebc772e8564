"""The training configuration: every grid key declared once, with its type, default, range and doc.

Each field of `TrainConfig` is a grid key (except `source`, the grid's top-level env). Its metadata
holds a one-line doc and a `Range`, whose `why` says what physical or practical reason sets its bounds.
Grid validation (`orchestrator.grid.spec`), `TrainConfig` itself and the README's key table all read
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
REWARD_NORMALIZERS = ("none", "return")
TIMESTEPS_COUNTED = ("all", "protagonist")
TANH_KERNELS = ("torch", "numpy")

MAX_SAMPLES_PER_ITERATION = 2**20
"""num_envs * horizon: a Humanoid rollout buffer of 2^20 float64 observations (348 each) is ~2.9 GB"""
MAX_ITERATIONS = 1_000_000
"""iterations of one run: each writes a train_metrics row per phase, and a report plots them all"""
MAX_EPISODE_STEPS = 1_000_000
"""an episode's time limit, in training and in evaluation"""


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
    max_episode_steps: int | None = key(
        None,
        "time limit of a training episode in steps; null: the env's own (1000 in v5)",
        Range(
            "int",
            1,
            MAX_EPISODE_STEPS,
            optional=True,
            why="an episode ends by time at most once per 10^6 steps: past that it is one endless episode",
        ),
    )
    batch_size: int | None = key(
        64,
        "minibatch size per env: a gradient step uses batch_size * num_envs samples "
        "(null where minibatch_size is given)",
        Range("int", 1, 65536, optional=True, why="a minibatch is part of one rollout: at most horizon"),
    )
    minibatch_size: int | None = key(
        None,
        "samples in one gradient step over all envs, as SB3's batch_size (give it or batch_size)",
        Range(
            "int",
            1,
            MAX_SAMPLES_PER_ITERATION,
            optional=True,
            why="a minibatch is part of one rollout: at most num_envs x horizon",
        ),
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
    max_grad_norm: float | None = key(
        None,
        "clip the global gradient norm of each minibatch step (policy and critic together) to this "
        "before Adam, as SB3's max_grad_norm; null: no clipping (ppo1)",
        Range(
            "float",
            0,
            1e6,
            lo_open=True,
            optional=True,
            why="a norm is positive; SB3 uses 0.5",
        ),
    )
    tanh_kernel: str = key(
        "torch",
        "the kernel of training's torch tanh (the update, the critic's values, the log-probs): torch "
        "(orch's numbers to the bit) or numpy's SIMD one, which the rollout's policy uses (faster; "
        "its last bit differs in a third of the values, both within 1 ulp)",
        _choice(*TANH_KERNELS),
    )
    reward_scale: float = key(
        1.0,
        "rewards multiplied by this before GAE and the value targets (training returns stay unscaled)",
        _float(
            0,
            100,
            "only the critic's target scale changes (advantages are standardised); Baselines' ppo1 "
            "scripts use 0.1",
            lo_open=True,
        ),
    )
    reward_normalizer: str = key(
        "none",
        "none, or return: rewards divided by the running std of the discounted return and clipped to "
        "±10 before GAE (SB3's VecNormalize norm_reward)",
        _choice(*REWARD_NORMALIZERS),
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
    timesteps_counted: str = key(
        "all",
        "the env steps total_timesteps counts: all, or the protagonist's rollouts alone (RARL family: "
        "the thesis's budget)",
        _choice(*TIMESTEPS_COUNTED),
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
    adversary_body: str | None = key(
        None,
        "body the adversary pushes (hopper: torso, thigh, leg or foot; humanoid: torso, lwaist or "
        "pelvis); null: the env's default (hopper foot, humanoid torso)",
        Range("str", optional=True),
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
        problem = minibatch_problem(self.batch_size, self.minibatch_size)
        if problem:
            raise ValueError(problem[1])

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

    @property
    def minibatch(self) -> int:
        """Samples in one gradient step (see `minibatch_of`)."""
        return minibatch_of(vars(self))


def _given(config: Mapping[str, Any], name: str) -> Any:
    """`config[name]`, or the key's default where a recorded config leaves it out (`ADDED_KEYS`)."""
    return config[name] if name in config else _defaults((name,))[name]


def minibatch_of(config: Mapping[str, Any]) -> int:
    """Samples in one gradient step of `config`: minibatch_size, else batch_size per env; at most
    one phase's rollout (`workers.algos.update.ppo_update` takes a larger one as the whole batch)."""
    total = _given(config, "minibatch_size")
    if total is None:
        total = config["batch_size"] * config["num_envs"]
    return min(total, config["num_envs"] * config["horizon"])


def adam_steps_of(config: Mapping[str, Any]) -> int:
    """Gradient steps one phase's update takes: epochs x whole minibatches of its rollout."""
    return config["epochs"] * ((config["num_envs"] * config["horizon"]) // minibatch_of(config))


def minibatch_problem(batch_size: int | None, minibatch_size: int | None) -> tuple[str, str] | None:
    """(key, message) where the minibatch is given twice or not at all."""
    if batch_size is not None and minibatch_size is not None:
        return (
            "minibatch_size",
            f"is given with batch_size ({minibatch_size} in all and {batch_size} per env): give one "
            "(batch_size: null to use minibatch_size)",
        )
    if batch_size is None and minibatch_size is None:
        return ("batch_size", "is null and minibatch_size is not given: give one of them")
    return None


def iteration_timesteps_of(config: Mapping[str, Any]) -> int:
    """env steps one training iteration of `config` takes: an RARL iteration is iterations_pro
    protagonist rollouts and iterations_adv adversary rollouts"""
    return protagonist_timesteps_of(config) + adversary_timesteps_of(config)


def protagonist_timesteps_of(config: Mapping[str, Any]) -> int:
    """env steps of one iteration's protagonist rollouts (all of a PPO iteration's)"""
    rarl = config["algorithm"] in RARL_ALGORITHMS
    return config["num_envs"] * config["horizon"] * (config["iterations_pro"] if rarl else 1)


def adversary_timesteps_of(config: Mapping[str, Any]) -> int:
    """env steps of one iteration's adversary rollouts (none for PPO)"""
    rarl = config["algorithm"] in RARL_ALGORITHMS
    return config["num_envs"] * config["horizon"] * config["iterations_adv"] if rarl else 0


def counted_timesteps_of(config: Mapping[str, Any]) -> int:
    """env steps of one iteration that total_timesteps counts (`timesteps_counted`)"""
    if _given(config, "timesteps_counted") == "protagonist":
        return protagonist_timesteps_of(config)
    return iteration_timesteps_of(config)


def iterations_of(config: Mapping[str, Any]) -> int:
    """Iterations a run of `config` trains for: total_timesteps rounded up to whole iterations, of
    all env steps or of the protagonist's (`timesteps_counted`)."""
    return math.ceil(config["total_timesteps"] / counted_timesteps_of(config))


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


ADDED_KEYS = (
    "update_normalizer",
    "max_episode_steps",
    "minibatch_size",
    "reward_scale",
    "reward_normalizer",
    "timesteps_counted",
    "adversary_body",
    "max_grad_norm",
    "tanh_kernel",
)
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
    defaults, batch_size null where it is at its default and minibatch_size is given, and the
    `ADDED_KEYS` left out where they are at theirs."""
    config = dict(config)
    if config["algorithm"] == "ppo":
        config.update(_defaults(RARL_ONLY_KEYS))
    if (
        _given(config, "minibatch_size") is not None
        and config["batch_size"] == _defaults(("batch_size",))["batch_size"]
    ):
        config["batch_size"] = None  # the minibatch is given in all: batch_size per env is not
    return without_added_defaults(config)


def with_added_defaults(config: Mapping[str, Any]) -> dict[str, Any]:
    """`config` with every absent `ADDED_KEYS` key at its default (what `TrainConfig.from_dict` reads)."""
    return {**_defaults(ADDED_KEYS), **config}


RARL_ONLY_KEYS = (
    "adversary_entropy_coef",
    "iterations_pro",
    "iterations_adv",
    "adversary_max_force",
    "adversary_body",
    "timesteps_counted",
    "curriculum",
    "curriculum_last_t",
    "chi",
)
"""keys that only the RARL family reads: a PPO run takes their defaults"""


def cross_key_problems(config: Mapping[str, Any]) -> list[tuple[str, str]]:
    """(key, message) for each limit that involves several keys of a resolved config."""
    problems = []
    batch_size, minibatch_size = config["batch_size"], _given(config, "minibatch_size")
    if (problem := minibatch_problem(batch_size, minibatch_size)) is not None:
        problems.append(problem)
    if batch_size is not None and batch_size > config["horizon"]:
        problems.append(("batch_size", f"must be <= horizon ({batch_size} > {config['horizon']})"))
    samples = config["num_envs"] * config["horizon"]
    if minibatch_size is not None and minibatch_size > samples:
        problems.append(
            (
                "minibatch_size",
                f"must be <= num_envs x horizon ({minibatch_size} > {config['num_envs']} x "
                f"{config['horizon']}): a minibatch is part of one rollout",
            )
        )
    if _given(config, "max_episode_steps") is not None and "max_episode_steps=" in str(
        config.get("source", "")
    ):
        problems.append(
            (
                "max_episode_steps",
                f"is given and the source {config['source']!r} has a time limit of its own: give it once",
            )
        )
    body = _given(config, "adversary_body")
    if body is not None and config["algorithm"] in RARL_ALGORITHMS:
        from workers.envs.registry import adversary_bodies

        bodies = adversary_bodies(str(config.get("source", "hopper")))
        if body not in bodies:
            problems.append(("adversary_body", f"must be one of {', '.join(bodies)} (got {body!r})"))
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
