"""How a VecEnv's envs are stepped: fixed groups of envs, spread over the calling process and forked
env processes that share the VecEnv's arrays.

A group is `GROUP_SIZE` consecutive envs (the last may be smaller) with one `EnvBatch` (the fast path)
or one `GymBatch` (Gymnasium envs one after the other) writing into rows of the VecEnv's buffers. The
groups never depend on the number of processes, and every computation is per group, so results are
bit-identical whether one process steps all groups or several share them.

A rollout (`EnvGroup.collect`) runs whole in each process, policy inference included: the processes
meet twice per rollout, not once per step. Per step they would meet 2048 times an iteration, and each
meeting costs as much as stepping a few envs.

Processes, not threads: the per-env Python around `mj_step` holds the GIL, so threads stepping envs
wait for each other (two threads reached 44% of what two processes do on 2 cores). Env processes are
forked (Linux), so they inherit the groups' MuJoCo data and the shared memory (an anonymous
`MAP_SHARED` mapping made before the fork): nothing is pickled but commands. Where fork is not
available all groups run in the calling process.
"""

from __future__ import annotations

import itertools
import mmap
import multiprocessing
import os
import signal
import sys
import time
import traceback
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any, Protocol, cast

import gymnasium as gym
import numpy as np

from workers.actors import ActorParams, NumpyActor
from workers.fastenv import SliceBuffers

GROUP_SIZE = 8
"""Envs per group: policy inference runs on batches of this many envs (see `workers.actors`)."""
ORPHAN_CHECK_S = 1.0
"""How often an idle env process checks that the process that forked it is still alive."""
_ONE = np.ones((), dtype=np.int64)
"""1 as a 0-d array: as an operand it saves numpy converting a Python int on every step"""


# --- shared memory ---------------------------------------------------------------------------------


class SharedArena:
    """Numpy arrays carved out of one anonymous shared mapping, laid out before any fork.

    `reserve(name, shape, dtype)` for every array, then `allocate()`; processes forked afterwards see
    the same memory.
    """

    ALIGN = 64

    def __init__(self) -> None:
        self._layout: dict[str, tuple[tuple[int, ...], np.dtype, int]] = {}
        self._size = 0
        self._buffer: mmap.mmap | None = None
        self.arrays: dict[str, np.ndarray] = {}

    def reserve(self, name: str, shape: tuple[int, ...], dtype: Any) -> None:
        dt = np.dtype(dtype)
        nbytes = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
        self._layout[name] = (shape, dt, self._size)
        self._size += -(-max(nbytes, 1) // self.ALIGN) * self.ALIGN

    def allocate(self) -> dict[str, np.ndarray]:
        self._buffer = mmap.mmap(-1, max(self._size, 1), flags=mmap.MAP_SHARED)
        for name, (shape, dt, offset) in self._layout.items():
            count = int(np.prod(shape, dtype=np.int64))
            self.arrays[name] = np.frombuffer(self._buffer, dtype=dt, count=count, offset=offset).reshape(
                shape
            )
        return self.arrays


# --- a group of envs ------------------------------------------------------------------------------


class Stepper(Protocol):
    """What a group steps: `EnvBatch` (workers.fastenv) or `GymBatch`, over the group's buffers."""

    def reset(self, seeds: Sequence[int | None]) -> None: ...

    defers_rewards: bool
    """Whether it is a `DeferredRewards` stepper too."""

    def step(self) -> bool:
        """Step the envs; whether any episode ended."""
        ...


class DeferredRewards(Stepper, Protocol):
    """A stepper that can compute a rollout's rewards at its end (`defers_rewards` True)."""

    def begin_rollout(self, horizon: int) -> None:
        """The next `horizon` steps leave `rewards` unwritten."""
        ...

    def end_rollout(self, actions: np.ndarray, out: np.ndarray) -> None:
        """Their rewards into `out` [T, K], from the clipped `actions` [T, K, act_dim] the envs got."""
        ...

    def discard_rollout(self) -> None:
        """Forget a rollout that did not finish."""
        ...


class GymBatch:
    """Gymnasium envs stepped one after the other, with `EnvBatch`'s interface and auto-reset."""

    defers_rewards = False

    def __init__(self, envs: Sequence[gym.Env], buffers: SliceBuffers) -> None:
        self.envs = list(envs)
        self.buffers = buffers

    def reset(self, seeds: Sequence[int | None]) -> None:
        for i, (env, seed) in enumerate(zip(self.envs, seeds, strict=True)):
            self.buffers.obs[i], _ = env.reset(seed=seed)

    def step(self) -> bool:
        b = self.buffers
        ended = False
        for i, env in enumerate(self.envs):
            obs, reward, terminated, truncated, _ = env.step(b.actions[i])
            b.final_obs[i] = obs
            b.rewards[i] = reward
            b.terminated[i] = terminated
            b.truncated[i] = truncated
            b.dones[i] = terminated or truncated
            if terminated or truncated:
                obs, _ = env.reset()
                ended = True
            b.obs[i] = obs
        return ended


@dataclass
class EnvGroup:
    """Envs `rows` of a VecEnv: their stepper, their rows of the VecEnv's arrays, their bookkeeping."""

    index: int
    rows: slice
    stepper: Stepper
    arrays: dict[str, np.ndarray]
    """the VecEnv's shared arrays (all rows; this group reads and writes only its own)"""
    action_low: np.ndarray
    action_high: np.ndarray

    def __post_init__(self) -> None:
        r, a = self.rows, self.arrays
        self.actions, self.obs, self.final_obs = a["actions"][r], a["obs"][r], a["final_obs"][r]
        self.rewards, self.terminated, self.dones = a["rewards"][r], a["terminated"][r], a["dones"][r]
        self.running_returns, self.running_lengths = a["running_returns"][r], a["running_lengths"][r]
        self.episode_returns, self.episode_lengths = a["episode_returns"][r], a["episode_lengths"][r]

    @property
    def size(self) -> int:
        return self.rows.stop - self.rows.start

    def reset(self, seeds: Sequence[int | None]) -> None:
        self.stepper.reset(seeds)
        self.running_returns[:] = 0.0
        self.running_lengths[:] = 0

    def step(self, actions: np.ndarray) -> bool:
        """Clip `actions` [K, act_dim] to the action space, step, keep the episodes' returns.
        Returns whether an episode ended (`episode_returns` / `episode_lengths` changed)."""
        self._clip(actions, self.actions)
        ended = self.stepper.step()
        self._keep_returns(self.rewards, self.dones if ended else None)
        return ended

    def _clip(self, actions: np.ndarray, out: np.ndarray) -> None:
        # np.clip's Python wrapper costs more than the clipping; maximum then minimum is the same op.
        np.minimum(np.maximum(actions, self.action_low, out=out), self.action_high, out=out)

    def _keep_returns(self, rewards: np.ndarray, done: np.ndarray | None) -> None:
        """A step's rewards [K] into the running episodes; `done` [K]: which ended there (None: none)."""
        self.running_returns += rewards
        np.add(self.running_lengths, _ONE, out=self.running_lengths)
        if done is not None:
            self.episode_returns[done] = self.running_returns[done]
            self.episode_lengths[done] = self.running_lengths[done]
            self.running_returns[done] = 0.0
            self.running_lengths[done] = 0

    def collect(self, actors: Sequence[ActorParams], horizon: int) -> None:
        """`horizon` steps with actions sampled from `actors` and the rollout's noise, into the
        rollout arrays (`rollout.*`, [T, N, ...]).

        Where the stepper `defers_rewards`, the loop only steps and stores what the next step needs;
        the rewards and the episodes' returns and lengths are computed after it, from the stored
        rollout, with the same ops in the same order as `step` would have made them."""
        a, r = self.arrays, self.rows
        noise_t, actions_t = a["rollout.noise"][:, r], a["rollout.actions"][:, r]
        # per actor: its columns of the rollout's actions, and std * noise for the whole rollout
        # (each step's action is then mean + that row: `NumpyActor.sample`'s ops, to the bit)
        numpy_actors = []
        for p in actors:
            actor = NumpyActor(p, self.size)
            noise = noise_t[:, :, actor.columns]
            scaled = actor.scale_noise(noise, np.empty(noise.shape, dtype=noise.dtype))
            numpy_actors.append((actor, actions_t[:, :, actor.columns], scaled))
        started = time.perf_counter()
        deferring = cast(DeferredRewards, self.stepper) if self.stepper.defers_rewards else None
        if deferring is None:
            stepping, sampling = self._collect_steps(horizon, numpy_actors, None)
        else:
            deferring.begin_rollout(horizon)
            try:
                stepping, sampling = self._collect_steps(horizon, numpy_actors, deferring)
            except BaseException:
                deferring.discard_rollout()
                raise
            self._rewards_after_rollout(horizon, deferring)
        storing = time.perf_counter() - started - stepping - sampling
        a["collect_seconds"][self.index] = (stepping, sampling, storing)

    def _collect_steps(
        self, horizon: int, numpy_actors: list[tuple[Any, ...]], deferring: DeferredRewards | None
    ) -> tuple[float, float]:
        """The step loop; returns the seconds spent stepping and sampling."""
        a, r = self.arrays, self.rows
        obs_t, next_obs_t, actions_t = (
            a["rollout.obs"][:, r],
            a["rollout.next_obs"][:, r],
            a["rollout.actions"][:, r],
        )
        rewards_t, terminated_t, dones_t = (
            a["rollout.rewards"][:, r],
            a["rollout.terminated"][:, r],
            a["rollout.dones"][:, r],
        )
        clock = time.perf_counter
        sampling = stepping = 0.0
        for t in range(horizon):
            obs_t[t] = self.obs
            before_sampling = clock()
            for actor, actions, scaled in numpy_actors:
                out = actions[t]
                actor.mean(self.obs, out)
                np.add(out, scaled[t], out=out)
            before_stepping = clock()
            if deferring is not None:
                self._clip(actions_t[t], self.actions)
                ended = deferring.step()
            else:
                ended = self.step(actions_t[t])
            after_stepping = clock()
            sampling += before_stepping - before_sampling
            stepping += after_stepping - before_stepping
            terminated_t[t] = self.terminated
            dones_t[t] = self.dones
            next_obs_t[t] = self.final_obs
            if deferring is None:
                rewards_t[t] = self.rewards
                if ended:  # only the rows of ended episodes are read
                    self._store_episodes(t)
        return stepping, sampling

    def _rewards_after_rollout(self, horizon: int, deferring: DeferredRewards) -> None:
        """The rollout's rewards from the stepper, then the episodes' returns and lengths step by step,
        as `step` keeps them."""
        a, r = self.arrays, self.rows
        actions_t, dones_t = a["rollout.actions"][:, r], a["rollout.dones"][:, r]
        clipped = np.empty((horizon, self.size, self.actions.shape[1]))
        self._clip(actions_t, clipped)
        rewards = np.empty((horizon, self.size))
        deferring.end_rollout(clipped, rewards)
        a["rollout.rewards"][:, r] = rewards
        self.rewards[:] = rewards[-1]  # as the last step would have left it
        for t, ended in enumerate(np.logical_or.reduce(dones_t, axis=1).tolist()):
            self._keep_returns(rewards[t], dones_t[t] if ended else None)
            if ended:
                self._store_episodes(t)

    def _store_episodes(self, t: int) -> None:
        """The episodes that ended at step t, into the rollout's row t."""
        a, r = self.arrays, self.rows
        a["rollout.episode_returns"][t, r] = self.episode_returns
        a["rollout.episode_lengths"][t, r] = self.episode_lengths


def run_command(groups: Sequence[EnvGroup], command: str, payload: Any) -> Any:
    """What one process does for a command, over the groups it owns; `beside` runs
    `fn(arrays, *args)` for `payload = (fn, args)` and returns its result."""
    if command == "beside":
        fn, args = payload
        return fn(groups[0].arrays, *args)
    if command == "reset":
        for group in groups:
            group.reset(payload[group.rows])
    elif command == "step":
        for group in groups:
            group.step(group.arrays["step_actions"][group.rows])
    elif command == "collect":
        for group in groups:  # each group whole, so its envs' MuJoCo data stays in cache
            group.collect(payload, group.arrays["rollout.obs"].shape[0])
    else:
        raise ValueError(f"unknown env command {command!r}")


# --- running commands over processes ----------------------------------------------------------------


class EnvProcessError(RuntimeError):
    """An env process failed; the message carries its traceback."""


class Pending:
    """Work started by `GroupRunner.start_beside`; `result()` waits for it (once)."""

    def __init__(self, runner: GroupRunner, child: Any, value: Any) -> None:
        self._runner, self._child, self._value = runner, child, value
        self._done = child is None

    def result(self) -> Any:
        if not self._done:
            self._done = True
            self._value = self._runner._finish_beside(self._child)
        return self._value


def fork_available() -> bool:
    return sys.platform.startswith("linux") and "fork" in multiprocessing.get_all_start_methods()


class GroupRunner:
    """Runs env commands over `groups`: the first share in this process, the others in forked env
    processes, each share a run of consecutive groups. `processes` is how many share the work."""

    def __init__(self, groups: Sequence[EnvGroup], processes: int, name: str = "orch-envs") -> None:
        processes = max(1, min(processes, len(groups)))
        if processes > 1 and not fork_available():
            processes = 1
        bounds = np.linspace(0, len(groups), processes + 1).round().astype(int)
        shares = [list(groups[a:b]) for a, b in itertools.pairwise(bounds)]
        self.processes = processes
        self.shares = [[g.index for g in share] for share in shares]
        """the groups each process steps, this process's first"""
        self.own_groups: tuple[EnvGroup, ...] = tuple(shares[0])
        """the groups this process steps itself"""
        self._children: list[tuple[multiprocessing.process.BaseProcess, Connection]] = []
        self._closed = False
        self._beside_pending = False
        if processes == 1:
            return
        ctx = multiprocessing.get_context("fork")
        parent_pid = os.getpid()
        for i, share in enumerate(shares[1:], start=1):
            ours, theirs = ctx.Pipe(duplex=True)
            process = ctx.Process(
                target=_env_process, args=(theirs, ours, share, parent_pid), name=f"{name}-{i}", daemon=True
            )
            with warnings.catch_warnings():
                # Python >= 3.12 warns on fork in a multi-threaded process (a Ray worker always is).
                # An env process runs only numpy, MuJoCo, this module's loop and single-threaded
                # torch (the critic's steps): nothing that waits on the parent's other threads.
                warnings.filterwarnings(
                    "ignore", message=r".*multi-threaded.*fork", category=DeprecationWarning
                )
                process.start()
            theirs.close()
            self._children.append((process, ours))

    def run(self, command: str, payload: Any = None) -> None:
        if self._closed:
            raise RuntimeError("the VecEnv is closed")
        if self._beside_pending:
            raise RuntimeError("work beside the envs is still running; wait for it first")
        sent = []
        for process, conn in self._children:
            try:
                conn.send((command, payload))
                sent.append((process, conn))
            except OSError:  # a broken pipe: the process is gone
                pass
        error: BaseException | None = None
        try:
            run_command(self.own_groups, command, payload)
        except BaseException as exc:
            error = exc
        failures = [self._death(p) for p, _ in self._children if all(p is not q for q, _ in sent)]
        for process, conn in sent:
            try:
                status, detail = conn.recv()
            except (EOFError, OSError):
                status, detail = "error", self._death(process)
            if status != "ok":
                failures.append(detail)
        if error is not None:
            raise error
        if failures:
            raise EnvProcessError(failures[0])

    def start_beside(self, fn: Callable[..., Any], args: tuple[Any, ...]) -> Pending:
        """Run `fn(arrays, *args)` in the first env process (inline where there is none) while the
        caller goes on; `fn` must be importable by name, `args` picklable. Until `Pending.result()`
        the envs take no command."""
        if self._closed:
            raise RuntimeError("the VecEnv is closed")
        if self._beside_pending:
            raise RuntimeError("work beside the envs is already running")
        if not self._children:
            return Pending(self, None, fn(self.own_groups[0].arrays, *args))
        process, conn = self._children[0]
        try:
            conn.send(("beside", (fn, args)))
        except OSError:
            raise EnvProcessError(self._death(process)) from None
        self._beside_pending = True
        return Pending(self, (process, conn), None)

    def _finish_beside(self, child: tuple[multiprocessing.process.BaseProcess, Connection]) -> Any:
        process, conn = child
        try:
            status, detail = conn.recv()
        except (EOFError, OSError):
            status, detail = "error", self._death(process)
        finally:
            self._beside_pending = False
        if status != "ok":
            raise EnvProcessError(detail)
        return detail

    @staticmethod
    def _death(process: multiprocessing.process.BaseProcess) -> str:
        process.join(timeout=1)
        return f"env process {process.name} died (exit code {process.exitcode}); its envs' state is lost"

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for _, conn in self._children:
            try:
                conn.send(("stop", None))
            except (BrokenPipeError, OSError):
                pass
        for process, conn in self._children:
            process.join(timeout=5)
            if process.is_alive():
                process.kill()
                process.join()
            conn.close()
        self._children.clear()

    @property
    def child_pids(self) -> list[int]:
        return [p.pid for p, _ in self._children if p.pid is not None]


def _env_process(conn: Connection, parent_end: Connection, groups: list[EnvGroup], parent_pid: int) -> None:
    """An env process's loop: run commands until told to stop or the parent is gone."""
    parent_end.close()  # else this process holds the pipe open and never sees the parent's end close
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle; it stops us
    while True:
        while not conn.poll(ORPHAN_CHECK_S):
            if os.getppid() != parent_pid:
                return
        try:
            command, payload = conn.recv()
        except (EOFError, OSError):
            return
        if command == "stop":
            return
        try:
            reply: tuple[str, Any] = ("ok", run_command(groups, command, payload))
        except BaseException:
            reply = ("error", traceback.format_exc())
        try:
            conn.send(reply)
        except (BrokenPipeError, OSError):
            return
