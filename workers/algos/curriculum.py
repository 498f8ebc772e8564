"""Adversary curricula of the RARL family (thesis §3.1.3.3): which adversary the protagonist meets.

Iterations are the RARL job's outer iterations. The adversary "of iteration j" is the adversary as the
adversary phase of iteration j left it; iteration 0 is the untrained initial adversary. When the
protagonist phase of iteration k runs, the newest adversary is that of iteration v = k - 1.

- `none`: the current adversary, i.e. always iteration v.
- `last_t`: iteration j drawn uniformly from the last T adversaries, {max(0, v - T + 1), ..., v}.
- `ps` (PS-Curriculum): every adversary is kept; j is drawn uniformly from the integers in
  [chi * v, v], i.e. {ceil(chi * v), ..., v}: the discrete Uniform(chi * v, v).

A draw is made for every protagonist rollout. The curriculum holds only (iteration, store URI) pairs;
the adversaries themselves live in the snapshot store, so the state is small JSON that a snapshot
carries for resuming.
"""

from __future__ import annotations

import json
import math
from fractions import Fraction
from typing import NamedTuple

import numpy as np

CURRICULA = ("none", "last_t", "ps")


class PoolEntry(NamedTuple):
    iteration: int
    uri: str


def last_t_range(newest: int, last_t: int) -> range:
    """The iterations the last-T curriculum draws from when `newest` is the newest adversary."""
    return range(max(0, newest - last_t + 1), newest + 1)


def ps_range(newest: int, chi: float) -> range:
    """The iterations j with chi * newest <= j <= newest (chi taken as the nearest simple fraction,
    so that 0.3 * 10 is 3, not 3.0000000000000004)."""
    if not 0 < chi <= 1:
        raise ValueError(f"chi must be in (0, 1]; got {chi}")
    low = math.ceil(Fraction(chi).limit_denominator(1_000_000) * newest)
    return range(low, newest + 1)


def draw_uniform(candidates: range, rng: np.random.Generator) -> int:
    """One element of `candidates`, uniformly."""
    if len(candidates) == 0:
        raise ValueError("no adversary to draw from")
    return int(candidates[rng.integers(len(candidates))])


class AdversaryCurriculum:
    """The adversaries a curriculum can still draw, and the draw itself."""

    def __init__(self, kind: str, last_t: int = 10, chi: float = 0.5) -> None:
        if kind not in CURRICULA:
            raise ValueError(f"curriculum must be one of {', '.join(CURRICULA)}; got {kind!r}")
        if last_t < 1:
            raise ValueError(f"curriculum_last_t must be at least 1; got {last_t}")
        ps_range(0, chi)  # validates chi
        self.kind = kind
        self.last_t = last_t
        self.chi = chi
        self.pool: dict[int, str] = {}
        """adversary URIs by iteration, oldest first"""

    @property
    def enabled(self) -> bool:
        """Whether the protagonist meets stored adversaries (rather than the current one)."""
        return self.kind != "none"

    @property
    def newest(self) -> int:
        """v: the iteration of the newest adversary added."""
        if not self.pool:
            raise ValueError("the curriculum has no adversaries yet")
        return next(reversed(self.pool))  # added in order of iteration

    def candidates(self) -> range:
        """The iterations the next draw chooses among."""
        if self.kind == "last_t":
            return last_t_range(self.newest, self.last_t)
        if self.kind == "ps":
            return ps_range(self.newest, self.chi)
        return range(self.newest, self.newest + 1)

    def add(self, iteration: int, uri: str) -> None:
        """Record the adversary of `iteration` (the next after the newest); last_t forgets the ones it
        can no longer draw."""
        if self.pool and iteration != self.newest + 1:
            raise ValueError(f"adversary of iteration {iteration} added after {self.newest}")
        self.pool[iteration] = uri
        if self.kind == "last_t":
            keep = last_t_range(iteration, self.last_t)
            self.pool = {j: u for j, u in self.pool.items() if j in keep}

    def draw(self, rng: np.random.Generator) -> PoolEntry:
        """The adversary for the next protagonist rollout."""
        iteration = draw_uniform(self.candidates(), rng)
        return PoolEntry(iteration, self.pool[iteration])

    def to_json(self) -> str:
        return json.dumps(
            {
                "kind": self.kind,
                "last_t": self.last_t,
                "chi": self.chi,
                "pool": [[j, u] for j, u in self.pool.items()],
            }
        )

    @classmethod
    def from_json(cls, text: str) -> AdversaryCurriculum:
        data = json.loads(text)
        curriculum = cls(data["kind"], data["last_t"], data["chi"])
        curriculum.pool = {int(j): str(u) for j, u in data["pool"]}
        return curriculum
