"""orch from Python: what the `orch` command does, for a notebook or a script.

    import orch

    orch.submit("configs/quickstart.yaml", wait=True)   # or a dict: what the grid file would hold
    orch.status("quickstart")["status"]                 # 'finished'
    df = orch.buffer_results("quickstart")              # a pandas DataFrame, one row per evaluation
    df.groupby(["clip", "target"]).mean_return.max()

Every function works on the project the CLI finds (the nearest `orch.db` from the working directory
up, or `$ORCH_DB_URL`); `db=` and `store=` point elsewhere, as `--db` and `--store` do. The functions
call what the CLI's commands call and return what those print (`status` returns the documents of
`orch status --json`, `plan_submit` those of `orch submit --dry-run --json`, ...). Bad input raises
`orch.SpecError` (a grid or tune file) or `orch.BadInputError` (an unknown experiment, a write in
`sql`, ...), both `orch.OrchError`s with the CLI's one-line message and hint.

Importing orch registers the target suite with Gymnasium: `gymnasium.make("orch/Hopper-v5",
torso_mass=6)` after `import orch`, or `gymnasium.make("orch:orch/Hopper-v5", torso_mass=6)`, which
has Gymnasium import orch itself.
"""

from __future__ import annotations

from orch._api import (
    Resumed,
    Selection,
    Submission,
    buffer_results,
    cancel,
    metrics,
    plan_submit,
    plan_tune,
    resume,
    runs,
    select,
    sql,
    status,
    study,
    submit,
    tune,
    validation_results,
    wait,
)
from orchestrator.errors import BadInputError, OrchError, SpecError
from workers.envs import gym_ids as _gym_ids  # noqa: F401 (registers orch/Hopper-v5 and orch/Humanoid-v5)

__all__ = [
    "BadInputError",
    "OrchError",
    "Resumed",
    "Selection",
    "SpecError",
    "Submission",
    "buffer_results",
    "cancel",
    "metrics",
    "plan_submit",
    "plan_tune",
    "resume",
    "runs",
    "select",
    "sql",
    "status",
    "study",
    "submit",
    "tune",
    "validation_results",
    "wait",
]
