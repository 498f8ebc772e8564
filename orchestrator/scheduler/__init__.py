"""The scheduler: keeps training and evaluation jobs in flight and writes what they return, under
the experiment's lease.

Its parts, one job each:

- `loop`: the event loop (`Scheduler`), which starts jobs, waits for results and hands them on; its
  state is in parts: `inflight` (the jobs running and the work waiting), `experiment_state` (the
  experiment as loaded), `polling` (when it looks at the database again) and `tally` (the
  evaluations counted); `failures` says what a failed job's error means;
- `backend`: where jobs run, the `Backend` protocol and `RayBackend` (local Ray or a cluster), and
  `LivenessWatch`, which stops the scheduler (`BackendDeadError`) once the backend stops answering;
  `inprocess.InProcessBackend` runs them in this process, for tests;
- `recorder`: `Recorder`, which writes every result and every hook's rows, each transaction fenced
  by the lease (`db.writes.fenced`; the other writes, the CLI's, are listed in `db.writes`);
- `slots`: how many jobs to start, as a pure function;
- `evalqueue`: snapshots waiting for evaluation, per target and budget;
- `hooks`: code the scheduler calls in its process (`SchedulerHook`, called through `HookCalls`), and
  what it may ask of it (`SchedulerControl`, carried out by `control`); `registry.hooks_for` says
  which hooks an experiment runs with;
- `daemon`: the detached scheduler process and its log file;
- `cluster`: the scheduler as a Ray job on a cluster (`orch submit/resume --address`).

Runs and evaluations are added to an experiment, and runs stopped, from anywhere with
`orchestrator.grid.additions.add_runs`, `request_evaluations` and `request_stop`; a running scheduler picks
them up within a heartbeat.
"""

# The names below are loaded on first use, so that importing one part (`orchestrator.scheduler.hooks`,
# say) does not import the others.
_EXPORTS = {
    "Backend": "backend",
    "BackendDeadError": "backend",
    "LivenessWatch": "backend",
    "RayJob": "cluster",
    "Future": "backend",
    "RayBackend": "backend",
    "TrainerHandle": "backend",
    "log_file_for": "daemon",
    "main": "daemon",
    "spawn_detached": "daemon",
    "Display": "display",
    "LogDisplay": "display",
    "Queue": "evalqueue",
    "BaseHook": "hooks",
    "EvaluationRecord": "hooks",
    "SchedulerControl": "hooks",
    "SchedulerHook": "hooks",
    "EvalJob": "inflight",
    "TrainingJob": "inflight",
    "MAX_ATTEMPTS": "loop",
    "Scheduler": "loop",
    "HEARTBEAT_EVERY_S": "polling",
    "Recorder": "recorder",
    "hooks_for": "registry",
    "SlotLimits": "slots",
    "SlotPlan": "slots",
    "plan_slots": "slots",
    "slot_limits": "slots",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> object:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(f"{__name__}.{module}"), name)
