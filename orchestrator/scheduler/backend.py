"""Where the scheduler's jobs run: the backend protocol, and the Ray backend (local, or a cluster).

The scheduler never touches Ray itself. It starts training actors, queues their iterations (an actor runs
its calls in the order they were queued), submits evaluation batches and waits for whichever result is
ready first, all through `Backend`. `orchestrator.scheduler.inprocess` runs the same jobs in this process
for tests.
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Generic, Protocol, TypeVar, cast

from orchestrator.errors import OrchError

if TYPE_CHECKING:  # annotations only: the workers' modules import torch
    from workers.evaluate import SnapshotEvaluation, SnapshotToEvaluate
    from workers.finetune import InitFrom
    from workers.train import IterationResult, TrainConfig

T = TypeVar("T", covariant=True)

ALIVE_TIMEOUT_S = 3.0
"""how long `RayBackend.alive` waits for Ray's control store (GCS) to answer"""
DEAD_AFTER_S = 15.0
"""a backend that fails its liveness check for this long is gone"""


class Future(Generic[T]):
    """A call in flight on a backend, whose result is a `T`. Compared by identity.

    `ref` is the backend's own handle of the call (a Ray ObjectRef, ...): only the backend reads it.
    """

    __slots__ = ("ref",)

    def __init__(self, ref: object) -> None:
        self.ref = ref

    def __repr__(self) -> str:
        return f"Future({self.ref!r})"


class TrainerHandle(Protocol):
    """A training actor on a backend (a Ray actor handle, ...): opaque to the scheduler."""


class Backend(Protocol):
    """What the scheduler needs from the machines it runs jobs on."""

    def start(self) -> float:
        """Connect (or start) the compute; the CPUs there are."""
        ...

    def shutdown(self) -> None:
        """Release what `start` started."""
        ...

    def start_trainer(
        self, config: TrainConfig, store_url: str, resume_uri: str | None, init: InitFrom | None = None
    ) -> TrainerHandle:
        """A training actor for one run (continuing after the snapshot at `resume_uri` if given, else
        starting from another run's snapshot if `init` is given: a fine-tuned run)."""
        ...

    def run_iteration(self, trainer: TrainerHandle) -> Future[list[IterationResult]]:
        """Queue one more training iteration on the actor, behind the calls already queued there."""
        ...

    def node_of(self, trainer: TrainerHandle) -> Future[str]:
        """Queue a call for where the actor runs (host and backend node id)."""
        ...

    def submit_evaluation(
        self,
        store_url: str,
        snapshots: Sequence[SnapshotToEvaluate],
        target: str,
        episodes: int,
        steps_per_seed: int,
        deterministic: bool,
    ) -> Future[list[SnapshotEvaluation]]:
        """Evaluate a batch of snapshots on one target env."""
        ...

    def wait(self, futures: Sequence[Future[object]], timeout: float) -> list[Future[object]]:
        """Those of `futures` that are ready, at least one (empty after `timeout` seconds with none
        ready): the scheduler records the evaluations among them together."""
        ...

    def result(self, future: Future[T], timeout: float | None = None) -> T:
        """The call's result; raises the job's error if it failed (or TimeoutError)."""
        ...

    def kill(self, trainer: TrainerHandle) -> None:
        """Stop the actor now, dropping its queued calls; never raises."""
        ...

    def cancel(self, future: Future[object]) -> None:
        """Stop a submitted evaluation; never raises."""
        ...

    def node(self) -> str:
        """Where the scheduler itself runs (host and backend node id)."""
        ...

    def alive(self) -> bool:
        """Whether the compute can still be reached (a check of a few seconds at most)."""
        ...


class BackendDeadError(OrchError):
    """The backend's compute went away under the scheduler (Ray stopped, the node it runs on lost)."""


class LivenessWatch:
    """Raises BackendDeadError once the backend has failed every liveness check for `dead_after_s`."""

    def __init__(self, backend: Backend, dead_after_s: float = DEAD_AFTER_S) -> None:
        self.backend = backend
        self.dead_after_s = dead_after_s
        self.failing_since: float | None = None

    def check(self, now: float) -> None:
        if self.backend.alive():
            self.failing_since = None
            return
        if self.failing_since is None:
            self.failing_since = now
        elif now - self.failing_since >= self.dead_after_s:
            raise BackendDeadError(
                f"the compute backend has not answered for {now - self.failing_since:.0f}s"
            )


class RayBackend:
    """Jobs as Ray actors (training) and tasks (evaluation), on local Ray or the cluster at `address`."""

    def __init__(self, address: str | None, *, train_cpus: int = 1, eval_cpus: int = 1) -> None:
        self.address = address
        self.train_cpus = train_cpus
        self.eval_cpus = eval_cpus
        self._owns_ray = False

    def start(self) -> float:
        import ray

        if not ray.is_initialized():
            self._owns_ray = True
            # Ray starts its workers at niceness 15; on a busy machine that starves the jobs
            os.environ.setdefault("RAY_worker_niceness", "0")
            ray.init(
                address=self.address,
                include_dashboard=False,
                log_to_driver=False,
                logging_level=logging.WARNING,
                runtime_env={"env_vars": {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}},
            )
        self._actor_cls, self._eval_fn = _ray_remote_classes(self.train_cpus, self.eval_cpus)
        return float(ray.cluster_resources().get("CPU", 1.0))

    def shutdown(self) -> None:
        if self._owns_ray:
            import ray

            ray.shutdown()
            self._owns_ray = False

    def start_trainer(
        self, config: TrainConfig, store_url: str, resume_uri: str | None, init: InitFrom | None = None
    ) -> TrainerHandle:
        handle: TrainerHandle = self._actor_cls.remote(config, store_url, resume_uri, init)
        return handle

    def run_iteration(self, trainer: TrainerHandle) -> Future[list[IterationResult]]:
        return Future(trainer.run_iterations.remote(1))  # type: ignore[attr-defined]

    def node_of(self, trainer: TrainerHandle) -> Future[str]:
        return Future(trainer.node.remote())  # type: ignore[attr-defined]

    def submit_evaluation(
        self,
        store_url: str,
        snapshots: Sequence[SnapshotToEvaluate],
        target: str,
        episodes: int,
        steps_per_seed: int,
        deterministic: bool,
    ) -> Future[list[SnapshotEvaluation]]:
        ref = self._eval_fn.remote(
            store_url, list(snapshots), target, episodes, steps_per_seed, deterministic
        )
        return Future(ref)

    def wait(self, futures: Sequence[Future[object]], timeout: float) -> list[Future[object]]:
        import ray

        by_ref = {f.ref: f for f in futures}
        ready, rest = ray.wait(list(by_ref), num_returns=1, timeout=timeout)
        if ready and rest:  # and whatever else is ready by now, without waiting for more
            more, _ = ray.wait(rest, num_returns=len(rest), timeout=0)
            ready += more
        return [by_ref[r] for r in ready]

    def result(self, future: Future[T], timeout: float | None = None) -> T:
        import ray

        value: T = ray.get(cast(Any, future.ref), timeout=timeout)  # an ObjectRef of a T
        return value

    def kill(self, trainer: TrainerHandle) -> None:
        import ray

        try:
            ray.kill(cast(Any, trainer), no_restart=True)  # a TrainerHandle is an actor handle
        except Exception:
            pass

    def cancel(self, future: Future[object]) -> None:
        import ray

        try:
            ray.cancel(future.ref, force=True)
        except Exception:
            pass

    def node(self) -> str:
        return node_name()

    def alive(self) -> bool:
        """Ray's control store answers and counts this process's node alive.

        Once Ray is stopped under a driver, `ray.wait` only ever times out: this is how the scheduler
        tells a dead cluster from a quiet one.
        """
        import ray

        if not ray.is_initialized():
            return False
        try:
            from ray._private.worker import global_worker

            me = ray.get_runtime_context().get_node_id()
            gcs = cast(Any, global_worker).gcs_client  # a private attribute Ray's stubs leave out
            nodes = gcs.get_all_node_info(timeout=ALIVE_TIMEOUT_S)
        except Exception:
            return False
        for node_id, info in nodes.items():
            if node_id.hex() == me:
                return bool(info.state == type(info).ALIVE)
        return False


def node_name() -> str:
    """This host, and the Ray node id where Ray runs here."""
    host = socket.gethostname()
    try:
        import ray

        if ray.is_initialized():
            return f"{host}/{ray.get_runtime_context().get_node_id()[:12]}"
    except Exception:
        pass
    return host


def _ray_remote_classes(train_cpus: int, eval_cpus: int) -> tuple[Any, Any]:
    """Ray's remote wrappers (untyped: Ray builds them at run time) of the training actor and evaluation."""
    import ray

    from workers.evaluate import evaluate
    from workers.node import node_identity
    from workers.train import Trainer

    class TrainerActor(Trainer):
        def node(self) -> str:
            return node_identity()

        def pid(self) -> int:
            return os.getpid()

    # a training job steps its envs in as many processes as it has CPUs (workers.envgroups)
    actor_cls = ray.remote(
        num_cpus=train_cpus,
        max_restarts=0,
        runtime_env={"env_vars": {"ORCH_ENV_THREADS": str(train_cpus)}},
    )(TrainerActor)

    eval_fn = ray.remote(num_cpus=eval_cpus, max_retries=2)(evaluate)
    return actor_cls, eval_fn
