"""Training algorithms, and the interface the training job drives them through."""

from __future__ import annotations

from typing import Protocol

import torch


class Algorithm(Protocol):
    """One training algorithm as `workers.train.Trainer` drives it.

    `iterate()` runs one training iteration (collect, then update) and returns its metrics; the
    iteration counter and the env-step counter advance inside it. `state_tensors(role)` is what a
    snapshot of `role` stores: always what `workers.snapshot.load_policy` reads for that role's
    policy, and for the first role (the protagonist) also everything `load_state` needs to resume.
    """

    roles: tuple[str, ...]
    iteration: int
    timesteps: int

    def iterate(self) -> dict[str, float]: ...

    def state_tensors(self, role: str) -> tuple[dict[str, torch.Tensor], dict[str, str]]: ...

    def load_state(self, tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> None: ...

    def close(self) -> None: ...
