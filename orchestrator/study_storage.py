"""Optuna's storage in the experiment database: opening it, and deleting a study's rows with its
experiment. Apart from `orchestrator.tuning` so that deleting an experiment needs nothing of the tuner."""

from __future__ import annotations

import functools
from typing import Any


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


def delete_optuna_study(db_url: str, name: str) -> None:
    """Delete Optuna's rows of study `name` (nothing if there are none)."""
    optuna = import_optuna()
    try:
        optuna.delete_study(study_name=name, storage=storage_for(db_url))
    except KeyError:  # no such study
        pass
