"""How many cores each phase of a PPO training iteration keeps busy, and so how much any overlap of
phases (the critic's update beside the next rollout, say) could gain on this machine.

    python bench/cpu_by_phase.py                          # Hopper, the training bench's config
    python bench/cpu_by_phase.py --env humanoid --iterations 4 --json cpu.json

Each phase's CPU seconds (this process's threads and the VecEnv's env processes, from /proc at the
kernel's clock-tick resolution) are divided by its wall seconds. The iteration's CPU seconds divided
by the cores is the shortest an iteration can be on this machine whatever runs beside what:
`overlap_bound` is that time against the measured one. The phases are the functions of
`workers.algos.ppo` the iteration calls; `other` is what the iteration does outside them.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import machine, table, write_json
from bench.train_throughput import bench_config, children_cpu

OUTSIDE_ROLLOUT = ("compute_gae", "update_before_batch", "make_ppo_batch", "ppo_update")
PHASES = ("collect_rollout", "rollout_values", *OUTSIDE_ROLLOUT)
"""`workers.algos.ppo`'s functions timed; rollout_values runs inside collect_rollout"""


@contextlib.contextmanager
def timed_phases(clock: Callable[[], float], totals: dict[str, list[float]]) -> Iterator[None]:
    """Add each phase's (CPU, wall) seconds to `totals` while inside; the functions restored after."""
    import workers.algos.ppo as ppo

    originals = {name: getattr(ppo, name) for name in PHASES}

    def wrap(name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        def timed(*args: Any, **kwargs: Any) -> Any:
            cpu, wall = clock(), time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                sums = totals.setdefault(name, [0.0, 0.0])
                sums[0] += clock() - cpu
                sums[1] += time.perf_counter() - wall

        return timed

    try:
        for name, fn in originals.items():
            setattr(ppo, name, wrap(name, fn))
        yield
    finally:
        for name, fn in originals.items():
            setattr(ppo, name, fn)


def _per_iteration(cpu: float, wall: float, iterations: int) -> dict[str, float]:
    return {
        "wall_s": wall / iterations,
        "cpu_s": cpu / iterations,
        "busy_cores": cpu / wall if wall > 0 else float("nan"),
    }


def measure(env: str, iterations: int, horizon: int) -> dict[str, Any]:
    from workers.train import Trainer

    config = bench_config(env, 1 + iterations, horizon=horizon)
    totals: dict[str, list[float]] = {}
    with (
        tempfile.TemporaryDirectory(prefix="orch-bench-") as tmp,
        Trainer(config, f"file://{tmp}") as trainer,
    ):
        vec_env = trainer.algorithm.vec_env
        trainer.run_iterations(1)  # warm-up: env processes started, buffers touched

        def clock() -> float:
            return time.process_time() + children_cpu(vec_env)

        with timed_phases(clock, totals):
            cpu, wall = clock(), time.perf_counter()
            trainer.run_iterations(iterations)
            totals["iteration"] = [clock() - cpu, time.perf_counter() - wall]
        processes = vec_env.processes
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    inside = [totals[name] for name in ("collect_rollout", *OUTSIDE_ROLLOUT) if name in totals]
    totals["other"] = [
        totals["iteration"][0] - sum(c for c, _ in inside),
        totals["iteration"][1] - sum(w for _, w in inside),
    ]
    order = [name for name in totals if name != "iteration"] + ["iteration"]
    phases = {name: _per_iteration(*totals[name], iterations) for name in order}
    it = phases["iteration"]
    shortest = it["cpu_s"] / cores
    return {
        "env": env,
        "iterations": iterations,
        "horizon": horizon,
        "cores": cores,
        "env_processes": processes,
        "phases": phases,
        "idle_core_s": cores * it["wall_s"] - it["cpu_s"],
        "shortest_iteration_s": shortest,
        "overlap_bound": it["wall_s"] / shortest if shortest > 0 else float("nan"),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--env", default="hopper", choices=("hopper", "humanoid"))
    parser.add_argument("--iterations", type=int, default=6, help="timed iterations, after one untimed")
    parser.add_argument("--horizon", type=int, default=2048)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    if args.iterations < 1 or args.horizon < 1:
        parser.error("--iterations and --horizon must be at least 1")
    result = measure(args.env, args.iterations, args.horizon)
    rows = [
        [name, f"{p['wall_s'] * 1e3:.1f}", f"{p['cpu_s'] * 1e3:.1f}", f"{p['busy_cores']:.2f}"]
        for name, p in result["phases"].items()
    ]
    print(f"{args.env}: {result['cores']} cores, {result['env_processes']} processes stepping the envs")
    print(table(["phase (per iteration)", "wall ms", "CPU ms", "busy cores"], rows))
    print(
        f"idle core-seconds per iteration {result['idle_core_s']:.3f}; with every core busy an iteration "
        f"would take {result['shortest_iteration_s']:.3f} s: any overlap gains at most "
        f"{result['overlap_bound']:.3f}x"
    )
    if args.json is not None:
        write_json(args.json, {"machine": machine(), "summary": result})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
