"""The fast path of `workers.sampling.VecEnv`: Hopper and Humanoid stepped in tight MuJoCo loops.

`fast_spec(env)` says whether an env (as `workers.envs.make` builds it) is one the fast path
reproduces exactly; `make_batch` builds the `EnvBatch` stepping a slice of such envs (which
`workers.envgroups` spreads over env processes). See `spec.py` for what is covered.
"""

from __future__ import annotations

import os

from workers.fastenv.batch import EnvBatch, SliceBuffers
from workers.fastenv.spec import FastSpec, fast_spec

THREADS_ENV_VAR = "ORCH_ENV_THREADS"
"""CPUs one job may use: the processes stepping a VecEnv's envs, and (at 2 or more) the PPO update's
second thread. Default: the CPUs this process may run on, whatever Ray reserved for it; set it to 1 where a
node runs as many jobs as it has CPUs."""


def batch_class(spec: FastSpec) -> type[EnvBatch]:
    """The `EnvBatch` subclass that steps envs of `spec`'s kind."""
    if spec.kind == "hopper":
        from workers.fastenv.hopper import HopperBatch

        return HopperBatch
    if spec.kind == "humanoid":
        from workers.fastenv.humanoid import HumanoidBatch

        return HumanoidBatch
    raise ValueError(f"no fast path for {spec.kind!r}")


def make_batch(spec: FastSpec, buffers: SliceBuffers) -> EnvBatch:
    return batch_class(spec)(spec, buffers)


def default_threads(num_envs: int) -> int:
    """`ORCH_ENV_THREADS` if set, else the CPUs available to this process; at most `num_envs`."""
    value = os.environ.get(THREADS_ENV_VAR)
    if value:
        try:
            threads = int(value)
        except ValueError:
            raise ValueError(f"{THREADS_ENV_VAR} must be a positive integer, got {value!r}") from None
        if threads < 1:
            raise ValueError(f"{THREADS_ENV_VAR} must be a positive integer, got {value!r}")
    else:
        try:
            threads = len(os.sched_getaffinity(0))
        except AttributeError:  # not Linux
            threads = os.cpu_count() or 1
    return max(1, min(threads, num_envs))


__all__ = [
    "THREADS_ENV_VAR",
    "EnvBatch",
    "FastSpec",
    "SliceBuffers",
    "batch_class",
    "default_threads",
    "fast_spec",
    "make_batch",
]
