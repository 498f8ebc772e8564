"""Which hooks an experiment's scheduler runs with: the one place a hook is registered.

The detached (`python -m orchestrator.scheduler`) and the attached (`--wait`) scheduler both ask
`hooks_for`; every `Scheduler` adds `standard_hooks` itself, whoever starts it. A module that provides
a hook imports `orchestrator.scheduler.hooks` only (never the loop, the daemon or this module), so
registering it here makes no import cycle.
"""

from __future__ import annotations

from db.session import Database
from orchestrator.scheduler.hooks import SchedulerHook
from orchestrator.settings import Settings


def hooks_for(db: Database, experiment_name: str) -> list[SchedulerHook]:
    """The hooks for this experiment's scheduler: a study's tuner (orchestrator.tune.tuner)."""
    from orchestrator.tune.tuner import tuner_for

    return [hook for hook in (tuner_for(db, experiment_name),) if hook is not None]


def standard_hooks(settings: Settings, experiment_name: str) -> list[SchedulerHook]:
    """The hooks of every scheduler: the TensorBoard event files (orchestrator.scheduler.tensorboard)
    under `<log dir>/tb/<experiment>`, unless ORCH_TENSORBOARD=0 turned them off."""
    from orchestrator.scheduler.tensorboard import TensorBoardHook

    if settings.tensorboard_dir is None:
        return []
    return [TensorBoardHook(settings.tensorboard_dir / experiment_name)]
