"""What the jobs take and return: plain values, free of torch, so that the scheduler's process,
which only passes them on and records them, never imports torch, MuJoCo or Gymnasium."""

from __future__ import annotations

from dataclasses import dataclass

PROTAGONIST = "protagonist"


@dataclass(frozen=True)
class InitFrom:
    """Where a training job starts: the snapshot object, and whether Adam starts afresh."""

    uri: str
    fresh_optimizer: bool = True


@dataclass(frozen=True)
class SnapshotRecord:
    """A snapshot a training job wrote."""

    role: str
    iteration: int
    timesteps: int
    train_return: float | None
    uri: str
    sha256: str
    bytes: int


@dataclass(frozen=True)
class IterationResult:
    """One training iteration's outcome, as the job reports it."""

    iteration: int
    timesteps: int
    metrics: dict[str, float]
    snapshots: tuple[SnapshotRecord, ...]
    phase: str = PROTAGONIST
    """whose update these metrics describe: one train_metrics row per (iteration, phase)"""


@dataclass(frozen=True)
class SnapshotToEvaluate:
    snapshot_id: int
    uri: str


@dataclass(frozen=True)
class EpisodeResult:
    seed: int
    episode: int
    """index of the episode within its seed's stream"""
    return_: float
    length: int
    complete: bool
    """False only for a stream that ended no episode within its budget; its cut episode is kept"""


@dataclass(frozen=True)
class SnapshotEvaluation:
    snapshot_id: int
    target: str
    episodes: tuple[EpisodeResult, ...]
    mean_return: float
    std_return: float
    mean_length: float
    error: str | None = None
    """why the snapshot could not be evaluated (then `episodes` is empty and the means are NaN); a
    NaN or infinite return of an evaluated snapshot is data, not an error"""
    node: str | None = None
    """where the job ran (``host/ray-node-id-prefix`` on Ray)"""
