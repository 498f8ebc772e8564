"""The scheduler: keeps training and evaluation jobs in flight and is the only database writer.

Its parts, one job each:

- `loop`: the event loop (`Scheduler`), which starts jobs, waits for results and hands them on;
- `backend`: where jobs run, the `Backend` protocol and `RayBackend` (local Ray or a cluster);
  `inprocess.InProcessBackend` runs them in this process, for tests;
- `recorder`: `Recorder`, the only code that writes the database;
- `slots`: how many jobs to start, as a pure function;
- `daemon`: the detached scheduler process and its log file.
"""

from orchestrator.scheduler.backend import Backend, Future, RayBackend, TrainerHandle
from orchestrator.scheduler.daemon import log_file_for, main, spawn_detached
from orchestrator.scheduler.loop import (
    HEARTBEAT_EVERY_S,
    MAX_ATTEMPTS,
    Display,
    EvalJob,
    LogDisplay,
    Queue,
    Scheduler,
    TrainingJob,
)
from orchestrator.scheduler.recorder import Recorder
from orchestrator.scheduler.slots import SlotLimits, SlotPlan, plan_slots, slot_limits

__all__ = [
    "HEARTBEAT_EVERY_S",
    "MAX_ATTEMPTS",
    "Backend",
    "Display",
    "EvalJob",
    "Future",
    "LogDisplay",
    "Queue",
    "RayBackend",
    "Recorder",
    "Scheduler",
    "SlotLimits",
    "SlotPlan",
    "TrainerHandle",
    "TrainingJob",
    "log_file_for",
    "main",
    "plan_slots",
    "slot_limits",
    "spawn_detached",
]
