"""The grid file's keys beyond `train:` (evaluate), the limits on a grid's size, and the docs tables.

`train:` keys are declared once, in `workers.config.TrainConfig`; `key_tables()` renders them, the
evaluate keys and the env parameters as the Markdown tables the README shows (a test checks the two
agree; `python -m orchestrator.grid.keys` prints them).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from orchestrator.errors import SpecError
from workers import strict_yaml
from workers.config import KeySpec, Range, format_bound, grid_keys
from workers.envs.params import PARAMS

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

    @classmethod
    def none(cls) -> GridLimits:
        """No limit: for re-reading a file whose experiment is already recorded."""
        return cls(runs=2**63, train_steps=2**63, eval_steps=2**63)

    def refuse(self, path: str, key: str | None, what: str, value: int, name: str) -> None:
        limit = getattr(self, name)
        if value > limit:
            raise SpecError(
                path,
                key,
                f"{what} {value:,} is more than the limit of {limit:,}",
                hint=f"make the grid smaller, or raise the limit with {LIMIT_ENV[name]}={value}",
            )


def _cell(text: object) -> str:
    return str(text).replace("|", "\\|")


def _default(value: object) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, int | float):
        return format_bound(value)
    return str(value)


def _param_default(value: object) -> str:
    return f"{value:.5g}" if isinstance(value, float) else _default(value)


def _rows(header: tuple[str, ...], rows: Sequence[tuple[object, ...]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines.extend("| " + " | ".join(_cell(c) for c in row) + " |" for row in rows)
    return lines


def _key_rows(keys: Mapping[str, KeySpec]) -> list[tuple[object, ...]]:
    rows: list[tuple[object, ...]] = []
    for k in keys.values():
        valid = {"list": "list", "mapping": "mapping", "bool": "true | false"}.get(k.type) or k.range.text
        rows.append((f"`{k.name}`", _default(k.default), valid, k.doc, k.range.why))
    return rows


def key_tables() -> str:
    """The README's tables of grid keys, evaluate keys, env parameters and limits (Markdown)."""
    header = ("key", "default", "valid", "meaning", "why these bounds")
    params = [
        (base, f"`{p.name}`", p.unit or "-", _param_default(p.default), p.valid_range, p.doc, p.why)
        for base, specs in PARAMS.items()
        for p in specs
    ]
    limits = GridLimits()
    limit_rows = [
        ("runs", format_bound(limits.runs), f"`{LIMIT_ENV['runs']}`"),
        ("training env steps, all runs", format_bound(limits.train_steps), f"`{LIMIT_ENV['train_steps']}`"),
        (
            "evaluation env steps, all evaluations",
            format_bound(limits.eval_steps),
            f"`{LIMIT_ENV['eval_steps']}`",
        ),
    ]
    lines = [
        "`train:` (and each of `variants:`) takes these keys; a list is an axis of the grid.",
        "",
        *_rows(header, _key_rows(grid_keys())),
        "",
        "Across keys: `batch_size` <= `horizon`; `num_envs` x `horizon` <= 2^20 samples per iteration;",
        "at most 10^6 iterations per run.",
        "",
        "`evaluate:` takes these keys.",
        "",
        *_rows(header, _key_rows(EVALUATE_KEYS)),
        "",
        "Env parameters (target names `base?key=value`, and `{env: base, key: value-or-list}` entries).",
        "",
        *_rows(("env", "parameter", "unit", "default", "valid", "meaning", "why these bounds"), params),
        "",
        "Limits on one grid (exceeded: exit 2 naming the variable that raises it).",
        "",
        *_rows(("limit", "default", "raise with"), limit_rows),
    ]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(key_tables(), end="")
