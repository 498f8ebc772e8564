"""`orch submit --dry-run`: what a grid expands to and what it will cost.

Costs are priced from this machine's measured rates (`orchestrator.grid.calibration`: recorded runs, a
cache, a short calibration), and the whole grid's wall time from the slot plan the scheduler follows
(`wall_estimate`), with a range."""

from __future__ import annotations

import dataclasses
import itertools
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from typing import cast

from orchestrator.grid.calibration import (
    Cache,
    Layout,
    Rate,
    evaluation_rates,
    startup_seconds,
    training_rates,
    usable_cpus,
)
from orchestrator.grid.spec import GridSpec
from orchestrator.scheduler.slots import slot_limits
from orchestrator.settings import Settings
from workers.config import RARL_ONLY_KEYS, adam_steps_of, minibatch_of, with_added_defaults

MEASURE_S = 0.5


@dataclass(frozen=True)
class StepRates:
    train_steps_per_s: float
    train_basis: str
    eval_steps_per_s: float
    eval_basis: str


def measure_env_rate(name: str, seconds: float = MEASURE_S) -> float:
    """Env steps/s of one env on one core with a 2x64 tanh policy forward per step.

    The forward is numpy's (the same arithmetic as the training job's NumPy actor), so a dry run
    never imports torch.
    """
    import numpy as np

    from workers.envs import make

    env = make(name)
    obs_dim = cast(tuple[int, ...], env.observation_space.shape)[0]  # Boxes, both
    act_dim = cast(tuple[int, ...], env.action_space.shape)[0]
    rng = np.random.default_rng(0)
    sizes = (obs_dim, 64, 64, act_dim)
    layers = [
        (rng.normal(0, 1 / np.sqrt(n_in), (n_in, n_out)).astype(np.float32), np.zeros(n_out, np.float32))
        for n_in, n_out in itertools.pairwise(sizes)
    ]
    obs, _ = env.reset(seed=0)
    steps = 0
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        h = np.asarray(obs, dtype=np.float32)
        for i, (w, b) in enumerate(layers):
            h = h @ w + b
            if i < len(layers) - 1:
                h = np.tanh(h)
        obs, _, term, trunc, _ = env.step(h.astype(np.float64))
        steps += 1
        if term or trunc:
            obs, _ = env.reset()
    env.close()
    return steps / (time.perf_counter() - start)


def recorded_train_rate(settings: Settings, source: str) -> float | None:
    """Median training steps/s of earlier runs on the same source env, per training job."""
    from pathlib import Path

    from sqlalchemy import select

    from db.models import Experiment, Run, TrainMetric
    from db.session import Database

    if settings.db_url.startswith("sqlite:///") and not Path(settings.db_url[len("sqlite:///") :]).exists():
        return None
    db = Database(settings.db_url, create=False)
    try:
        with db.session() as s:
            rates = sorted(
                r
                for r in s.scalars(
                    select(TrainMetric.steps_per_s)
                    .join(Run, Run.id == TrainMetric.run_id)
                    .join(Experiment, Experiment.id == Run.experiment_id)
                    .where(Experiment.source == source, TrainMetric.steps_per_s.is_not(None))
                    .limit(10_000)
                )
                if r
            )
    except Exception:
        return None
    finally:
        db.dispose()
    return rates[len(rates) // 2] if rates else None


def source_rates(source: str, settings: Settings) -> StepRates:
    """Training and evaluation env steps/s on `source`: recorded ones where earlier runs trained on it,
    else measured here for half a second."""
    env_rate = measure_env_rate(source)
    recorded = recorded_train_rate(settings, source)
    if recorded is not None:
        train, basis = recorded, "median steps/s of earlier training iterations on this source env"
    else:
        train, basis = env_rate, "measured env + policy step rate (PPO updates not included: a lower bound)"
    return StepRates(train, basis, env_rate, f"measured {source} step rate with policy inference")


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
    """a job process's start and imports, paid once per worker of the pool (they start together)"""
    spread: float = 0.0
    """the measurements' relative spread (the largest of the rates used)"""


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

    def to_dict(self) -> dict[str, object]:
        """Seconds to a tenth, the spread to three places."""
        d = dataclasses.asdict(self)
        return {k: round(v, 3 if k == "spread" else 1) if isinstance(v, float) else v for k, v in d.items()}


def list_makespan(durations: Sequence[float], slots: int) -> float:
    """When the last of `durations` ends on `slots` slots, each taken in order by the first slot to
    free: the scheduler starts the runs in the grid's order whenever a training slot frees."""
    ends = [0.0] * max(1, slots)
    for d in durations:
        i = ends.index(min(ends))
        ends[i] += d
    return max(ends)


def wall_estimate(plan: WallPlan) -> WallEstimate:
    """The grid's wall time on `plan.cpus` CPUs with the work-conserving slots: training and
    evaluation in parallel, no CPU idle while work waits (`orchestrator.scheduler.slots`), so the
    largest of three floors — the CPU-seconds over the CPUs, the runs on the training slots, the
    longest run's chain — plus the workers' start-up; a range of ±`spread`."""
    limits = slot_limits(plan.cpus, plan.train_cpus)
    train_core_s = sum(r.train_s for r in plan.runs) * plan.train_cpus
    bounds = {
        "work": (train_core_s + plan.eval_core_s) / limits.slots,
        "training slots": list_makespan([r.train_s for r in plan.runs], limits.max_training),
        "longest run": max((r.train_s + r.last_eval_s for r in plan.runs), default=0.0),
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
    )


def base_env(target: str) -> str:
    """The env a target name is built on: 'hopper?torso_mass=6' -> 'hopper'."""
    return target.split("?", 1)[0]


@dataclass(frozen=True)
class GridRates:
    """The rates a grid is priced at: per training layout, per evaluated env, and the start-up."""

    train: dict[Layout, Rate]
    evaluate: dict[str, Rate]
    startup_s: float
    cache: str
    machine: str


def grid_rates(grid: GridSpec, settings: Settings, train_cpus: int) -> GridRates:
    """Measured rates for every layout and env of `grid`: recorded, cached or calibrated
    (`orchestrator.grid.calibration`); the cache file keeps what was found."""
    cache = Cache.here()
    configs: dict[Layout, dict[str, object]] = {}
    for run in grid.runs:
        configs.setdefault(Layout.of_config(run.config, train_cpus), run.config)
    e = grid.evaluate
    envs = sorted({base_env(t) for t in e.targets})
    rates = GridRates(
        train=training_rates(configs, settings, cache),
        evaluate=evaluation_rates(envs, e.episodes, e.batch, cache),
        startup_s=startup_seconds(cache),
        cache=str(cache.path),
        machine=cache.key,
    )
    cache.save()
    return rates


def wall_plan(grid: GridSpec, rates: GridRates, cpus: int, train_cpus: int) -> WallPlan:
    """`grid`'s runs and evaluations in seconds at `rates` (`wall_estimate` lays them out)."""
    e = grid.evaluate
    steps = e.episodes * e.steps_per_seed
    per_snapshot = {t: _evaluation_s(rates.evaluate[base_env(t)], steps) for t in e.targets}
    last_eval = max(per_snapshot.values(), default=0.0)
    runs = []
    eval_core_s = 0.0
    for run in grid.runs:
        rate = rates.train[Layout.of_config(run.config, train_cpus)]
        runs.append(RunCost(rate.start_s + run.total_timesteps / rate.steps_per_s, last_eval))
        eval_core_s += run.snapshots * sum(per_snapshot.values())
    used = [*rates.train.values(), *rates.evaluate.values()]
    return WallPlan(
        cpus=cpus,
        train_cpus=train_cpus,
        runs=tuple(runs),
        eval_core_s=eval_core_s,
        startup_s=rates.startup_s,
        spread=max((r.spread for r in used), default=0.0),
    )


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
    rates = grid_rates(grid, settings, train_cpus)
    cpus = usable_cpus()
    plan = wall_plan(grid, rates, cpus, train_cpus)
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
