"""Snapshots waiting for evaluation, per target env and budget, taken in batches."""

from __future__ import annotations

from collections import defaultdict, deque
from dataclasses import dataclass, field

from orchestrator.grid.spec import Budget


@dataclass(frozen=True)
class QueuedEvaluation:
    snapshot_id: int
    uri: str
    request_id: int | None = None
    """the evaluation request it answers; None for the experiment's own protocol"""


@dataclass(frozen=True)
class EvalBatch:
    target_env_id: int
    target: str
    budget: Budget
    items: tuple[QueuedEvaluation, ...]


@dataclass
class Queue:
    """Evaluations waiting, per (target env, budget): one batch evaluates one target with one budget."""

    by_key: dict[tuple[int, Budget], deque[QueuedEvaluation]] = field(
        default_factory=lambda: defaultdict(deque)
    )
    names: dict[int, str] = field(default_factory=dict)

    def add(
        self,
        snapshot_id: int,
        uri: str,
        target_id: int,
        target_name: str,
        budget: Budget,
        request_id: int | None = None,
    ) -> None:
        self.by_key[(target_id, budget)].append(QueuedEvaluation(snapshot_id, uri, request_id))
        self.names[target_id] = target_name

    def __len__(self) -> int:
        return sum(len(q) for q in self.by_key.values())

    def batches(self, batch: int) -> int:
        """How many `take(batch)` empty the queue."""
        return sum(-(-len(q) // batch) for q in self.by_key.values())

    def discard(self, snapshot_ids: frozenset[int]) -> None:
        """Forget the snapshots `snapshot_ids` (their rows are gone)."""
        for key, q in self.by_key.items():
            self.by_key[key] = deque(item for item in q if item.snapshot_id not in snapshot_ids)

    def take(self, batch: int) -> EvalBatch | None:
        """The longest queue's first ``batch`` snapshots: fuller batches amortise env and model set-up."""
        if not len(self):
            return None
        key = max(self.by_key, key=lambda k: len(self.by_key[k]))
        q = self.by_key[key]
        items = tuple(q.popleft() for _ in range(min(batch, len(q))))
        target_id, budget = key
        return EvalBatch(target_id, self.names[target_id], budget, items)
