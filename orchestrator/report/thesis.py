"""The thesis's two policy-buffer tables, as data.

- Table 5.3's layout: chosen iterations of one configuration × every target, mean ± std. The
  iterations are the user's, and/or the best one on a named validation target (a choice that does
  not look at the other targets, so it can be fair).
- Table 5.5's layout: per configuration, its best iterations on one target with their returns.

A cell's mean is the mean over seeds of each seed's mean return (the curves' line); its std is over
all episodes of all seeds, pooled (the thesis's ± std over 32 trajectories, with one seed).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from orchestrator import analysis as an
from orchestrator.errors import BadInputError
from orchestrator.report.data import Configuration, ReportData


@dataclass(frozen=True)
class Cell:
    """One snapshot iteration of one configuration on one target."""

    iteration: int
    mean: float
    std: float
    """population std over the episodes of every seed"""
    seeds: int


@dataclass(frozen=True)
class ChosenIterations:
    """Table 5.3: `cells[target]` holds one Cell per chosen iteration (None where it was not evaluated)."""

    config: Configuration
    iterations: tuple[int, ...]
    validation: str | None
    """the target the best iteration was chosen on, if one was"""
    cells: dict[str, tuple[Cell | None, ...]]


@dataclass(frozen=True)
class BestIterations:
    """Table 5.5: per configuration, its `top` best iterations on `target`, best first."""

    target: str
    top: int
    rows: tuple[tuple[Configuration, tuple[Cell, ...]], ...]


def cell(data: ReportData, cfg: Configuration, target: str, iteration: int) -> Cell | None:
    seeds = data.over_seeds.get((cfg.key, target))
    episodes = data.over_episodes.get((cfg.key, target))
    if seeds is None or episodes is None:
        return None
    i = int(np.searchsorted(seeds.iterations, iteration))
    if i >= len(seeds) or seeds.iterations[i] != iteration:
        return None
    std = an.value_at(episodes, iteration)
    return Cell(iteration, float(seeds.mean[i]), std[1] if std else float("nan"), int(seeds.n[i]))


def find_configuration(data: ReportData, label: str) -> Configuration:
    """The configuration labelled `label` (as the report's legends write it)."""
    for cfg in data.configs:
        if cfg.label == label:
            return cfg
    raise BadInputError(
        f"no configuration labelled {label!r}",
        hint="the report's labels are: " + "; ".join(repr(c.label) for c in data.configs),
    )


def _check_target(data: ReportData, target: str) -> None:
    if target not in data.targets:
        raise BadInputError(
            f"{target!r} is not an evaluated target", hint="targets: " + ", ".join(data.targets)
        )


def chosen_iterations(
    data: ReportData,
    *,
    config: str | None = None,
    iterations: Sequence[int] = (),
    validation: str | None = None,
) -> ChosenIterations:
    """Table 5.3 for the configuration labelled `config`: `iterations` plus, with `validation`, the
    best iteration on that target. Without `config`, the configuration whose best snapshot on
    `validation` is highest."""
    if validation is not None:
        _check_target(data, validation)
    if config is not None:
        cfg = find_configuration(data, config)
    elif validation is not None:
        ranked = [
            (bl.best_mean, -i, c)
            for i, c in enumerate(data.configs)
            if (curve := data.curve(c, validation)) is not None
            and (bl := an.best_and_last(curve)) is not None
        ]
        if not ranked:
            raise BadInputError(f"no configuration was evaluated on {validation!r}")
        cfg = max(ranked, key=lambda r: (r[0], r[1]))[2]
    else:
        raise BadInputError("choose the configuration or a validation target for the chosen-iterations table")
    chosen = list(dict.fromkeys(int(i) for i in iterations))
    if validation is not None:
        curve = data.curve(cfg, validation)
        bl = an.best_and_last(curve) if curve is not None else None
        if bl is None:
            raise BadInputError(f"{cfg.label!r} was not evaluated on {validation!r}")
        if bl.best_iteration not in chosen:
            chosen.append(bl.best_iteration)
    if not chosen:
        raise BadInputError("no iteration chosen", hint="name iterations, or a validation target")
    snapshots = {int(i) for t in data.targets if (c := data.curve(cfg, t)) is not None for i in c.iterations}
    missing = [i for i in chosen if i not in snapshots]
    if missing:
        raise BadInputError(
            f"{cfg.label!r} has no evaluated snapshot at iteration {', '.join(map(str, missing))}",
            hint=f"its snapshots: {', '.join(map(str, sorted(snapshots)))}",
        )
    chosen.sort()
    return ChosenIterations(
        config=cfg,
        iterations=tuple(chosen),
        validation=validation,
        cells={t: tuple(cell(data, cfg, t, i) for i in chosen) for t in data.targets},
    )


def best_iterations(data: ReportData, target: str, top: int = 3) -> BestIterations:
    """Table 5.5 on `target`: each configuration's `top` snapshots by mean return (the earliest first
    on ties), best first."""
    _check_target(data, target)
    if top < 1:
        raise BadInputError(f"top must be at least 1, got {top}")
    rows = []
    for cfg in data.configs:
        curve = data.curve(cfg, target)
        if curve is None or not len(curve):
            continue
        order = np.lexsort((curve.iterations, -np.nan_to_num(curve.mean, nan=-np.inf)))[:top]
        cells = tuple(
            c for i in order if (c := cell(data, cfg, target, int(curve.iterations[i]))) is not None
        )
        rows.append((cfg, cells))
    return BestIterations(target=target, top=top, rows=tuple(rows))
