"""Training algorithms, and the interface the training job drives them through."""

from __future__ import annotations

from typing import NamedTuple, Protocol

import torch

from db.store import Role


class PhaseMetrics(NamedTuple):
    """What one phase of a training iteration reports (one `train_metrics` row)."""

    phase: str
    """whose update it was: protagonist | adversary"""
    timesteps: int
    """env steps done when the phase ended"""
    metrics: dict[str, float]


class Algorithm(Protocol):
    """One training algorithm as `workers.train.Trainer` drives it.

    `iterate()` runs one training iteration and returns the metrics of its phases in order: PPO has
    one (protagonist), the RARL family two (protagonist, then adversary). The iteration counter and
    the env-step counter advance inside it. `state_tensors(role)` is what a snapshot of `role`
    stores: the protagonist's is what `workers.snapshot.load_policy` reads plus everything
    `load_state` needs to resume; other roles store their policy under a `<role>.` prefix.
    `load_start(tensors, metadata, fresh_optimizer=...)` starts a fresh run from another run's
    protagonist snapshot (`workers.finetune`): its policy, critic, normaliser (and Adam).
    """

    roles: tuple[Role, ...]
    iteration: int
    timesteps: int

    def iterate(self) -> list[PhaseMetrics]: ...

    def state_tensors(self, role: Role = ...) -> tuple[dict[str, torch.Tensor], dict[str, str]]: ...

    def load_state(self, tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> None: ...

    def load_start(
        self, tensors: dict[str, torch.Tensor], metadata: dict[str, str], *, fresh_optimizer: bool
    ) -> None: ...

    def close(self) -> None: ...
