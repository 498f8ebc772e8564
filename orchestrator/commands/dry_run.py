"""`orch submit --dry-run`'s output: `orchestrator.grid.estimate`'s figures as a table (or JSON)."""

from __future__ import annotations

from typing import cast

from orchestrator.commands.common import out_console, print_json
from orchestrator.commands.tables import print_table
from orchestrator.grid.calibration import CACHE_ENV
from orchestrator.grid.estimate import grid_estimate, update_layouts
from orchestrator.grid.spec import GridSpec
from orchestrator.settings import Settings


def duration(seconds: float) -> str:
    """A wall time in the unit that shows it: '40 s', '12 min', '3.4 h', '2.1 days'."""
    if seconds < 100:
        return f"{max(seconds, 1):.0f} s"
    if seconds < 100 * 60:
        return f"{seconds / 60:.0f} min"
    if seconds < 48 * 3600:
        return f"{seconds / 3600:.1f} h"
    return f"{seconds / 86400:.1f} days"


def core_time(hours: float) -> str:
    """A cost in CPU time, in the unit that shows it: '12.50 core-hours', '4.2 core-minutes',
    '35 core-seconds' (a tiny grid's cost is not '0.00 core-hours')."""
    if hours >= 0.1:
        return f"{hours:,.2f} core-hours"
    if hours * 60 >= 1:
        return f"{hours * 60:.1f} core-minutes"
    return f"{max(hours * 3600, 1):.0f} core-seconds" if hours > 0 else "0 core-seconds"


def describe_grid(
    grid: GridSpec,
    settings: Settings,
    *,
    json_output: bool,
    extra: dict[str, object] | None = None,
    train_cpus: int = 1,
) -> None:
    """Print what `grid` expands to and costs; `extra` is added to the JSON document."""
    data = grid_estimate(grid, settings, train_cpus=train_cpus)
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
        ["wall time", wall_text(cast(dict[str, object], data["wall_time"]))],
    ]
    print_table(console, ["", ""], rows, title=f"{grid.name} (dry run: nothing was written)", header=False)
    basis = cast(dict[str, object], data["estimate_basis"])
    for entry in cast(list[dict[str, object]], basis["train"]):
        shape = cast(dict[str, object], entry["layout"])
        console.print(
            f"training rate, {layout_text(shape)}: {entry['steps_per_s']:,} steps/s, {entry['detail']}",
            style="dim",
            markup=False,
        )
    for entry in cast(list[dict[str, object]], basis["evaluate"]):
        console.print(
            f"evaluation rate, {entry['env']}: {entry['steps_per_s']:,} steps/s, {entry['detail']}",
            style="dim",
            markup=False,
        )
    wall = cast(dict[str, float], data["wall_time"])
    startup, speedup = (float(cast(float, basis[k])) for k in ("startup_s", "parallel_speedup"))
    console.print(
        f"start-up {startup:.1f} s (Ray's start and stop, a worker's imports); "
        f"{wall['cpus']:.0f} busy CPUs do {speedup:.2f} CPUs' work, "
        f"so a job beside others takes {wall['slowdown']:.2f}x its time alone",
        style="dim",
        markup=False,
        soft_wrap=False,
    )
    console.print(
        f"rates of {basis['machine']}, cached in {basis['cache']} ({CACHE_ENV} moves it)",
        style="dim",
        markup=False,
    )


def layout_text(layout: dict[str, object]) -> str:
    """A layout as the dry run names it: 'hopper, 16 envs x 2048 steps, minibatch 1024, 10 epochs, ppo'."""
    return (
        f"{layout['source']}, {layout['num_envs']} envs x {layout['horizon']} steps, minibatch "
        f"{layout['minibatch']}, {layout['epochs']} epochs, {layout['family']}"
        + (f", {layout['train_cpus']} CPUs a job" if layout["train_cpus"] != 1 else "")
    )


def wall_text(wall: dict[str, object]) -> str:
    """'about 12 min (9 min to 15 min) on 2 CPUs, bound by the work'."""
    seconds, low, high = (float(cast(float, wall[k])) for k in ("seconds", "low_s", "high_s"))
    bound = {"work": "the CPU work", "training slots": "the training slots", "longest run": "the longest run"}
    return (
        f"about {duration(seconds)} ({duration(low)} to {duration(high)}) on {wall['cpus']} CPUs, "
        f"bound by {bound.get(str(wall['bound']), str(wall['bound']))}"
    )
