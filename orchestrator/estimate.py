"""`orch submit --dry-run`: what a grid expands to and what it will cost."""

from __future__ import annotations

import itertools
import time
from collections import Counter
from dataclasses import dataclass
from typing import cast

from orchestrator.commands.common import out_console, print_json
from orchestrator.commands.tables import print_table
from orchestrator.settings import Settings
from orchestrator.spec import GridSpec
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


def step_rates(grid: GridSpec, settings: Settings) -> StepRates:
    return source_rates(grid.source, settings)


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


def grid_estimate(grid: GridSpec, settings: Settings) -> dict[str, object]:
    """What `grid` expands to and costs, as `orch submit --dry-run --json` prints it."""
    rates = step_rates(grid, settings)
    train_h = grid.train_timesteps / rates.train_steps_per_s / 3600
    eval_h = grid.eval_timesteps / rates.eval_steps_per_s / 3600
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
        "train_rate_basis": rates.train_basis,
        "eval_rate_basis": rates.eval_basis,
        "train_steps_per_s": round(rates.train_steps_per_s),
        "eval_steps_per_s": round(rates.eval_steps_per_s),
    }


def core_time(hours: float) -> str:
    """A cost in CPU time, in the unit that shows it: '12.50 core-hours', '4.2 core-minutes',
    '35 core-seconds' (a tiny grid's cost is not '0.00 core-hours')."""
    if hours >= 0.1:
        return f"{hours:,.2f} core-hours"
    if hours * 60 >= 1:
        return f"{hours * 60:.1f} core-minutes"
    return f"{max(hours * 3600, 1):.0f} core-seconds" if hours > 0 else "0 core-seconds"


def describe_grid(
    grid: GridSpec, settings: Settings, *, json_output: bool, extra: dict[str, object] | None = None
) -> None:
    """Print what `grid` expands to and costs; `extra` is added to the JSON document."""
    data = grid_estimate(grid, settings)
    if json_output:
        print_json({**data, **(extra or {})})
        return
    print_estimate(grid, data)


def print_estimate(grid: GridSpec, data: dict[str, object]) -> None:
    """The dry run's table of `grid_estimate`'s figures (plain aligned text when piped)."""
    console = out_console()
    by_algo: dict[str, int] = data["runs_by_algorithm"]  # type: ignore[assignment]
    axes: list[str] = data["axes"]  # type: ignore[assignment]
    train_h, eval_h = float(data["train_core_hours"]), float(data["eval_core_hours"])  # type: ignore[arg-type]
    rows = [
        ["source", grid.source],
        ["runs", f"{len(grid.runs)} ({', '.join(f'{n} {a}' for a, n in sorted(by_algo.items()))})"],
        ["grid axes", ", ".join(axes) or "none"],
    ]
    steps = f"{grid.train_timesteps:,}"
    if grid.adversary_timesteps:
        steps += f" (protagonist {grid.protagonist_timesteps:,}, adversary {grid.adversary_timesteps:,})"
    rows.append(["training env steps", steps])
    layouts = update_layouts(grid)
    for i, layout in enumerate(layouts):
        runs = f" ({layout.runs} runs)" if len(layouts) > 1 else ""
        rows.append(["minibatch" if i == 0 else "", layout.text + runs])
    targets = grid.evaluate.targets
    rows += [
        ["snapshots", f"{grid.snapshots:,}"],
        ["targets", f"{len(targets)}: {', '.join(targets)}"],
        [
            "evaluation episodes",
            f"{grid.eval_episodes:,} ({grid.evaluate.episodes} seeds x snapshots x targets)",
        ],
        ["evaluation env steps", f"{grid.eval_timesteps:,}"],
        ["training", f"{core_time(train_h)} at {data['train_steps_per_s']:,} steps/s"],
        ["evaluation", f"{core_time(eval_h)} at {data['eval_steps_per_s']:,} steps/s"],
        ["total", core_time(train_h + eval_h)],
    ]
    print_table(console, ["", ""], rows, title=f"{grid.name} (dry run: nothing was written)", header=False)
    console.print(f"training rate: {data['train_rate_basis']}", style="dim", markup=False)
    console.print(f"evaluation rate: {data['eval_rate_basis']}", style="dim", markup=False)
