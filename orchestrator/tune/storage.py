"""Optuna's storage in the experiment database: opening it, and deleting a study's rows with its
experiment. Apart from `orchestrator.tune.tuner` so that deleting an experiment needs nothing of the tuner."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

OPTUNA_WRITES = (
    "create_new_study",
    "delete_study",
    "set_study_user_attr",
    "set_study_system_attr",
    "create_new_trial",
    "set_trial_param",
    "set_trial_state_values",
    "set_trial_intermediate_value",
    "set_trial_user_attr",
    "set_trial_system_attr",
    "record_heartbeat",
    "_create_new_trial",
    "_set_trial_param",
)
"""every method by which Optuna's RDB storage writes (the last two: what Optuna's cache in front of it
calls instead of the public ones)"""


@functools.cache  # its verbosity is set once: setting it clears the logging module's caches
def import_optuna() -> Any:
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return optuna


def storage_for(db_url: str) -> Any:
    """Optuna's RDB storage on the experiment database (its tables sit beside ours)."""
    optuna = import_optuna()
    kwargs: dict[str, Any] = {}
    if db_url.startswith("sqlite"):
        kwargs = {"connect_args": {"timeout": 30}}
    return optuna.storages.RDBStorage(db_url, engine_kwargs=kwargs)


def fenced_storage_for(db_url: str, guard: Callable[[], None] | None = None) -> Any:
    """`storage_for(db_url)` whose every write first calls `storage.guard()` when it is set: the
    tuner sets it to its scheduler's lease check (`db.writes.confirm`), so that a tuner whose
    scheduler lost the lease writes nothing to the study. Optuna commits through its own connection,
    so the check is a transaction of its own just before each write, not part of it."""
    cls = _fenced_storage_class()
    kwargs: dict[str, Any] = {}
    if db_url.startswith("sqlite"):
        kwargs = {"connect_args": {"timeout": 30}}
    storage = cls(db_url, engine_kwargs=kwargs)
    storage.guard = guard
    return storage


@functools.cache
def _fenced_storage_class() -> type:
    base = import_optuna().storages.RDBStorage

    def guarded(name: str) -> Callable[..., Any]:
        method = getattr(base, name)

        @functools.wraps(method)
        def write(self: Any, *args: Any, **kwargs: Any) -> Any:
            if self.guard is not None:
                self.guard()
            return method(self, *args, **kwargs)

        return write

    return type("FencedRDBStorage", (base,), {"guard": None, **{n: guarded(n) for n in OPTUNA_WRITES}})


def delete_optuna_study(db_url: str, name: str) -> None:
    """Delete Optuna's rows of study `name` (nothing if there are none)."""
    optuna = import_optuna()
    try:
        optuna.delete_study(study_name=name, storage=storage_for(db_url))
    except KeyError:  # no such study
        pass
