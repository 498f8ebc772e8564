"""What orch's collect loop costs on top of the physics, per env step, in one process.

    python bench/collect_overhead.py              # ~40 s
    python bench/collect_overhead.py --repeats 5  # quicker
    python bench/collect_overhead.py --env humanoid --repeats 5 --horizon 512

One group of 8 Hopper (or Humanoid) envs in this process (`VecEnv(..., processes=1)`), a freshly
initialised policy (the early-training states where episodes are short and resets frequent). Each
repeat collects one rollout of `--horizon` steps with `VecEnv.collect`, then replays the very same
clipped actions from the same MjData states with the bare loop `ctrl[:] = a; mj_step(m, d, frame_skip)`
(plus `mj_resetData` and `mj_forward` where the rollout's episodes ended; for Humanoid each step's
`mj_rnePostConstraint` too, which its observation needs), so both do nearly the same physics (a
reset there starts from the model's initial state, not the env's noisy one). The difference is what
the rollout adds: policy inference, observation, reward and termination arithmetic, resets,
bookkeeping and storage. The two alternate within each repeat, so both see the machine at the same
speed (the process is pinned to one CPU); figures are medians over the repeats, in microseconds per
env step. The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import mujoco
import numpy as np
import torch

from bench.common import machine, table
from workers.algos.networks import GaussianPolicy
from workers.algos.normalizer import RunningMeanStd
from workers.algos.rollout import actor_params
from workers.sampling import VecEnv

ENVS = 8


def replay(
    model: mujoco.MjModel,
    datas: list[mujoco.MjData],
    actions: np.ndarray,
    dones: np.ndarray,
    frame_skip: int = 4,
    post_step: bool = False,
) -> float:
    """Seconds for the bare physics of a rollout: `actions` [T, K, act_dim] clipped, `dones` [T, K];
    `post_step`: `mj_rnePostConstraint` after every step (Humanoid's)."""
    ctrls = [d.ctrl for d in datas]
    step, reset, forward = mujoco.mj_step, mujoco.mj_resetData, mujoco.mj_forward
    rne = mujoco.mj_rnePostConstraint
    started = time.perf_counter()
    for row, done in zip(actions, dones, strict=True):
        for k, d in enumerate(datas):
            ctrls[k][:] = row[k]
            step(model, d, frame_skip)
            if post_step:
                rne(model, d)
            if done[k]:
                reset(model, d)
                forward(model, d)
    return time.perf_counter() - started


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=16)
    parser.add_argument("--horizon", type=int, default=2048)
    parser.add_argument("--env", choices=["hopper", "humanoid"], default="hopper")
    args = parser.parse_args(argv)
    if hasattr(os, "sched_setaffinity"):  # one CPU: no migrations between the paired measurements
        os.sched_setaffinity(0, {max(os.sched_getaffinity(0))})
    torch.set_num_threads(1)
    generator = torch.Generator().manual_seed(0)
    rows: list[tuple[float, float, float]] = []
    with VecEnv(args.env, ENVS, seed=0, processes=1, horizon=args.horizon) as vec:
        (batch,) = vec.local_steppers  # the one group, stepped in this process
        frame_skip, post_step = batch.frame_skip, args.env == "humanoid"
        policy = GaussianPolicy(vec.obs_dim, vec.act_dim, generator=generator)
        actors = [actor_params(policy, RunningMeanStd(vec.obs_dim))]
        vec.reset(seed=0)
        for _ in range(args.repeats):
            noise = torch.randn(args.horizon, ENVS, vec.act_dim, generator=generator)
            copies = [mujoco.MjData(batch.model) for _ in batch.datas]
            for copy, d in zip(copies, batch.datas, strict=True):
                mujoco.mj_copyData(copy, batch.model, d)
            started = time.perf_counter()
            rollout = vec.collect(actors, noise)
            collect_s = time.perf_counter() - started
            actions = np.clip(rollout.actions.numpy().astype(np.float64), vec.action_low, vec.action_high)
            physics_s = replay(batch.model, copies, actions, rollout.dones.numpy(), frame_skip, post_step)
            episodes = int(rollout.dones.sum())
            steps = args.horizon * ENVS
            rows.append((1e6 * collect_s / steps, 1e6 * physics_s / steps, episodes / steps))
    collect_us = statistics.median(r[0] for r in rows)
    physics_us = statistics.median(r[1] for r in rows)
    overhead_us = statistics.median(r[0] - r[1] for r in rows)
    print(
        table(
            [f"per env step (median of {len(rows)})", "µs"],
            [
                ["VecEnv.collect", f"{collect_us:.2f}"],
                ["bare mj_step replay of the same actions", f"{physics_us:.2f}"],
                ["collect minus replay (paired)", f"{overhead_us:.2f}"],
            ],
        )
    )
    result = {
        **machine(),
        "env": args.env,
        "horizon": args.horizon,
        "repeats": len(rows),
        "collect_us_per_step": collect_us,
        "physics_us_per_step": physics_us,
        "overhead_us_per_step": overhead_us,
        "episodes_per_step": statistics.median(r[2] for r in rows),
    }
    print(json.dumps(result, sort_keys=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
