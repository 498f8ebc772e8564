"""Worker processes that step envs in bursts on command, for limits measured between the iterations
of another measurement (`bench/train_throughput.py`'s `LimitWorkers`, `bench/rollout_replay.py`'s
`ReplayWorkers`).

The processes stay up between bursts (idle, blocked on their queues), so a limit can be measured in
short bursts beside what it bounds: both then see the same machine, which on a shared VM drifts by
±10% within seconds. A worker answers each command with (steps, started, ended, cpu_s, ...).
"""

from __future__ import annotations

import itertools
import multiprocessing
import queue
from collections.abc import Callable, Sequence
from typing import Any


def env_shares(num_envs: int, processes: int) -> list[range]:
    """The envs each process steps: consecutive runs of near-equal size, the first ones larger."""
    bounds = [0]
    for i in range(processes):
        bounds.append(bounds[-1] + num_envs // processes + (i < num_envs % processes))
    return [range(a, b) for a, b in itertools.pairwise(bounds)]


class BurstWorkers:
    """One spawned process per entry of `args`, each running `target(*args[i], commands, results)`;
    `_burst` sends every process its command and sums their answers; `total()` sums recorded bursts."""

    kind = "worker"
    """what the error says a dead process was"""

    def __init__(self) -> None:
        self._ctx = multiprocessing.get_context("spawn")
        self._results = self._ctx.Queue()
        self._commands: list[Any] = []
        self._procs: list[multiprocessing.process.BaseProcess] = []
        self.bursts: list[dict[str, Any]] = []

    def _start(self, target: Callable[..., None], args: Sequence[tuple[Any, ...]]) -> None:
        self._commands = [self._ctx.Queue() for _ in args]
        self._procs = [
            self._ctx.Process(target=target, args=(*a, commands, self._results), daemon=True)
            for a, commands in zip(args, self._commands, strict=True)
        ]
        for p in self._procs:
            p.start()

    @property
    def processes(self) -> int:
        return len(self._procs)

    def _burst(self, commands: Sequence[Any], record: bool) -> tuple[dict[str, Any], list[tuple[Any, ...]]]:
        """Every process its command, all at once; the burst (steps, wall and CPU seconds) and the
        processes' answers."""
        for queue_, command in zip(self._commands, commands, strict=True):
            queue_.put(command)
        outcomes = [self._result() for _ in self._procs]
        burst: dict[str, Any] = {
            "steps": sum(o[0] for o in outcomes),
            "wall_s": max(o[2] for o in outcomes) - min(o[1] for o in outcomes),
            "cpu_s": sum(o[3] for o in outcomes),
        }
        if record:
            self.bursts.append(burst)
        return burst, outcomes

    def _result(self) -> tuple[Any, ...]:
        while True:
            try:
                return self._results.get(timeout=1.0)
            except queue.Empty:
                dead = [p for p in self._procs if not p.is_alive()]
                if dead:
                    raise RuntimeError(f"a {self.kind} process exited with code {dead[0].exitcode}") from None

    def total(self, bursts: list[dict[str, Any]] | None = None) -> dict[str, Any]:
        bursts = self.bursts if bursts is None else bursts
        steps = sum(b["steps"] for b in bursts)
        wall = sum(b["wall_s"] for b in bursts)
        return {
            "steps_per_s": steps / wall,
            "steps": steps,
            "wall_s": wall,
            "cpu_s": sum(b["cpu_s"] for b in bursts),
            "bursts": len(bursts),
            "processes": self.processes,
        }

    def close(self) -> None:
        for commands in self._commands:
            commands.put(None)
        # one that died may leave the others waiting (at a barrier): no point waiting for them then
        wait = 30.0 if all(p.is_alive() for p in self._procs) else 1.0
        for p in self._procs:
            p.join(timeout=wait)
            if p.is_alive():
                p.kill()

    def __enter__(self) -> BurstWorkers:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
