"""What the recorder hands the event loop: frozen records read from the database."""

from __future__ import annotations

from dataclasses import dataclass

from db.models import RunStatus
from db.queries import PendingEvaluation, RequestedEvaluation
from orchestrator.grid.spec import EvaluateSpec
from orchestrator.scheduler.hooks import EvaluationRecord


@dataclass(frozen=True)
class LoadedExperiment:
    """What a scheduler starts from."""

    experiment_id: int
    evaluate: EvaluateSpec
    cancelled: bool
    pending_runs: tuple[int, ...]
    labels: dict[int, str]
    targets: tuple[tuple[int, str], ...]
    """(target_env_id, name) of the experiment's own targets"""
    pending_evaluations: tuple[PendingEvaluation, ...]
    """(snapshot_id, uri, target_env_id, target_name) not yet evaluated"""
    pending_requests: tuple[RequestedEvaluation, ...] = ()
    last_run_id: int = 0
    """the highest run id of the experiment: runs added later have higher ones"""
    last_request_id: int = 0


@dataclass(frozen=True)
class RunStart:
    """A run about to be (re)started from its last protagonist snapshot."""

    run_id: int
    config: dict[str, object]
    resume_uri: str | None
    resumed_at: int
    total_iterations: int
    fallback_label: str
    skipped: tuple[str, ...] = ()
    """why each newer protagonist snapshot was passed over (it does not verify), newest first"""
    dropped_snapshots: frozenset[int] = frozenset()
    """snapshot rows removed with them (both roles, their evaluations too): training writes them again"""
    init_uri: str | None = None
    """a fine-tuned run with no snapshot of its own yet: the snapshot it starts from"""
    fresh_optimizer: bool = True


@dataclass(frozen=True)
class RecordedEvaluations:
    written: int
    """evaluations recorded (whatever their status)"""
    failed: int
    """of which failed, of the experiment's own protocol: the snapshot could not be loaded"""
    faults: tuple[str, ...]
    """one line per evaluation that is not ok: the snapshot and why"""
    records: tuple[EvaluationRecord, ...] = ()
    """the evaluations recorded, as hooks see them"""
    failed_requested: int = 0
    """of which failed, asked for with a budget of their own (`orch select`, a tuner): their asker
    reports them, and they leave the experiment's status alone"""


@dataclass(frozen=True)
class StopRequest:
    run_id: int
    status: RunStatus
    reason: str | None


@dataclass(frozen=True)
class EvalCounts:
    done: int
    expected: int
