"""MuJoCo's batched stepper (`mujoco.rollout`) against the env processes' per-env loop: exact? faster?

    python bench/rollout_stepper.py                  # Hopper, 8 envs (one env group), 2,000 env steps
    python bench/rollout_stepper.py --env humanoid --json rollout.json

The env processes step each env of a group with `ctrl[:] = a; mj_step(m, d, nstep=frame_skip)` and
read its state with `mj_getState`. The alternative is one `mujoco.rollout.rollout` call per env step
for the whole group (the controls of one policy step held for `frame_skip` substeps, one thread, as
each env process owns one core). Both run here on the same random controls from the same start:

- exactness: the first env step at which any env's full physics state differs, and the largest
  difference over the run (`rollout` takes each call's start as a state without the solver's warm
  start, which a continuous `mj_step` carries from step to step);
- speed: microseconds per env step, the two alternating `--repeats` times in one process.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import machine, table, write_json


class Group:
    """K envs' physics from the model's initial state, and random controls for T env steps."""

    def __init__(self, env_name: str, envs: int, steps: int, seed: int) -> None:
        import mujoco
        import numpy as np

        from workers.envs import make

        env = make(env_name).unwrapped
        self.model, self.frame_skip = env.model, env.frame_skip
        self.post = env_name == "humanoid"  # its observation reads what mj_rnePostConstraint computes
        self.spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self.nstate = mujoco.mj_stateSize(self.model, self.spec)
        rng = np.random.default_rng(seed)
        low, high = env.action_space.low, env.action_space.high
        self.controls = rng.uniform(low, high, size=(steps, envs, self.model.nu))
        self.envs, self.steps = envs, steps

    def start(self) -> tuple[list[Any], Any]:
        import mujoco
        import numpy as np

        datas = [mujoco.MjData(self.model) for _ in range(self.envs)]
        states = np.empty((self.envs, self.nstate))
        for k, d in enumerate(datas):
            mujoco.mj_forward(self.model, d)
            mujoco.mj_getState(self.model, d, states[k], self.spec)
        return datas, states

    def per_env_loop(self) -> tuple[Any, float]:
        """The env processes' way; returns the states after every step [T, K, nstate] and the seconds."""
        import mujoco
        import numpy as np

        datas, _ = self.start()
        m, fs, spec = self.model, self.frame_skip, self.spec
        step, get, rne = mujoco.mj_step, mujoco.mj_getState, mujoco.mj_rnePostConstraint
        ctrls = [d.ctrl for d in datas]
        out = np.empty((self.steps, self.envs, self.nstate))
        started = time.perf_counter()
        for t in range(self.steps):
            row, states = self.controls[t], out[t]
            for k, d in enumerate(datas):
                ctrls[k][:] = row[k]
                step(m, d, fs)
                if self.post:
                    rne(m, d)
                get(m, d, states[k], spec)
        return out, time.perf_counter() - started

    def batched(self) -> tuple[Any, float]:
        """One `rollout` call per env step for all K envs, on one thread."""
        import mujoco
        import numpy as np
        from mujoco import rollout

        _, states = self.start()
        m, fs, k = self.model, self.frame_skip, self.envs
        models, thread_data = [m] * k, [mujoco.MjData(m)]
        held = np.empty((k, fs, m.nu))
        substeps = np.empty((k, fs, self.nstate))
        sensors = np.empty((k, fs, m.nsensordata))
        warmstart = np.zeros((k, m.nv))
        out = np.empty((self.steps, k, self.nstate))
        started = time.perf_counter()
        for t in range(self.steps):
            held[:] = self.controls[t][:, None, :]
            rollout.rollout(
                models,
                thread_data,
                states,
                held,
                initial_warmstart=warmstart,
                skip_checks=True,
                nstep=fs,
                state=substeps,
                sensordata=sensors,
            )
            states[:] = substeps[:, -1]
            out[t] = states
        return out, time.perf_counter() - started


def main(argv: list[str] | None = None) -> int:
    import numpy as np

    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--env", choices=["hopper", "humanoid"], default="hopper")
    parser.add_argument("--envs", type=int, default=8, help="envs in the group (the env processes' 8)")
    parser.add_argument("--steps", type=int, default=250, help="env steps per env and measurement")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    group = Group(args.env, args.envs, args.steps, seed=0)

    reference, _ = group.per_env_loop()
    candidate, _ = group.batched()
    differs = np.abs(candidate - reference).max(axis=(1, 2))
    first = int(np.argmax(differs > 0)) if (differs > 0).any() else None

    rows, loop_us, batched_us = [], [], []
    per_step = 1e6 / (args.steps * args.envs)
    for i in range(args.repeats):
        a = group.per_env_loop()[1] * per_step
        b = group.batched()[1] * per_step
        loop_us.append(a)
        batched_us.append(b)
        rows.append([i + 1, a, b, b / a])
    print(table(["repeat", "per-env loop µs/step", "rollout µs/step", "rollout / loop"], rows))
    loop_med, batched_med = float(np.median(loop_us)), float(np.median(batched_us))
    summary = {
        "env": args.env,
        "exact": first is None,
        "first_differing_step": first,
        "max_abs_difference": float(differs.max()),
        "loop_us_per_step": loop_med,
        "rollout_us_per_step": batched_med,
        "rollout_over_loop": batched_med / loop_med,
    }
    print(
        f"{args.env}: exact {summary['exact']} (first differing env step {first}, largest difference "
        f"{summary['max_abs_difference']:.3g}); median µs per env step: per-env loop {loop_med:.1f}, "
        f"rollout {batched_med:.1f} (ratio {summary['rollout_over_loop']:.3f})"
    )
    if args.json is not None:
        write_json(args.json, {"meta": {**machine(), "argv": sys.argv[1:]}, "summary": summary})
    return 0


if __name__ == "__main__":
    sys.exit(main())
