"""Run one function over several env batches in parallel: the first on the calling thread, the rest on
helper threads.

Threads rather than processes: `mujoco.mj_step` releases the GIL, and physics is most of a step, so
threads step batches in parallel while sharing the VecEnv's buffers directly (no shared memory, no
copies, no IPC), and nothing can outlive the process as an orphan. Each helper waits on a lock that
the caller releases (a plain `threading.Lock` is the cheapest cross-thread wake-up Python has).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from typing import Generic, TypeVar

T = TypeVar("T")


class _Helper(threading.Thread):
    def __init__(self, item: object, name: str) -> None:
        super().__init__(name=name, daemon=True)
        self.item = item
        self.go = threading.Lock()
        self.go.acquire()
        self.done = threading.Lock()
        self.done.acquire()
        self.fn: Callable[[object], None] | None = None
        self.error: BaseException | None = None
        self.stopping = False

    def run(self) -> None:
        while True:
            self.go.acquire()
            if self.stopping:
                self.done.release()
                return
            try:
                assert self.fn is not None
                self.fn(self.item)
            except BaseException as exc:  # handed to the caller, which re-raises it
                self.error = exc
            self.done.release()


class ParallelMap(Generic[T]):
    """`run(fn)` calls `fn(item)` for every item, in parallel, and returns when all are done."""

    def __init__(self, items: Sequence[T], name: str = "orch-envs") -> None:
        if not items:
            raise ValueError("ParallelMap needs at least one item")
        self.items = list(items)
        self._helpers = [_Helper(item, f"{name}-{i}") for i, item in enumerate(self.items[1:], start=1)]
        for helper in self._helpers:
            helper.start()
        self._closed = False

    def run(self, fn: Callable[[T], None]) -> None:
        if self._closed:
            raise RuntimeError("ParallelMap is closed")
        for helper in self._helpers:
            helper.fn = fn  # type: ignore[assignment]
            helper.go.release()
        error: BaseException | None = None
        try:
            fn(self.items[0])
        except BaseException as exc:
            error = exc
        for helper in self._helpers:
            helper.done.acquire()
            helper.fn = None  # keep no reference to the caller's objects between runs
            if helper.error is not None and error is None:
                error = helper.error
            helper.error = None
        if error is not None:
            raise error

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for helper in self._helpers:
            helper.stopping = True
            helper.go.release()
        for helper in self._helpers:
            helper.join()
