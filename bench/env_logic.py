"""The fast path's per-env work after the physics of a step (observation, reward, termination), against
the physics itself, on one core.

    python bench/env_logic.py                      # Humanoid, a group of 8 envs
    python bench/env_logic.py --env hopper --json logic.json

The envs are stepped a few times with random controls, then the group's `_observe_step` (what
`EnvBatch.step` does between `mj_step` and the resets) is timed on those states, and so is the
physics of one env step (`mj_step` for the frame skip, plus Humanoid's `mj_rnePostConstraint`) on
copies of them. Figures are microseconds per env step, medians of `--repeats`. After 30 random steps
Humanoid lies on the ground, whose contacts make its physics dearer than in a training rollout's
early states: the share is a lower bound for training.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import machine, table, write_json


def measure(env: str, envs: int, steps: int, repeats: int) -> dict[str, Any]:
    import mujoco
    import numpy as np

    from workers.sampling import VecEnv

    with VecEnv(env, envs, seed=0, processes=1) as vec:
        vec.reset()
        rng = np.random.default_rng(0)
        for _ in range(30):
            vec.step(rng.uniform(-0.4, 0.4, size=(envs, vec.act_dim)))
        (batch,) = vec.local_steppers
        model = batch.model
        rne = env == "humanoid"
        copies = []
        for d in batch.datas:
            c = mujoco.MjData(model)
            mujoco.mj_copyData(c, model, d)
            copies.append(c)
        logic, physics = [], []
        for _ in range(repeats):
            started = time.perf_counter()
            for _ in range(steps):
                batch._observe_step()
            logic.append((time.perf_counter() - started) / steps / envs * 1e6)
            started = time.perf_counter()
            for _ in range(max(1, steps // 20)):
                for c in copies:
                    mujoco.mj_step(model, c, batch.frame_skip)
                    if rne:
                        mujoco.mj_rnePostConstraint(model, c)
            physics.append((time.perf_counter() - started) / max(1, steps // 20) / envs * 1e6)
    logic_us, physics_us = float(np.median(logic)), float(np.median(physics))
    return {
        "env": env,
        "envs": envs,
        "observe_step_us": logic_us,
        "physics_us": physics_us,
        "share_of_step": logic_us / (logic_us + physics_us),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--env", default="humanoid", choices=("hopper", "humanoid"))
    parser.add_argument("--envs", type=int, default=8, help="envs in the group (the VecEnv's group size)")
    parser.add_argument("--steps", type=int, default=2000, help="`_observe_step` calls per measurement")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    if min(args.envs, args.steps, args.repeats) < 1:
        parser.error("--envs, --steps and --repeats must be at least 1")
    result = measure(args.env, args.envs, args.steps, args.repeats)
    print(
        table(
            ["env", "observe_step us/env-step", "physics us/env-step", "share of the step"],
            [
                [
                    args.env,
                    f"{result['observe_step_us']:.2f}",
                    f"{result['physics_us']:.1f}",
                    f"{result['share_of_step']:.3f}",
                ]
            ],
        )
    )
    if args.json is not None:
        write_json(args.json, {"machine": machine(), "summary": result})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
