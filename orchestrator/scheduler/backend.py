"""Where the scheduler's jobs run: the backend protocol, and the Ray backend (local, or a cluster).

The scheduler never touches Ray itself. It starts training actors, queues their iterations (an actor runs
its calls in the order they were queued), submits evaluation batches and waits for whichever result is
ready first, all through `Backend`. `orchestrator.scheduler.inprocess` runs the same jobs in this process
for tests.

Training actors are reused across runs (a warm pool): an actor whose run finished is `release`d, keeps
its process (its imports done, its CPUs held) and trains the next run `start_trainer` is asked for, or
evaluates a batch the scheduler lends it (`submit_evaluation(..., on_idle_trainer=True)`; it is idle
again once the scheduler has taken that result); one that failed or was stopped is killed, and a new
one takes its place. The scheduler retires idle actors it cannot use (`orchestrator.scheduler.slots`).
"""

from __future__ import annotations

import logging
import os
import socket
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Generic, Protocol, TypeVar, cast

from orchestrator.errors import OrchError

if TYPE_CHECKING:  # annotations only
    from workers.config import TrainConfig
    from workers.jobs import InitFrom, IterationResult, SnapshotEvaluation, SnapshotToEvaluate

T = TypeVar("T", covariant=True)

ALIVE_TIMEOUT_S = 3.0
"""how long `RayBackend.alive` waits for Ray's control store (GCS) to answer"""
DEAD_AFTER_S = 15.0
"""a backend that fails its liveness check for this long is gone"""
IDLE_TRAINER_S = 30.0
"""an actor left idle this long is retired even when nothing else wants its CPUs (on a shared cluster,
other experiments may)"""


class Future(Generic[T]):
    """A call in flight on a backend, whose result is a `T`. Compared by identity.

    `ref` is the backend's own handle of the call (a Ray ObjectRef, ...): only the backend reads it.
    `lent`: an evaluation that runs on an idle training actor (no CPU of its own), as
    `submit_evaluation(..., on_idle_trainer=True)` asked and an idle actor allowed.
    """

    __slots__ = ("lent", "ref")

    def __init__(self, ref: object, *, lent: bool = False) -> None:
        self.ref = ref
        self.lent = lent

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
        starting from another run's snapshot if `init` is given: a fine-tuned run): an idle one of the
        pool if there is one, else a new one."""
        ...

    def release(self, trainer: TrainerHandle) -> None:
        """The actor's run finished and nothing is queued on it: keep it, idle, for the next run."""
        ...

    def idle_trainers(self) -> int:
        """How many released actors wait for a run or an evaluation (each holding its CPUs); a lent
        actor is idle again once its evaluation's `result` was taken."""
        ...

    def retire_idle(self, count: int | None = None, *, idle_for_s: float = 0.0) -> int:
        """Stop up to `count` idle actors (all if None), those idle for `idle_for_s` at least, the
        longest idle first; how many were stopped."""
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
        on_idle_trainer: bool = False,
    ) -> Future[list[SnapshotEvaluation]]:
        """Evaluate a batch of snapshots on one target env: in a job of its own, or with
        `on_idle_trainer` on an idle actor of the pool (in a job of its own if none is idle: the
        future's `lent` says which)."""
        ...

    def wait(self, futures: Sequence[Future[object]], timeout: float) -> list[Future[object]]:
        """Those of `futures` that are ready, at least one (empty after `timeout` seconds with none
        ready): the scheduler records the evaluations among them together."""
        ...

    def result(self, future: Future[T], timeout: float | None = None) -> T:
        """The call's result; raises the job's error if it failed (or TimeoutError)."""
        ...

    def kill(self, trainer: TrainerHandle) -> None:
        """Stop the actor now, dropping its queued calls (it is not reused); never raises."""
        ...

    def cancel(self, future: Future[object]) -> None:
        """Stop a submitted evaluation (a lent actor is killed with it); never raises."""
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
    """Jobs as Ray actors (training) and tasks (evaluation), on local Ray or the cluster at `address`.

    Training actors are `workers.host.TrainerHost`s, reused across runs unless `reuse_trainers` is
    False (then every run has a fresh actor, as before the pool: for comparisons).
    """

    def __init__(
        self,
        address: str | None,
        *,
        train_cpus: int = 1,
        eval_cpus: int = 1,
        reuse_trainers: bool = True,
    ) -> None:
        self.address = address
        self.train_cpus = train_cpus
        self.eval_cpus = eval_cpus
        self.reuse_trainers = reuse_trainers
        self._owns_ray = False
        self._trainer_factory: Any = None
        """what a TrainerHost builds for each run (None: `workers.train.Trainer`)"""
        self._idle: list[_IdleActor] = []
        self._lent: dict[Any, Any] = {}
        """the evaluations running on actors of the pool (ObjectRef: actor handle)"""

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
        self.retire_idle()  # on a cluster that outlives this scheduler, their CPUs go back now
        for actor in list(self._lent.values()):
            self.kill(actor)
        if self._owns_ray:
            import ray

            ray.shutdown()
            self._owns_ray = False

    def start_trainer(
        self, config: TrainConfig, store_url: str, resume_uri: str | None, init: InitFrom | None = None
    ) -> TrainerHandle:
        if (actor := self._take_idle()) is not None:
            actor.begin.remote(config, store_url, resume_uri, init)
            reused: TrainerHandle = actor
            return reused
        handle: TrainerHandle = self._actor_cls.remote(
            self._trainer_factory, config, store_url, resume_uri, init
        )
        return handle

    def release(self, trainer: TrainerHandle) -> None:
        if not self.reuse_trainers:
            self.kill(trainer)
            return
        # the run's trainer closes (its env processes exit) while the actor waits for the next run
        ended = cast(Any, trainer).end.remote()
        self._idle.append(_IdleActor(trainer, ended, time.monotonic()))

    def _take_idle(self) -> Any:
        """The most recently released idle actor still alive (the warmest), out of the idle list;
        None if there is none."""
        while self._idle:
            idle = self._idle.pop()
            if _still_alive(idle):
                return idle.actor
            self.kill(idle.actor)
        return None

    def idle_trainers(self) -> int:
        return len(self._idle)

    def retire_idle(self, count: int | None = None, *, idle_for_s: float = 0.0) -> int:
        now = time.monotonic()
        due = [i for i in self._idle if now - i.since >= idle_for_s]  # oldest first, as released
        due = due if count is None else due[:count]
        for idle in due:
            self._idle.remove(idle)
            _exit_gracefully(idle.actor)
        return len(due)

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
        on_idle_trainer: bool = False,
    ) -> Future[list[SnapshotEvaluation]]:
        args = (store_url, list(snapshots), target, episodes, steps_per_seed, deterministic)
        actor = self._take_idle() if on_idle_trainer else None
        if actor is None:
            return Future(self._eval_fn.remote(*args))
        ref = actor.evaluate.remote(*args)
        self._lent[ref] = actor
        return Future(ref, lent=True)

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

        try:
            value: T = ray.get(cast(Any, future.ref), timeout=timeout)  # an ObjectRef of a T
        except ray.exceptions.GetTimeoutError:
            raise
        except BaseException:
            if (actor := self._lent.pop(future.ref, None)) is not None:
                self.kill(actor)  # its process may be gone, or in a state nobody checked: not reused
            raise
        if (actor := self._lent.pop(future.ref, None)) is not None:
            self._idle.append(_IdleActor(actor, future.ref, time.monotonic()))
        return value

    def kill(self, trainer: TrainerHandle) -> None:
        import ray

        self._idle = [i for i in self._idle if i.actor is not trainer]
        self._lent = {ref: actor for ref, actor in self._lent.items() if actor is not trainer}
        try:
            ray.kill(cast(Any, trainer), no_restart=True)  # a TrainerHandle is an actor handle
        except Exception:
            pass

    def cancel(self, future: Future[object]) -> None:
        import ray

        if (actor := self._lent.pop(future.ref, None)) is not None:
            self.kill(actor)  # Ray cannot force-cancel an actor's call
            return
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


class _IdleActor:
    """A released actor of the pool: its handle, its last call (that ended its run, or its lent
    evaluation), since when idle."""

    __slots__ = ("actor", "ended", "since")

    def __init__(self, actor: Any, ended: Any, since: float) -> None:
        self.actor, self.ended, self.since = actor, ended, since


def _exit_gracefully(actor: Any) -> None:
    """Let an idle actor exit after its queued calls (its run's `end`), so that it reports its last
    task events (what `ray.timeline()` shows) before its CPUs go back; kill it if that cannot be
    queued. Never raises."""
    import ray

    try:
        actor.__ray_terminate__.remote()
    except Exception:
        try:
            ray.kill(actor, no_restart=True)
        except Exception:
            pass


def _still_alive(idle: _IdleActor) -> bool:
    """Whether an idle actor can take a run: False once the call that ended its last run failed (the
    actor died while idle). A call still running says nothing yet: the next run queues behind it."""
    import ray

    ready, _ = ray.wait([idle.ended], timeout=0)
    if not ready:
        return True
    try:
        ray.get(idle.ended, timeout=0)
    except Exception:
        return False
    return True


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

    from workers.host import TrainerHost, evaluate  # light: the workers import torch, not this process

    # a training job steps its envs in as many processes as it has CPUs (workers.envgroups)
    actor_cls = ray.remote(
        num_cpus=train_cpus,
        max_restarts=0,
        runtime_env={"env_vars": {"ORCH_ENV_THREADS": str(train_cpus)}},
    )(TrainerHost)

    eval_fn = ray.remote(num_cpus=eval_cpus, max_retries=2)(evaluate)
    return actor_cls, eval_fn
