"""The grid file's keys beyond `train:` (evaluate), the limits on a grid's size, and the docs tables.

`train:` keys are declared once, in `workers.config.TrainConfig`; `key_tables()` renders them, the
evaluate keys and the env parameters as the Markdown tables the README shows (a test checks the two
agree; `python -m orchestrator.grid_keys` prints them).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass

from orchestrator.errors import SpecError
from workers import strict_yaml
from workers.config import KeySpec, Range

EVALUATE_KEYS: dict[str, KeySpec] = {
    k.name: k
    for k in (
        KeySpec(
            "episodes",
            "int",
            32,
            "evaluation seeds 0..episodes-1, one episode stream per seed",
            Range("int", 1, 10_000, why="each seed is an env of its own in every evaluation job"),
        ),
        KeySpec(
            "steps_per_seed",
            "int",
            2048,
            "each seed's step budget; episodes inside it end at the env's time limit",
            Range("int", 1, 1_000_000, why="a thousand episodes of the 1000-step time limit per seed"),
        ),
        KeySpec("deterministic", "bool", True, "the policy's mean action (else a sample)", Range("choice")),
        KeySpec(
            "targets", "list", None, "target envs, entries or {set: NAME} (default: the source)", Range("str")
        ),
        KeySpec("groups", "mapping", None, "named groups of targets, for the report", Range("str")),
        KeySpec(
            "threshold",
            "float",
            None,
            "return that counts as solved, for threshold areas (null: none)",
            Range("float", -1e6, 1e6, optional=True, why="v5 returns over 1000 steps are within ±10^5"),
        ),
        KeySpec(
            "batch",
            "int",
            8,
            "snapshots evaluated together in one job",
            Range("int", 1, 1024, why="a job holds every snapshot's envs of a batch in memory"),
        ),
    )
}


LIMIT_ENV = {
    "runs": "ORCH_MAX_RUNS",
    "train_steps": "ORCH_MAX_TRAIN_STEPS",
    "eval_steps": "ORCH_MAX_EVAL_STEPS",
}
"""the environment variable that raises each limit of `GridLimits`"""


@dataclass(frozen=True)
class GridLimits:
    """What one grid may cost; each limit is raised with its environment variable."""

    runs: int = 100_000
    train_steps: int = 10**10
    """env steps of training, all runs together: about a core-year at the measured speed"""
    eval_steps: int = 10**10
    """env steps of evaluation, all snapshots x targets x episodes together"""

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None) -> GridLimits:
        """The defaults, overridden by ORCH_MAX_RUNS, ORCH_MAX_TRAIN_STEPS, ORCH_MAX_EVAL_STEPS."""
        environ = os.environ if environ is None else environ
        values: dict[str, int] = {}
        for name, var in LIMIT_ENV.items():
            text = environ.get(var)
            if text is None:
                continue
            try:
                values[name] = int(float(text))
            except (ValueError, OverflowError):
                raise SpecError(var, None, f"must be a number (got {strict_yaml.shorten(text)})") from None
        return cls(**values)

    def refuse(self, path: str, key: str | None, what: str, value: int, name: str) -> None:
        limit = getattr(self, name)
        if value > limit:
            raise SpecError(
                path,
                key,
                f"{what} {value:,} is more than the limit of {limit:,}",
                hint=f"make the grid smaller, or raise the limit with {LIMIT_ENV[name]}={value}",
            )
