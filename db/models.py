"""The results database: typed SQLAlchemy 2.0 models. Table names are part of the public contract."""

from __future__ import annotations

import enum
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import (
    Boolean,
    CheckConstraint,
    DateTime,
    Enum,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    UniqueConstraint,
    Update,
    update,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

from db.roles import Role as Role

SCHEMA_VERSION = 2


def utcnow() -> datetime:
    return datetime.now(UTC).replace(tzinfo=None)


class ExperimentStatus(str, enum.Enum):
    PENDING = "pending"
    RUNNING = "running"
    FINISHED = "finished"
    FAILED = "failed"
    CANCELLED = "cancelled"


class RunStatus(str, enum.Enum):
    PENDING = "pending"
    RUNNING = "running"
    FINISHED = "finished"
    FAILED = "failed"
    CANCELLED = "cancelled"
    PRUNED = "pruned"
    """stopped early on request (a tuner's pruner), not to be resumed"""


class EvaluationStatus(str, enum.Enum):
    OK = "ok"
    NON_FINITE = "non_finite"
    """evaluated, but a return is NaN or infinite: mean_return (or std_return) is NULL"""
    FAILED = "failed"
    """not evaluated (its snapshot is corrupt or missing): no episodes, the means are NULL"""


def _enum(cls: type[enum.Enum], name: str) -> Enum:
    return Enum(
        cls,
        name=name,
        native_enum=False,
        validate_strings=True,
        values_callable=lambda e: [m.value for m in e],
        length=16,
    )


class Base(DeclarativeBase):
    pass


class SchemaInfo(Base):
    __tablename__ = "schema_info"
    version: Mapped[int] = mapped_column(Integer, primary_key=True)


class Experiment(Base):
    __tablename__ = "experiments"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(128), unique=True)
    spec_yaml: Mapped[str] = mapped_column(Text)
    source: Mapped[str] = mapped_column(String(256))
    evaluate_json: Mapped[str] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)
    status: Mapped[ExperimentStatus] = mapped_column(
        _enum(ExperimentStatus, "experiment_status"), default=ExperimentStatus.PENDING
    )
    provenance_json: Mapped[str | None] = mapped_column(Text, nullable=True)
    """what submitted it: orch version and git commit, Python/torch/mujoco/ray versions, host"""
    runs: Mapped[list[Run]] = relationship(back_populates="experiment")


class Run(Base):
    __tablename__ = "runs"
    __table_args__ = (UniqueConstraint("experiment_id", "key"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    experiment_id: Mapped[int] = mapped_column(ForeignKey("experiments.id", ondelete="CASCADE"))
    key: Mapped[str] = mapped_column(String(64))
    algorithm: Mapped[str] = mapped_column(String(32))
    clip: Mapped[float] = mapped_column(Float)
    seed: Mapped[int] = mapped_column(Integer)
    config_json: Mapped[str] = mapped_column(Text)
    status: Mapped[RunStatus] = mapped_column(_enum(RunStatus, "run_status"), default=RunStatus.PENDING)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    iterations_done: Mapped[int] = mapped_column(Integer, default=0)
    total_iterations: Mapped[int] = mapped_column(Integer)
    timesteps_done: Mapped[int] = mapped_column(Integer, default=0)
    total_timesteps: Mapped[int] = mapped_column(Integer)
    planned_snapshots: Mapped[int] = mapped_column(Integer, default=0)
    node: Mapped[str | None] = mapped_column(String(256), nullable=True)
    started_at: Mapped[datetime | None] = mapped_column(DateTime, nullable=True)
    finished_at: Mapped[datetime | None] = mapped_column(DateTime, nullable=True)
    stop_status: Mapped[RunStatus | None] = mapped_column(_enum(RunStatus, "run_stop_status"), nullable=True)
    """set by a stop request: the scheduler stops the run at its next tick and marks it so"""
    stop_reason: Mapped[str | None] = mapped_column(Text, nullable=True)
    init_snapshot_id: Mapped[int | None] = mapped_column(Integer, nullable=True)
    """the snapshot a fine-tuned run starts from (its grid's `init_from:`, resolved at submit); NULL:
    from scratch, or that snapshot's row was deleted (its object is kept: `init_uri`, `init_origin`).
    Every deletion of snapshots sets it NULL (`forget_starts`), so a later snapshot that reuses the id
    is never taken for it. Not a foreign key: runs and snapshots would name each other"""
    init_uri: Mapped[str | None] = mapped_column(Text, nullable=True)
    """that snapshot's object in the store, which the training job loads"""
    init_origin: Mapped[str | None] = mapped_column(Text, nullable=True)
    """where that snapshot comes from, in words: experiment, run, role, iteration and why that one"""
    experiment: Mapped[Experiment] = relationship(back_populates="runs")


def forget_starts(snapshot_ids: Any) -> Update:
    """The statement that sets NULL every run's `init_snapshot_id` among `snapshot_ids` (a list or a
    subquery): run it in the transaction that deletes those snapshots."""
    return update(Run).where(Run.init_snapshot_id.in_(snapshot_ids)).values(init_snapshot_id=None)


TRAIN_METRIC_COLUMNS = (
    "train_return",
    "train_length",
    "policy_loss",
    "value_loss",
    "entropy",
    "approx_kl",
    "clip_fraction",
    "clip",
    "lr",
    "steps_per_s",
)
"""the metrics with a column of their own in train_metrics; the rest go to extra_json"""


class TrainMetric(Base):
    """One row per training iteration (per phase for the RARL family)."""

    __tablename__ = "train_metrics"
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), primary_key=True)
    iteration: Mapped[int] = mapped_column(Integer, primary_key=True)
    phase: Mapped[Role] = mapped_column(_enum(Role, "train_phase"), primary_key=True)
    timesteps: Mapped[int] = mapped_column(Integer)
    train_return: Mapped[float | None] = mapped_column(Float, nullable=True)
    train_length: Mapped[float | None] = mapped_column(Float, nullable=True)
    policy_loss: Mapped[float | None] = mapped_column(Float, nullable=True)
    value_loss: Mapped[float | None] = mapped_column(Float, nullable=True)
    entropy: Mapped[float | None] = mapped_column(Float, nullable=True)
    approx_kl: Mapped[float | None] = mapped_column(Float, nullable=True)
    clip_fraction: Mapped[float | None] = mapped_column(Float, nullable=True)
    clip: Mapped[float | None] = mapped_column(Float, nullable=True)
    lr: Mapped[float | None] = mapped_column(Float, nullable=True)
    steps_per_s: Mapped[float | None] = mapped_column(Float, nullable=True)
    extra_json: Mapped[str | None] = mapped_column(Text, nullable=True)


class Snapshot(Base):
    __tablename__ = "snapshots"
    __table_args__ = (UniqueConstraint("run_id", "role", "iteration"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"))
    role: Mapped[Role] = mapped_column(_enum(Role, "snapshot_role"))
    iteration: Mapped[int] = mapped_column(Integer)
    timesteps: Mapped[int] = mapped_column(Integer)
    train_return: Mapped[float | None] = mapped_column(Float, nullable=True)
    uri: Mapped[str] = mapped_column(Text)
    sha256: Mapped[str] = mapped_column(String(64))
    bytes: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)


class TargetEnv(Base):
    __tablename__ = "target_envs"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(256), unique=True)
    base: Mapped[str] = mapped_column(String(64))
    params_json: Mapped[str] = mapped_column(Text)


class ExperimentTarget(Base):
    """Which target envs an experiment evaluates its snapshots on."""

    __tablename__ = "experiment_targets"
    experiment_id: Mapped[int] = mapped_column(
        ForeignKey("experiments.id", ondelete="CASCADE"), primary_key=True
    )
    target_env_id: Mapped[int] = mapped_column(ForeignKey("target_envs.id"), primary_key=True)
    """no ON DELETE rule (NO ACTION): a target env is never deleted while anything names it"""


PROTOCOL = "protocol"
"""evaluations.purpose of the experiment's own evaluations (its evaluate: section)"""
VALIDATION = "validation"
"""evaluations.purpose of `orch select`'s validation evaluations (a budget of their own)"""
HELDOUT = "heldout"
"""evaluations.purpose of held-out evaluations the protocol does not make (select's, a study's chosen)"""


class EvaluationRequest(Base):
    """A snapshot to evaluate on a target with a budget of its own (a tuner's validation, ...)."""

    __tablename__ = "evaluation_requests"
    __table_args__ = (
        UniqueConstraint(
            "experiment_id",
            "snapshot_id",
            "target_env_id",
            "purpose",
            "episodes",
            "steps_per_seed",
            "deterministic",
        ),
    )
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    experiment_id: Mapped[int] = mapped_column(ForeignKey("experiments.id", ondelete="CASCADE"))
    snapshot_id: Mapped[int] = mapped_column(ForeignKey("snapshots.id", ondelete="CASCADE"))
    target_env_id: Mapped[int] = mapped_column(ForeignKey("target_envs.id"))
    """no ON DELETE rule (NO ACTION): target envs are shared by experiments and never deleted"""
    episodes: Mapped[int] = mapped_column(Integer)
    steps_per_seed: Mapped[int] = mapped_column(Integer)
    deterministic: Mapped[bool] = mapped_column(Boolean)
    purpose: Mapped[str] = mapped_column(String(32))
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)


class Evaluation(Base):
    __tablename__ = "evaluations"
    __table_args__ = (UniqueConstraint("snapshot_id", "target_env_id", "purpose", "budget"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    snapshot_id: Mapped[int] = mapped_column(ForeignKey("snapshots.id", ondelete="CASCADE"))
    target_env_id: Mapped[int] = mapped_column(ForeignKey("target_envs.id"))
    """no ON DELETE rule (NO ACTION): target envs are shared by experiments and never deleted"""
    episodes: Mapped[int] = mapped_column(Integer)
    mean_return: Mapped[float | None] = mapped_column(Float, nullable=True)
    """NULL when it is not finite or the snapshot was not evaluated (see `status`)"""
    std_return: Mapped[float | None] = mapped_column(Float, nullable=True)
    mean_length: Mapped[float | None] = mapped_column(Float, nullable=True)
    status: Mapped[EvaluationStatus] = mapped_column(
        _enum(EvaluationStatus, "evaluation_status"), default=EvaluationStatus.OK
    )
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    """why the status is not ok: which returns are not finite, or why the snapshot was not evaluated"""
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)
    purpose: Mapped[str] = mapped_column(String(32), default=PROTOCOL, server_default=PROTOCOL)
    """"protocol" (the experiment's own evaluation) or the purpose of the request it answers"""
    budget: Mapped[str] = mapped_column(String(64), default="", server_default="")
    """empty for the experiment's protocol, else the request's e{episodes}-s{steps_per_seed}-det|sto"""
    request_id: Mapped[int | None] = mapped_column(
        ForeignKey("evaluation_requests.id", ondelete="SET NULL"), nullable=True
    )
    node: Mapped[str | None] = mapped_column(String(256), nullable=True)
    """where the evaluation job ran (workers.node.node_identity)"""


class Episode(Base):
    __tablename__ = "episodes"
    evaluation_id: Mapped[int] = mapped_column(
        ForeignKey("evaluations.id", ondelete="CASCADE"), primary_key=True
    )
    seed: Mapped[int] = mapped_column(Integer, primary_key=True)
    episode: Mapped[int] = mapped_column(Integer, primary_key=True)
    return_: Mapped[float | None] = mapped_column("return", Float, nullable=True)
    """NULL when the return is NaN or infinite"""
    length: Mapped[int] = mapped_column(Integer)
    complete: Mapped[bool] = mapped_column(Boolean, default=True)


class ExperimentLease(Base):
    """Which scheduler owns an experiment (db.lease): one row per experiment, taken atomically.

    `token` goes up by one at every take-over: a scheduler's writes first check it (fencing).
    """

    __tablename__ = "experiment_leases"
    experiment_id: Mapped[int] = mapped_column(
        ForeignKey("experiments.id", ondelete="CASCADE"), primary_key=True
    )
    token: Mapped[int] = mapped_column(Integer)
    host: Mapped[str] = mapped_column(String(256))
    pid: Mapped[int] = mapped_column(Integer)
    process_start: Mapped[str | None] = mapped_column(String(32), nullable=True)
    """the holder's start time on its host (from /proc): with the pid, it names the process"""
    renewed_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)
    released_at: Mapped[datetime | None] = mapped_column(DateTime, nullable=True)


class SchedulerProcess(Base):
    """A scheduler's heartbeat: `orch status` uses it to tell whether work is going on."""

    __tablename__ = "schedulers"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    experiment_id: Mapped[int] = mapped_column(ForeignKey("experiments.id", ondelete="CASCADE"))
    host: Mapped[str] = mapped_column(String(256))
    pid: Mapped[int] = mapped_column(Integer)
    process_start: Mapped[str | None] = mapped_column(String(32), nullable=True)
    log_path: Mapped[str | None] = mapped_column(Text, nullable=True)
    started_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)
    heartbeat_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)
    stopped_at: Mapped[datetime | None] = mapped_column(DateTime, nullable=True)
    __table_args__ = (CheckConstraint("pid > 0"),)


class Tag(Base):
    """A label on an experiment, or on one of its snapshots (snapshot_id set)."""

    __tablename__ = "tags"
    __table_args__ = (UniqueConstraint("experiment_id", "snapshot_id", "name"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    experiment_id: Mapped[int] = mapped_column(ForeignKey("experiments.id", ondelete="CASCADE"))
    snapshot_id: Mapped[int | None] = mapped_column(
        ForeignKey("snapshots.id", ondelete="CASCADE"), nullable=True
    )
    name: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)


class Note(Base):
    """Free text on an experiment, or on one of its snapshots (snapshot_id set); kept in order."""

    __tablename__ = "notes"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    experiment_id: Mapped[int] = mapped_column(ForeignKey("experiments.id", ondelete="CASCADE"))
    snapshot_id: Mapped[int | None] = mapped_column(
        ForeignKey("snapshots.id", ondelete="CASCADE"), nullable=True
    )
    text: Mapped[str] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)


Index("ix_tags_experiment", Tag.experiment_id)
Index("ix_notes_experiment", Note.experiment_id)


class TuningStudy(Base):
    """An experiment whose runs are the trials of an Optuna study (kept in Optuna's own tables)."""

    __tablename__ = "tuning_studies"
    experiment_id: Mapped[int] = mapped_column(
        ForeignKey("experiments.id", ondelete="CASCADE"), primary_key=True
    )
    study_name: Mapped[str] = mapped_column(String(128), unique=True)
    spec_yaml: Mapped[str] = mapped_column(Text)
    """the tune file"""
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)
    finished_at: Mapped[datetime | None] = mapped_column(DateTime, nullable=True)
    chosen_run_id: Mapped[int | None] = mapped_column(
        ForeignKey("runs.id", ondelete="SET NULL"), nullable=True
    )
    chosen_iteration: Mapped[int | None] = mapped_column(Integer, nullable=True)
    """the chosen configuration's run and its snapshot chosen on validation"""


class TuningTrial(Base):
    """Which run trains a trial (two trials that sample the same configuration share its run)."""

    __tablename__ = "tuning_trials"
    experiment_id: Mapped[int] = mapped_column(
        ForeignKey("experiments.id", ondelete="CASCADE"), primary_key=True
    )
    trial_number: Mapped[int] = mapped_column(Integer, primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"))


Index("ix_runs_experiment_status", Run.experiment_id, Run.status)
Index("ix_snapshots_run", Snapshot.run_id)
Index("ix_evaluations_target", Evaluation.target_env_id)
Index("ix_evaluation_requests_experiment", EvaluationRequest.experiment_id, EvaluationRequest.id)
Index("ix_evaluations_request", Evaluation.request_id)

BUFFER_RESULTS_VIEW = """
CREATE VIEW IF NOT EXISTS buffer_results AS
SELECT e.name AS experiment, r.id AS run_id, r.algorithm AS algorithm, r.clip AS clip, r.seed AS seed,
       s.role AS role, s.iteration AS iteration, s.timesteps AS timesteps, t.name AS target,
       v.episodes AS episodes, v.mean_return AS mean_return, v.std_return AS std_return,
       s.id AS snapshot_id, r.key AS run_key, v.mean_length AS mean_length, v.status AS status
FROM evaluations v
JOIN snapshots s ON s.id = v.snapshot_id
JOIN runs r ON r.id = s.run_id
JOIN experiments e ON e.id = r.experiment_id
JOIN target_envs t ON t.id = v.target_env_id
WHERE v.purpose = 'protocol'
"""
"""the experiment's own evaluations (its evaluate: protocol)"""

VALIDATION_RESULTS_VIEW = """
CREATE VIEW IF NOT EXISTS validation_results AS
SELECT e.name AS experiment, r.id AS run_id, r.algorithm AS algorithm, r.clip AS clip, r.seed AS seed,
       s.role AS role, s.iteration AS iteration, s.timesteps AS timesteps, t.name AS target,
       v.purpose AS purpose, q.episodes AS budget_episodes, q.steps_per_seed AS steps_per_seed,
       q.deterministic AS deterministic, v.episodes AS episodes, v.mean_return AS mean_return,
       v.std_return AS std_return, s.id AS snapshot_id, r.key AS run_key, v.mean_length AS mean_length,
       v.request_id AS request_id, v.status AS status
FROM evaluations v
JOIN evaluation_requests q ON q.id = v.request_id
JOIN snapshots s ON s.id = v.snapshot_id
JOIN runs r ON r.id = s.run_id
JOIN experiments e ON e.id = r.experiment_id
JOIN target_envs t ON t.id = v.target_env_id
WHERE v.purpose <> 'protocol'
"""
"""evaluations asked for with a budget of their own (evaluation_requests): validation and the like"""

VIEWS = (BUFFER_RESULTS_VIEW, VALIDATION_RESULTS_VIEW)
