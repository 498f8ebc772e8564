"""Stepping N seeded environments together, with auto-reset and episode bookkeeping.

The interface is small on purpose (`reset`, `step`, `collect`, `close`, a few attributes) so that
callers do not care how the envs are stepped. Two ways, same results to the last bit:

- the fast path (`workers.fastenv`), for every Hopper and Humanoid env `workers.envs.make` builds,
  adversary variant included: the envs' physics stepped in tight loops of MuJoCo calls over one
  shared `MjModel` (the env's own, edited model), observations and rewards computed in numpy;
- otherwise, the Gymnasium envs themselves, one after the other.

Either way the envs are stepped in fixed groups (`workers.envgroups`), spread over this process and
forked env processes sharing the arrays; `collect` runs a whole rollout, policy inference included,
inside those processes.
"""

from __future__ import annotations

import sys
import weakref
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch

from workers.actors import ActorParams
from workers.envgroups import GROUP_SIZE, EnvGroup, GroupRunner, GymBatch, Pending, SharedArena
from workers.envs import make as make_env
from workers.fastenv import SliceBuffers, default_threads, fast_spec, make_batch


class StepResult(NamedTuple):
    """What one `VecEnv.step` returns; arrays have a leading N (envs) axis.

    The arrays are the VecEnv's own buffers: the next `step` or `reset` overwrites them, so copy what
    you keep.
    """

    obs: np.ndarray
    """[N, obs_dim] observations to act on next: after an auto-reset where an episode ended."""
    rewards: np.ndarray
    """[N] rewards of this step."""
    terminated: np.ndarray
    """[N] bool: the episode reached a terminal state (no bootstrap)."""
    truncated: np.ndarray
    """[N] bool: the episode was cut by the env's time limit (bootstrap from `final_obs`)."""
    final_obs: np.ndarray
    """[N, obs_dim] the true next observations: the episode's last one where it ended, else = `obs`."""
    episode_returns: np.ndarray
    """[N] undiscounted return of the episode that ended at this step; valid where terminated | truncated."""
    episode_lengths: np.ndarray
    """[N] length of the episode that ended at this step; valid where terminated | truncated."""


class Rollout(NamedTuple):
    """`VecEnv.collect`'s result: T = horizon steps in N envs, tensors [T, N, ...] (copies, kept)."""

    obs: torch.Tensor
    """[T, N, obs_dim] float64 observations acted on, s_t"""
    next_obs: torch.Tensor
    """[T, N, obs_dim] float64 true next observations (the episode's last one where it ended)"""
    actions: torch.Tensor
    """[T, N, act_dim] float32 sampled actions, before the env clips them"""
    rewards: torch.Tensor
    """[T, N] float32"""
    terminated: torch.Tensor
    """[T, N] bool"""
    dones: torch.Tensor
    """[T, N] bool: terminated or truncated"""
    episode_returns: torch.Tensor
    """[E] float64 returns of the episodes that ended in the rollout, in (t, env) order"""
    episode_lengths: torch.Tensor
    """[E] int64 their lengths"""


class RolloutCopies:
    """The arrays `VecEnv.collect` copies a rollout into, each reused once nothing refers to it.

    A Humanoid rollout's observations are 91 MB, twice (s_t and s_t+1). A fresh array of that size
    is fresh memory: its page faults (with transparent huge pages, their compaction) took 0.2-0.5 s
    an iteration, against ~0.01 s to copy into memory already mapped. So the arrays handed out are
    kept here and copied into again once the caller has dropped every tensor and view of them: a
    `torch.from_numpy` tensor (and every view of it) holds a reference to its array, so an array that
    only this pool refers to is free. Where the interpreter's reference counts cannot say so (the
    check at start-up), every rollout gets fresh arrays, as before.
    """

    KEEP = 2
    """arrays kept per name: the rollout in use, and the one before it if it is still held"""

    def __init__(self) -> None:
        self._pools: dict[str, list[np.ndarray]] = {}
        self.reused = 0
        """copies made into a kept array (for tests and benches)"""
        self.counts_references = self._references_are_counted()

    @staticmethod
    def _free(pool: list[np.ndarray], i: int) -> bool:
        return sys.getrefcount(pool[i]) <= _FREE_REFERENCES

    @classmethod
    def _references_are_counted(cls) -> bool:
        """Whether `_free` tells an array only a pool holds from one held elsewhere too."""
        probe = [np.empty(1)]
        free_alone = cls._free(probe, 0)
        held = probe[0]  # noqa: F841 (a second reference)
        return free_alone and not cls._free(probe, 0)

    def copy(self, name: str, source: np.ndarray) -> np.ndarray:
        """A copy of `source` that nothing else refers to: a kept array if one is free."""
        pool = self._pools.setdefault(name, [])
        if self.counts_references:
            for i in range(len(pool)):
                if self._free(pool, i) and pool[i].shape == source.shape and pool[i].dtype == source.dtype:
                    np.copyto(pool[i], source)
                    self.reused += 1
                    return pool[i]
        copy = source.copy()
        if self.counts_references:
            if len(pool) >= self.KEEP:  # every kept one is held: keep the newest instead
                pool.pop(0)
            pool.append(copy)
        return copy


_FREE_REFERENCES = 2
"""`sys.getrefcount(pool[i])` of an array only its pool holds: the list's and the call's own"""


class LearnerBuffers(NamedTuple):
    """Float32 arrays an `EnvExecutor` shares with the env processes, for a learner's batch."""

    obs: np.ndarray
    """[T * N, obs_dim] normalised observations"""
    returns: np.ndarray
    """[T * N] value targets"""


class EnvExecutor:
    """Runs work in the first env process of a VecEnv while the caller goes on (the envs are idle
    meanwhile: a learner's update does not step them), on `buffers` both processes share."""

    def __init__(self, runner: GroupRunner, buffers: LearnerBuffers) -> None:
        self._runner = runner
        self.buffers = buffers

    def start(self, fn: Callable[..., Any], *args: Any) -> Pending:
        """Run `fn(buffers, *args)` in the env process; `.result()` waits for its return value. Until
        then the envs take no command."""
        return self._runner.start_beside(_on_learner_buffers, (fn, args))


def _on_learner_buffers(arrays: dict[str, np.ndarray], fn: Callable[..., Any], args: tuple[Any, ...]) -> Any:
    return fn(LearnerBuffers(arrays["learner.obs"], arrays["learner.returns"]), *args)


class VecEnv:
    """N envs made by `workers.envs.make(env_name, **env_kwargs)`; env i is seeded with `seed + i`.

    Actions are clipped to the action space before they reach the envs (the caller keeps the
    unclipped ones for log-probabilities). An env whose episode ends is reset at once, without a
    seed, so env i plays one reproducible stream of episodes after `reset(seed)`.

    `fast`: None (default) takes the fast path where it is exact, True insists on it (ValueError
    otherwise), False steps the Gymnasium envs. `processes`: how many processes step the envs, this
    one included (default `workers.fastenv.default_threads`: `ORCH_ENV_THREADS`, else the usable
    CPUs; at most one per group of `GROUP_SIZE` envs; 1 where fork is not available). `horizon`:
    the length of the rollouts `collect` returns (None: no `collect`).
    """

    def __init__(
        self,
        env_name: str,
        num_envs: int,
        seed: int,
        env_kwargs: Mapping[str, Any] | None = None,
        *,
        fast: bool | None = None,
        processes: int | None = None,
        horizon: int | None = None,
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs}")
        if horizon is not None and horizon < 1:
            raise ValueError(f"horizon must be at least 1, got {horizon}")
        self.env_name = env_name
        self.num_envs = num_envs
        self.seed = seed
        self.horizon = horizon
        kwargs = dict(env_kwargs or {})
        self.single_env = make_env(env_name, **kwargs)
        """one env of the kind stepped, for its spaces and attributes (the fast path never steps it)"""
        obs_space = self.single_env.observation_space
        act_space = self.single_env.action_space
        if not (isinstance(obs_space, gym.spaces.Box) and len(obs_space.shape) == 1):
            raise TypeError(f"{env_name}: observations must be a 1-D Box, got {obs_space}")
        if not (isinstance(act_space, gym.spaces.Box) and len(act_space.shape) == 1):
            raise TypeError(f"{env_name}: actions must be a 1-D Box, got {act_space}")
        self.obs_dim = int(obs_space.shape[0])
        self.act_dim = int(act_space.shape[0])
        self.action_low = act_space.low.astype(np.float64)
        self.action_high = act_space.high.astype(np.float64)

        spec = fast_spec(self.single_env) if fast is not False else None
        if fast and spec is None:
            raise ValueError(f"{env_name}: no exact fast path for this env (built with {kwargs})")
        self.fast = spec is not None
        """whether the fast path steps the envs"""

        a = self._arrays = self._allocate(num_envs, horizon)
        self._result = StepResult(
            obs=a["obs"],
            rewards=a["rewards"],
            terminated=a["terminated"],
            truncated=a["truncated"],
            final_obs=a["final_obs"],
            episode_returns=a["episode_returns"],
            episode_lengths=a["episode_lengths"],
        )
        self._needs_reset = True
        self._copies = RolloutCopies()
        self.envs: list[gym.Env] = []
        """the Gymnasium envs stepped one by one (empty on the fast path)"""
        groups: list[EnvGroup] = []
        for start in range(0, num_envs, GROUP_SIZE):
            rows = slice(start, min(start + GROUP_SIZE, num_envs))
            buffers = SliceBuffers(
                actions=a["actions"][rows],
                obs=a["obs"][rows],
                final_obs=a["final_obs"][rows],
                rewards=a["rewards"][rows],
                terminated=a["terminated"][rows],
                truncated=a["truncated"][rows],
                dones=a["dones"][rows],
            )
            if spec is not None:
                stepper: Any = make_batch(spec, buffers)
            else:
                envs = [
                    self.single_env if i == 0 else make_env(env_name, **kwargs)
                    for i in range(rows.start, rows.stop)
                ]
                self.envs += envs
                stepper = GymBatch(envs, buffers)
            groups.append(EnvGroup(len(groups), rows, stepper, a, self.action_low, self.action_high))
        wanted = default_threads(num_envs) if processes is None else max(1, int(processes))
        # Gymnasium envs may hold what does not survive a fork (renderers, sockets): one process.
        self._runner = GroupRunner(
            groups, wanted if spec is not None else 1, name=f"orch-{env_name.partition('?')[0]}"
        )
        self._finalizer = weakref.finalize(self, self._runner.close)

    def _allocate(self, n: int, horizon: int | None) -> dict[str, np.ndarray]:
        arena = SharedArena()
        od, ad = self.obs_dim, self.act_dim
        arrays: list[tuple[str, tuple[int, ...], type[np.generic]]] = [
            ("step_actions", (n, ad), np.float64),
            ("actions", (n, ad), np.float64),
            ("obs", (n, od), np.float64),
            ("final_obs", (n, od), np.float64),
            ("rewards", (n,), np.float64),
            ("terminated", (n,), np.bool_),
            ("truncated", (n,), np.bool_),
            ("dones", (n,), np.bool_),
            ("running_returns", (n,), np.float64),
            ("running_lengths", (n,), np.int64),
            ("episode_returns", (n,), np.float64),
            ("episode_lengths", (n,), np.int64),
            ("collect_seconds", (-(-n // GROUP_SIZE), 3), np.float64),
        ]
        if horizon is not None:
            t = horizon
            arrays += [
                ("rollout.obs", (t, n, od), np.float64),
                ("rollout.next_obs", (t, n, od), np.float64),
                ("rollout.actions", (t, n, ad), np.float32),
                ("rollout.noise", (t, n, ad), np.float32),
                ("rollout.rewards", (t, n), np.float32),
                ("rollout.terminated", (t, n), np.bool_),
                ("rollout.dones", (t, n), np.bool_),
                ("rollout.episode_returns", (t, n), np.float64),
                ("rollout.episode_lengths", (t, n), np.int64),
                ("learner.obs", (t * n, od), np.float32),
                ("learner.returns", (t * n,), np.float32),
            ]
        for name, shape, dtype in arrays:
            arena.reserve(name, shape, dtype)
        self._arena = arena  # keeps the mapping alive as long as the VecEnv
        return arena.allocate()

    @property
    def processes(self) -> int:
        """processes stepping the envs, this one included"""
        return self._runner.processes

    @property
    def env_pids(self) -> list[int]:
        """pids of the env processes this VecEnv forked (empty where this process steps them all)"""
        return self._runner.child_pids

    @property
    def local_steppers(self) -> list[Any]:
        """The steppers (`EnvBatch` on the fast path) of the groups this process steps itself, all of
        them with `processes=1`: their MuJoCo data, for inspection."""
        return [group.stepper for group in self._runner.own_groups]

    @property
    def last_obs(self) -> np.ndarray:
        """[N, obs_dim] the observations to act on now (the VecEnv's buffer; copy to keep)."""
        if self._needs_reset:
            raise RuntimeError("call VecEnv.reset() before stepping")
        return self._arrays["obs"]

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Reset env i with seed `seed + i` (`seed` defaults to the constructor's); returns [N, obs_dim]."""
        base = self.seed if seed is None else seed
        self._runner.run("reset", [base + i for i in range(self.num_envs)])
        self._needs_reset = False
        return self._arrays["obs"]

    def step(self, actions: np.ndarray) -> StepResult:
        """Step every env with its row of `actions` [N, act_dim]; auto-reset envs whose episode ended."""
        if self._needs_reset:
            raise RuntimeError("call VecEnv.reset() before stepping")
        target = self._arrays["step_actions"]
        if np.shape(actions) != target.shape:
            raise ValueError(f"actions must be shaped {target.shape}, got {np.shape(actions)}")
        target[:] = actions
        self._runner.run("step")
        return self._result

    def collect(self, actors: Sequence[ActorParams], noise: torch.Tensor) -> Rollout:
        """`horizon` steps of every env, acting with `actors` (each fills its columns of the action).

        Env i's action at step t is each actor's `mean(normalise(obs)) + std * noise[t, i]`, computed
        in the env processes; the same as calling `step` with those actions, to the bit. Shapes:
        `noise` [T, N, act_dim] standard normal.
        """
        if self._needs_reset:
            raise RuntimeError("call VecEnv.reset() before collecting")
        if self.horizon is None:
            raise ValueError("this VecEnv was built without a horizon; pass horizon= to collect")
        a = self._arrays
        if tuple(noise.shape) != a["rollout.noise"].shape:
            raise ValueError(f"noise must be shaped {a['rollout.noise'].shape}, got {tuple(noise.shape)}")
        spans = [(p.first_column, p.first_column + p.act_dim) for p in actors]
        if sorted(c for first, end in spans for c in range(first, end)) != list(range(self.act_dim)):
            raise ValueError(
                f"the actors' columns {spans} must cover the {self.act_dim} action dims once each"
            )
        a["rollout.noise"][:] = noise.numpy()
        self._runner.run("collect", list(actors))
        dones = a["rollout.dones"]

        def copy(name: str) -> torch.Tensor:
            return torch.from_numpy(self._copies.copy(name, a[f"rollout.{name}"]))

        return Rollout(
            obs=copy("obs"),
            next_obs=copy("next_obs"),
            actions=copy("actions"),
            rewards=copy("rewards"),
            terminated=copy("terminated"),
            dones=copy("dones"),
            episode_returns=torch.from_numpy(a["rollout.episode_returns"][dones]),
            episode_lengths=torch.from_numpy(a["rollout.episode_lengths"][dones]),
        )

    @property
    def executor(self) -> EnvExecutor | None:
        """Where a learner's work can run beside the envs, in an env process, on buffers for a batch of
        this VecEnv's rollouts; None where there is no env process or the VecEnv has no horizon."""
        if self._runner.processes < 2 or self.horizon is None:
            return None
        return EnvExecutor(
            self._runner, LearnerBuffers(self._arrays["learner.obs"], self._arrays["learner.returns"])
        )

    def collect_profile(self) -> list[dict[str, float]]:
        """Where each process's time went in the last `collect`: seconds stepping envs (physics and
        env logic), sampling actions, and storing the rollout; this process first."""
        seconds = self._arrays["collect_seconds"]
        return [
            dict(
                zip(
                    ("stepping_s", "sampling_s", "storing_s"),
                    seconds[share].sum(axis=0).tolist(),
                    strict=True,
                )
            )
            for share in self._runner.shares
        ]

    def running_episode(self, i: int) -> tuple[float, int]:
        """(return so far, steps so far) of env i's unfinished episode."""
        return float(self._arrays["running_returns"][i]), int(self._arrays["running_lengths"][i])

    def close(self) -> None:
        self._finalizer()
        self.single_env.close()
        for env in self.envs[1:]:
            env.close()

    def __enter__(self) -> VecEnv:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
