"""The stepping limit of a training job's own rollouts: their physics replayed open-loop.

Physics costs depend on the states visited (contacts, how often episodes end), and random controls
from the initial state visit other states than a policy in training does. So, beside raw stepping on
random controls, the training bench replays each rollout the job collected: every env's clipped
actions into `ctrl`, `mj_step(nstep=frame_skip)` (and for Humanoid the `mj_rnePostConstraint` its
observation needs), and where the rollout says an episode ended, the reset the env made: the same
seeded reset noise (env i's generator is seeded with `seed + i`, as `VecEnv` seeds it, and draws qpos
then qvel noise at every reset), applied as the fast path applies it (`EnvBatch._reset_env`). Nothing
else: no observation, reward or policy. The envs are split over the processes as the job splits them.

A replay is exact when the physics it stepped is the rollout's: at each rollout's last step, every
env's positions equal those its recorded true next observation holds (`==`).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from typing import Any

import numpy as np

from bench.burst_workers import BurstWorkers, env_shares

OBS_SKIP = {"hopper": 1, "humanoid": 2}
"""qpos entries a default observation leaves out (the x, y position): obs[:nq - skip] = qpos[skip:]"""


def _replay_worker(env_name: str, envs: range, seed: int, commands: Any, results: Any) -> None:
    """Replay the rollouts `commands` sends ((actions, dones, next_qpos) of `envs`) until None;
    "restart" starts the envs again from their seeded first reset, as a new job's."""
    import mujoco
    from gymnasium.utils import seeding

    from workers.envs import make
    from workers.fastenv import batch_class, fast_spec

    env = make(env_name)
    spec = fast_spec(env)
    if spec is None:
        raise SystemExit(f"{env_name}: no fast path to replay")
    model, frame_skip = spec.model, spec.frame_skip
    k = len(envs)
    state_only = batch_class(spec).observation_is_state
    low, high = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
    post_step = env_name == "humanoid"
    skip = OBS_SKIP[env_name]
    datas = [mujoco.MjData(model) for _ in range(k)]
    rngs: list[np.random.Generator] = []
    integration = int(mujoco.mjtState.mjSTATE_INTEGRATION)
    scratch = mujoco.MjData(model)
    reset_state = np.empty(mujoco.mj_stateSize(model, integration))
    mujoco.mj_getState(model, scratch, reset_state, integration)
    noise = spec.reset_noise_scale
    step, rne, forward = mujoco.mj_step, mujoco.mj_rnePostConstraint, mujoco.mj_forward

    def reset(j: int) -> None:
        d, rng = datas[j], rngs[j]
        if state_only:
            mujoco.mj_setState(model, d, reset_state, integration)
        else:
            mujoco.mj_resetData(model, d)
        d.qpos[:] = spec.init_qpos + rng.uniform(low=-noise, high=noise, size=model.nq)
        d.qvel[:] = spec.init_qvel + rng.uniform(low=-noise, high=noise, size=model.nv)
        if not state_only:
            forward(model, d)

    def restart() -> None:
        rngs[:] = [seeding.np_random(seed + i)[0] for i in envs]
        for j in range(k):
            reset(j)

    restart()
    ctrls = [d.ctrl for d in datas]
    while (command := commands.get()) is not None:
        if command == "restart":
            restart()
            continue
        actions, dones, next_qpos = command
        controls = np.minimum(np.maximum(actions.astype(np.float64), low), high)
        ends = [np.flatnonzero(row).tolist() for row in dones]
        horizon = len(controls)
        exact = True
        started, cpu_started = time.perf_counter(), time.process_time()
        for t in range(horizon):
            row = controls[t]
            for j in range(k):
                d = datas[j]
                ctrls[j][:] = row[j]
                step(model, d, frame_skip)
                if post_step:
                    rne(model, d)
            if t == horizon - 1:
                exact = all(np.array_equal(datas[j].qpos[skip:], next_qpos[j]) for j in range(k))
            for j in ends[t]:
                reset(j)
        elapsed = time.perf_counter() - started
        results.put((horizon * k, started, started + elapsed, time.process_time() - cpu_started, exact))


class ReplayWorkers(BurstWorkers):
    """One process per share of the envs, each replaying its envs' rows of every rollout it is given,
    all started together (`bench.burst_workers`); `replay` returns the burst, `total()` sums the
    recorded ones."""

    kind = "replay"

    def __init__(self, env_name: str, num_envs: int, processes: int, seed: int) -> None:
        super().__init__()
        from workers.envs import make

        self.shares = env_shares(num_envs, processes)
        self._qpos_width = int(make(env_name).unwrapped.model.nq) - OBS_SKIP[env_name]
        self._start(_replay_worker, [(env_name, share, seed) for share in self.shares])

    def restart(self) -> None:
        """The next rollout replayed is a new job's first (its envs from their seeded reset)."""
        for commands in self._commands:
            commands.put("restart")

    def replay(self, rollout: Any, record: bool = True) -> dict[str, Any]:
        """Replay one `workers.sampling.Rollout` (the next one the job collected)."""
        actions, dones = rollout.actions.numpy(), rollout.dones.numpy()
        last = rollout.next_obs[-1].numpy()
        rows = [slice(share.start, share.stop) for share in self.shares]
        commands = [(actions[:, r], dones[:, r], last[r, : self._qpos_width]) for r in rows]
        burst, outcomes = self._burst(commands, record=False)
        burst["exact"] = all(o[4] for o in outcomes)
        if record:
            self.bursts.append(burst)
        return burst

    def total(self, bursts: list[dict[str, Any]] | None = None) -> dict[str, Any]:
        bursts = self.bursts if bursts is None else bursts
        return {**super().total(bursts), "exact": all(b["exact"] for b in bursts)}


@contextlib.contextmanager
def recording(vec_env: Any, rollouts: list[Any]) -> Iterator[None]:
    """Append every `Rollout` that `vec_env.collect` returns to `rollouts` while inside."""
    original = vec_env.collect

    def collect(*args: Any, **kwargs: Any) -> Any:
        rollout = original(*args, **kwargs)
        rollouts.append(rollout)
        return rollout

    vec_env.collect = collect
    try:
        yield
    finally:
        del vec_env.collect
