"""`orch submit --dry-run`: what a grid expands to and what it will cost.

Costs are priced from this machine's measured rates (`orchestrator.grid.calibration`: recorded runs, a
cache, a short calibration), and the whole grid's wall time from the slot plan the scheduler follows
(`wall_estimate`), with a range."""

from __future__ import annotations

import dataclasses
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from orchestrator.grid.calibration import (
    Cache,
    Layout,
    Rate,
    evaluation_rates,
    parallel_speedup,
    startup_seconds,
    training_rates,
    usable_cpus,
)
from orchestrator.grid.spec import GridSpec
from orchestrator.scheduler.slots import slot_limits
from orchestrator.settings import Settings
from workers.config import RARL_ONLY_KEYS, adam_steps_of, minibatch_of, with_added_defaults


def _axes(grid: GridSpec) -> list[str]:
    """Config keys whose value differs between runs (one pass over the runs; a key a recorded config
    leaves out at its default counts as that default, and a PPO run's RARL-only keys do not count)."""
    values: dict[str, set[str]] = {}
    for run in grid.runs:
        for k, v in with_added_defaults(run.config).items():
            if run.algorithm == "ppo" and k in RARL_ONLY_KEYS:
                continue  # a PPO run takes their defaults: not a difference a grid asked for
            values.setdefault(k, set()).add(str(v))
    return sorted(k for k, seen in values.items() if len(seen) > 1)


@dataclass(frozen=True)
class UpdateLayout:
    """How the runs of a grid that share it cut each rollout into gradient steps."""

    minibatch: int
    """samples in one gradient step, over all envs"""
    num_envs: int
    adam_steps: int
    """gradient steps per phase iteration (epochs x whole minibatches)"""
    runs: int

    @property
    def text(self) -> str:
        per_env = self.minibatch / self.num_envs
        shown = f"{per_env:.0f}" if per_env.is_integer() else f"{per_env:.1f}"
        return (
            f"{self.minibatch:,} in all ({shown} per env x {self.num_envs} envs), "
            f"{self.adam_steps:,} Adam steps an iteration"
        )


def update_layouts(grid: GridSpec) -> list[UpdateLayout]:
    """The grid's distinct minibatch layouts, each with how many runs use it (an RARL iteration
    takes this many steps in each of its phases)."""
    counts = Counter(
        (minibatch_of(r.config), r.config["num_envs"], adam_steps_of(r.config)) for r in grid.runs
    )
    return [UpdateLayout(m, n, steps, runs) for (m, n, steps), runs in sorted(counts.items())]


# --- the whole grid's wall time, from the slot plan -----------------------------------------------------

MIN_SPREAD = 0.25
"""the range printed is at least ±25%: a shared machine's speed drifts by 10-20% within minutes
(BENCHMARKS.md), more than one calibration sees"""


@dataclass(frozen=True)
class RunCost:
    """One run's work, in seconds of its own job."""

    train_s: float
    """its training job's wall time: its start and every iteration, at `train_cpus` CPUs"""
    last_eval_s: float
    """one evaluation job of its last snapshot on one target (the end of its chain)"""


@dataclass(frozen=True)
class WallPlan:
    """A grid's work as the scheduler would lay it out on this machine."""

    cpus: int
    train_cpus: int
    runs: tuple[RunCost, ...]
    eval_core_s: float
    """every evaluation's CPU-seconds (an evaluation job holds one CPU)"""
    startup_s: float = 0.0
    """what the command pays besides its jobs: Ray's start and stop, a worker's imports (the pool's
    workers start together)"""
    spread: float = 0.0
    """the measurements' relative spread (the largest of the rates used)"""
    speedup: float | None = None
    """how many times one busy CPU's work all `cpus` busy do (None: `cpus`, an ideal machine)"""
    train_speedup: float | None = None
    """the same for a training job's own `train_cpus` processes, which its calibration saw (None:
    `train_cpus`)"""

    def slowdowns(self) -> tuple[float, float]:
        """(a one-CPU job's, a training job's) time with every CPU busy over its time alone, as
        calibrated (1 where jobs never run side by side)."""
        return slowdowns(self.cpus, self.train_cpus, self.speedup, self.train_speedup, self.side_by_side)

    @property
    def side_by_side(self) -> bool:
        """Whether jobs run at the same time: more than one run, or evaluations beside training."""
        return len(self.runs) > 1 or self.eval_core_s > 0


@dataclass(frozen=True)
class WallEstimate:
    seconds: float
    low_s: float
    high_s: float
    spread: float
    """the range's half-width, relative: max(MIN_SPREAD, the measurements' spread)"""
    work_s: float
    """every job's CPU-seconds over the CPUs: the machine never idles"""
    training_s: float
    """the runs alone on the training slots, in order (no more jobs than slots at a time)"""
    chain_s: float
    """the longest run, then its last evaluation: what no number of CPUs shortens"""
    bound: str
    """which of the three sets the estimate: 'work', 'training slots' or 'longest run'"""
    training_slots: int
    slowdown: float = 1.0
    """a one-CPU job's time with every CPU busy over its time alone (`WallPlan.slowdowns`)"""

    def to_dict(self) -> dict[str, object]:
        """Seconds to a tenth, the spread and the slowdown to three places."""
        d = dataclasses.asdict(self)
        ratios = ("spread", "slowdown")
        return {k: round(v, 3 if k in ratios else 1) if isinstance(v, float) else v for k, v in d.items()}


def list_makespan(durations: Sequence[float], slots: int) -> float:
    """When the last of `durations` ends on `slots` slots, each taken in order by the first slot to
    free: the scheduler starts the runs in the grid's order whenever a training slot frees."""
    ends = [0.0] * max(1, slots)
    for d in durations:
        i = ends.index(min(ends))
        ends[i] += d
    return max(ends)


def slowdowns(
    cpus: int, train_cpus: int, speedup: float | None, train_speedup: float | None, side_by_side: bool
) -> tuple[float, float]:
    """(a one-CPU job's, a `train_cpus` training job's) time on `cpus` busy CPUs over its time as
    calibrated (alone, the training job on its own processes): `speedup` busy CPUs do that many
    times one CPU's work, `train_speedup` the training job's own. 1 and 1 on an ideal machine or
    where jobs never run side by side."""
    if not side_by_side:
        return 1.0, 1.0
    busy = cpus / (speedup or cpus)
    own = train_cpus / (train_speedup or train_cpus)
    return max(1.0, busy), max(1.0, busy / own)


def wall_estimate(plan: WallPlan) -> WallEstimate:
    """The grid's wall time on `plan.cpus` CPUs with the work-conserving slots: training and
    evaluation in parallel, no CPU idle while work waits (`orchestrator.scheduler.slots`), so the
    largest of three floors — the work over what the CPUs do all busy, the runs on the training
    slots, the longest run's chain, each job slowed by its neighbours (`WallPlan.slowdowns`) — plus
    the start-up; a range of ±`spread`."""
    limits = slot_limits(plan.cpus, plan.train_cpus)
    one_cpu, training = plan.slowdowns()
    # in one-busy-CPU seconds: a training job calibrated on its own processes did train_speedup's work
    train_work_s = sum(r.train_s for r in plan.runs) * (plan.train_speedup or plan.train_cpus)
    bounds = {
        "work": (train_work_s + plan.eval_core_s) / (plan.speedup or limits.slots),
        "training slots": list_makespan([r.train_s * training for r in plan.runs], limits.max_training),
        "longest run": max((r.train_s * training + r.last_eval_s * one_cpu for r in plan.runs), default=0.0),
    }
    bound = max(bounds, key=lambda k: bounds[k])
    seconds = plan.startup_s + bounds[bound]
    spread = max(MIN_SPREAD, plan.spread)
    return WallEstimate(
        seconds=seconds,
        low_s=seconds * (1 - spread),
        high_s=seconds * (1 + spread),
        spread=spread,
        work_s=bounds["work"],
        training_s=bounds["training slots"],
        chain_s=bounds["longest run"],
        bound=bound,
        training_slots=limits.max_training,
        slowdown=one_cpu,
    )


def base_env(target: str) -> str:
    """The env a target name is built on: 'hopper?torso_mass=6' -> 'hopper'."""
    return target.split("?", 1)[0]


@dataclass(frozen=True)
class GridRates:
    """The rates a grid is priced at: per training layout, per evaluated env, the start-up and the
    CPUs' parallel speed-ups."""

    train: dict[Layout, Rate]
    evaluate: dict[str, Rate]
    startup_s: float
    cache: str
    machine: str
    speedup: float
    """`cpus` busy CPUs' work as a multiple of one's (`calibration.measure_parallel`)"""
    train_speedup: float
    """the same for a training job's `train_cpus`"""


def grid_rates(grid: GridSpec, settings: Settings, train_cpus: int, cpus: int) -> GridRates:
    """Measured rates for every layout and env of `grid` on `cpus` CPUs: recorded, cached or
    calibrated (`orchestrator.grid.calibration`); the cache file keeps what was found."""
    cache = Cache.here()
    configs: dict[Layout, dict[str, object]] = {}
    for run in grid.runs:
        configs.setdefault(Layout.of_config(run.config, train_cpus), run.config)
    e = grid.evaluate
    envs = sorted({base_env(t) for t in e.targets})
    rates = GridRates(
        train=training_rates(configs, settings, cache),
        evaluate=evaluation_rates(envs, e.episodes, e.batch, cache),
        startup_s=startup_seconds(cache, settings.ray_address),
        cache=str(cache.path),
        machine=cache.key,
        speedup=parallel_speedup(cache, grid.source, cpus),
        train_speedup=parallel_speedup(cache, grid.source, train_cpus),
    )
    cache.save()
    return rates


def wall_plan(grid: GridSpec, rates: GridRates, cpus: int, train_cpus: int) -> WallPlan:
    """`grid`'s runs and evaluations in seconds at `rates` (`wall_estimate` lays them out).

    A calibrated rate is a job's alone; a recorded one is taken as a busy machine's (the runs of a
    grid train side by side), so it is sped up by the training slowdown to give the rate alone."""
    e = grid.evaluate
    steps = e.episodes * e.steps_per_seed
    per_snapshot = {t: _evaluation_s(rates.evaluate[base_env(t)], steps) for t in e.targets}
    last_eval = max(per_snapshot.values(), default=0.0)
    eval_core_s = sum(run.snapshots for run in grid.runs) * sum(per_snapshot.values())
    side_by_side = len(grid.runs) > 1 or eval_core_s > 0  # as WallPlan.side_by_side
    _, busy = slowdowns(cpus, train_cpus, rates.speedup, rates.train_speedup, side_by_side)
    runs = []
    for run in grid.runs:
        rate = rates.train[Layout.of_config(run.config, train_cpus)]
        alone = rate.steps_per_s * (busy if rate.basis == "recorded" else 1.0)
        runs.append(RunCost(rate.start_s + run.total_timesteps / alone, last_eval))
    used = [*rates.train.values(), *rates.evaluate.values()]
    return WallPlan(
        cpus=cpus,
        train_cpus=train_cpus,
        runs=tuple(runs),
        eval_core_s=eval_core_s,
        startup_s=rates.startup_s,
        spread=max((r.spread for r in used), default=0.0),
        speedup=rates.speedup,
        train_speedup=rates.train_speedup,
    )


@dataclass(frozen=True)
class ConfigRates:
    """The measured rates one training config and its evaluations are priced at (a tune file's)."""

    train: Rate
    validation: Rate
    heldout: Rate

    def train_s(self, steps: int) -> float:
        return steps / self.train.steps_per_s

    @staticmethod
    def eval_s(rate: Rate, evaluations: int, steps_each: int) -> float:
        """`evaluations` snapshot x target evaluations of `steps_each` env steps: CPU-seconds."""
        return evaluations * _evaluation_s(rate, steps_each)


def config_rates(
    config: Mapping[str, object],
    validation: tuple[str, int],
    heldout: tuple[str, int],
    settings: Settings,
    *,
    batch: int = 8,
    train_cpus: int = 1,
) -> ConfigRates:
    """The rates of `config`'s training layout and of evaluating on (env, seeds per snapshot) at
    `validation`'s and `heldout`'s budgets: recorded, cached or calibrated, as a grid's are."""
    cache = Cache.here()
    layout = Layout.of_config(config, train_cpus)
    train = training_rates({layout: config}, settings, cache)[layout]
    (val,) = evaluation_rates([validation[0]], validation[1], batch, cache).values()
    (held,) = evaluation_rates([heldout[0]], heldout[1], batch, cache).values()
    cache.save()
    return ConfigRates(train, val, held)


def _evaluation_s(rate: Rate, steps: int) -> float:
    """One snapshot's evaluation on one target: its set-up, then its streams' steps."""
    return rate.start_s + steps / rate.steps_per_s


def _rate_doc(rate: Rate) -> dict[str, object]:
    return {
        "steps_per_s": round(rate.steps_per_s),
        "spread": round(rate.spread, 3),
        "basis": rate.basis,
        "detail": rate.detail,
        "measured_at": rate.measured_at,
        "samples": rate.samples,
    }


def grid_estimate(grid: GridSpec, settings: Settings, *, train_cpus: int = 1) -> dict[str, object]:
    """What `grid` expands to and costs, as `orch submit --dry-run --json` prints it."""
    cpus = usable_cpus()
    rates = grid_rates(grid, settings, train_cpus, cpus)
    return estimate_at(grid, rates, wall_plan(grid, rates, cpus, train_cpus))


def estimate_at(grid: GridSpec, rates: GridRates, plan: WallPlan) -> dict[str, object]:
    """`grid_estimate`'s document for rates already measured and the plan laid out from them."""
    cpus, train_cpus = plan.cpus, plan.train_cpus
    wall = wall_estimate(plan)
    train_s = sum(r.train_s for r in plan.runs)
    runs_of = Counter(Layout.of_config(r.config, train_cpus) for r in grid.runs)
    steps_of = Counter[Layout]()
    for r in grid.runs:
        steps_of[Layout.of_config(r.config, train_cpus)] += r.total_timesteps
    train_rate = grid.train_timesteps / sum(steps_of[k] / v.steps_per_s for k, v in rates.train.items())
    eval_rate = grid.eval_timesteps / plan.eval_core_s if plan.eval_core_s else 0.0
    train_h = train_s * train_cpus / 3600
    eval_h = plan.eval_core_s / 3600
    return {
        "experiment": grid.name,
        "source": grid.source,
        "runs": len(grid.runs),
        "runs_by_algorithm": dict(Counter(r.algorithm for r in grid.runs)),
        "axes": _axes(grid),
        "train_timesteps": grid.train_timesteps,
        "train_timesteps_protagonist": grid.protagonist_timesteps,
        "train_timesteps_adversary": grid.adversary_timesteps,
        "minibatches": [
            {
                "minibatch": u.minibatch,
                "num_envs": u.num_envs,
                "adam_steps_per_iteration": u.adam_steps,
                "runs": u.runs,
            }
            for u in update_layouts(grid)
        ],
        "snapshots": grid.snapshots,
        "targets": list(grid.evaluate.targets),
        "eval_episodes": grid.eval_episodes,
        "eval_timesteps": grid.eval_timesteps,
        "train_core_hours": round(train_h, 6),
        "eval_core_hours": round(eval_h, 6),
        "core_hours": round(train_h + eval_h, 6),
        "train_rate_basis": _basis_text([rates.train[k] for k in runs_of]),
        "eval_rate_basis": _basis_text(list(rates.evaluate.values())),
        "train_steps_per_s": round(train_rate),
        "eval_steps_per_s": round(eval_rate),
        "wall_time": {**wall.to_dict(), "cpus": cpus, "train_cpus": train_cpus},
        "estimate_basis": {
            "machine": rates.machine,
            "cache": rates.cache,
            "startup_s": round(rates.startup_s, 2),
            "parallel_speedup": round(rates.speedup, 3),
            "train_parallel_speedup": round(rates.train_speedup, 3),
            "train": [
                {"layout": dataclasses.asdict(layout), "runs": runs_of[layout], **_rate_doc(rate)}
                for layout, rate in rates.train.items()
            ],
            "evaluate": [{"env": env, **_rate_doc(rate)} for env, rate in rates.evaluate.items()],
        },
    }


def _basis_text(rates: Sequence[Rate]) -> str:
    """What the rates rest on, in words: one rate's detail, or how many of each basis."""
    if not rates:
        return "nothing to measure"
    if len(rates) == 1:
        return rates[0].detail
    kinds = Counter(r.basis for r in rates)
    return ", ".join(f"{n} layouts {basis}" for basis, n in sorted(kinds.items()))
