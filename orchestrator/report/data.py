"""The report's data: an experiment's results reshaped into configurations and curves, the x-axis
values of every curve point, and the numbers several sections share (threshold areas, rank
correlations). No Plotly and no HTML here; every metric comes from `orchestrator.analysis`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from plotly.colors import qualitative

from db.results import EvaluationRow, ExperimentResults, TrainRow
from orchestrator import analysis as an
from orchestrator.errors import BadInputError, OrchError
from orchestrator.grid.labels import configuration_key, configuration_labels

ALL_TARGETS = "all targets"
X_AXES = ("iteration", "steps", "time")
"""what learning curves and buffer plots can have on their x-axis (`orch report --x`)"""


class NothingToReport(OrchError):
    """The experiment exists but has no evaluation to show yet."""


@dataclass(frozen=True)
class Configuration:
    key: str
    label: str
    color: str
    run_ids: tuple[int, ...]
    seeds: tuple[int, ...]


@dataclass
class ReportData:
    """The results reshaped for the figures: configurations, and per (configuration, target) curves."""

    results: ExperimentResults
    threshold: float | None
    reps: int
    configs: list[Configuration]
    targets: list[str]
    groups: dict[str, tuple[str, ...]]
    runs: dict[tuple[str, str], list[tuple[int, an.RunEvaluations]]] = field(default_factory=dict)
    """(config key, target) → [(seed, that run's evaluations)]"""
    over_seeds: dict[tuple[str, str], an.Curve] = field(default_factory=dict)
    over_episodes: dict[tuple[str, str], an.Curve] = field(default_factory=dict)
    by_target: dict[str, list[EvaluationRow]] = field(default_factory=dict)
    train_by_run: dict[tuple[int, str], list[TrainRow]] = field(default_factory=dict)
    """(run id, phase) → its train_metrics rows by iteration"""
    x: str = "iteration"
    """the x-axis of learning curves and buffer plots: one of X_AXES"""
    steps_at: dict[tuple[int, int], float] = field(default_factory=dict)
    """(run id, iteration) → env steps when that iteration ended"""
    seconds_at: dict[tuple[int, int], float] = field(default_factory=dict)
    """(run id, iteration) → training wall time (s) when that iteration ended"""

    @property
    def many_configs(self) -> bool:
        """Too many for a legend under each plot"""
        return len(self.configs) > 6

    @property
    def multi_seed(self) -> bool:
        return any(len(c.seeds) > 1 for c in self.configs)

    def curve(self, cfg: Configuration, target: str) -> an.Curve | None:
        return self.over_seeds.get((cfg.key, target))

    def config(self, key: str) -> Configuration:
        return next(c for c in self.configs if c.key == key)

    # --------------------------------------------------------------------------- the x-axis

    def x_values(self, run_ids: Sequence[int], iterations: np.ndarray) -> np.ndarray:
        """Where each iteration goes on the x-axis: itself, or the mean over `run_ids` of the env steps or
        training seconds at its end (nan where no run knows it; time is in `x_unit()`'s unit)."""
        iterations = np.asarray(iterations)
        if self.x == "iteration":
            return iterations.astype(np.float64)
        table, scale = (self.steps_at, 1.0) if self.x == "steps" else (self.seconds_at, self.x_unit()[1])
        out = np.full(len(iterations), np.nan)
        for i, it in enumerate(iterations.tolist()):
            known = [table[(r, it)] for r in run_ids if (r, it) in table]
            if known:
                out[i] = float(np.mean(known)) / scale
        return out

    def x_unit(self) -> tuple[str, float]:
        """(unit, seconds per unit) of the time axis: seconds, minutes or hours, by the longest run."""
        longest = max(self.seconds_at.values(), default=0.0)
        if longest >= 3 * 3600:
            return "h", 3600.0
        if longest >= 180:
            return "min", 60.0
        return "s", 1.0

    def x_title(self, what: str = "snapshot iteration") -> str:
        if self.x == "steps":
            return "env steps"
        if self.x == "time":
            return f"training wall time ({self.x_unit()[0]})"
        return what


def _steps_and_seconds(
    results: ExperimentResults,
) -> tuple[dict[tuple[int, int], float], dict[tuple[int, int], float]]:
    """Env steps and cumulative training seconds at the end of each (run, iteration).

    An iteration's seconds are its env steps over its steps/s (every phase of an RARL iteration
    records the iteration's steps/s; the iteration ends with its last phase's timesteps).
    """
    steps: dict[tuple[int, int], float] = {}
    rate: dict[tuple[int, int], float] = {}
    for tr in results.train:
        key = (tr.run_id, tr.iteration)
        steps[key] = max(steps.get(key, 0.0), float(tr.timesteps))
        sps = tr.values.get("steps_per_s")
        if sps:
            rate[key] = float(sps)
    for e in results.evaluations:
        steps[(e.run_id, e.iteration)] = float(e.timesteps)
    seconds: dict[tuple[int, int], float] = {}
    by_run: dict[int, list[int]] = {}
    for run_id, it in steps:
        by_run.setdefault(run_id, []).append(it)
    for run_id, its in by_run.items():
        elapsed, previous = 0.0, 0.0
        for it in sorted(its):
            s = steps[(run_id, it)]
            if (run_id, it) not in rate:
                break  # unknown speed: later times are unknown too
            elapsed += (s - previous) / rate[(run_id, it)]
            previous = s
            seconds[(run_id, it)] = elapsed
    return steps, seconds


def prepare(
    results: ExperimentResults,
    *,
    threshold: float | None = None,
    reps: int = 10_000,
    x: str = "iteration",
) -> ReportData:
    if x not in X_AXES:
        raise BadInputError(f"unknown x-axis {x!r}", hint=f"use one of: {', '.join(X_AXES)}")
    if not results.evaluations:
        raise NothingToReport(
            f"experiment {results.name!r} has no evaluations yet "
            f"({results.evaluations_done}/{results.evaluations_expected} done)",
            hint=f"`orch status {results.name}` shows its progress; report again once some are done",
        )
    by_key: dict[str, list[int]] = {}
    config_of: dict[int, str] = {}
    first_config: dict[str, dict[str, Any]] = {}
    experiment_of: dict[str, str] = {}
    seed_of = {r.id: r.seed for r in results.runs}
    several = len({r.experiment for r in results.runs}) > 1
    for r in results.runs:
        key = configuration_key(r.config)
        if several:  # the same configuration in two experiments is two configurations
            key = f"{r.experiment}\t{key}"
        by_key.setdefault(key, []).append(r.id)
        first_config.setdefault(key, r.config)
        experiment_of.setdefault(key, r.experiment)
        config_of[r.id] = key
    keys = list(by_key)
    if several:  # the experiment as one more axis, then in front: "EXP: ppo clip=0.01"
        labels = configuration_labels([{**first_config[k], "experiment": experiment_of[k]} for k in keys])
        labels = [
            f"{experiment_of[k]}: {label.replace(f' experiment={experiment_of[k]}', '')}"
            for k, label in zip(keys, labels, strict=True)
        ]
    else:
        labels = configuration_labels([first_config[k] for k in keys])
    palette = qualitative.Plotly if len(keys) <= 10 else qualitative.Dark24 + qualitative.Light24
    configs = [
        Configuration(
            key=k,
            label=label,
            color=palette[i % len(palette)],
            run_ids=tuple(by_key[k]),
            seeds=tuple(sorted(seed_of[r] for r in by_key[k])),
        )
        for i, (k, label) in enumerate(zip(keys, labels, strict=True))
    ]
    evaluated = {e.target for e in results.evaluations}
    targets = [t for t in results.targets if t in evaluated] + sorted(evaluated - set(results.targets))
    groups = {g: m for g, m in results.groups.items() if all(t in evaluated for t in m)}
    if len(targets) > 1 and tuple(targets) not in {tuple(m) for m in groups.values()}:
        groups[ALL_TARGETS] = tuple(targets)
    steps_at, seconds_at = _steps_and_seconds(results)
    data = ReportData(
        results=results,
        threshold=results.threshold if threshold is None else threshold,
        reps=reps,
        configs=configs,
        targets=targets,
        groups=groups,
        x=x,
        steps_at=steps_at,
        seconds_at=seconds_at,
    )
    rows: dict[tuple[int, str], list[EvaluationRow]] = {}
    for e in results.evaluations:
        rows.setdefault((e.run_id, e.target), []).append(e)
        data.by_target.setdefault(e.target, []).append(e)
    for tr in results.train:
        data.train_by_run.setdefault((tr.run_id, tr.phase), []).append(tr)
    for (run_id, target), evs in sorted(rows.items()):
        run = an.RunEvaluations.of(
            [e.iteration for e in evs],
            [e.mean_return for e in evs],
            [e.std_return for e in evs],
            [e.episodes for e in evs],
        )
        data.runs.setdefault((config_of[run_id], target), []).append((seed_of[run_id], run))
    for k, runs in data.runs.items():
        data.over_seeds[k] = an.curve_over_seeds([r for _, r in runs])
        data.over_episodes[k] = an.curve_over_episodes([r for _, r in runs])
    return data


# ------------------------------------------------------------------------- several experiments


def combine(experiments: Sequence[ExperimentResults]) -> ExperimentResults:
    """Several experiments of one source env as one: their runs side by side, each configuration
    labelled by its experiment (run ids are unique within a database, so they stay as they are).

    Targets are the union in first-seen order; a group that two experiments define differently is
    kept once per experiment ("EXP: group"). The threshold is the first one set.
    """
    if len(experiments) == 1:
        return experiments[0]
    sources = {e.source for e in experiments}
    if len(sources) > 1:
        raise BadInputError(
            "experiments of different source envs: "
            + ", ".join(f"{e.name} ({e.source})" for e in experiments),
            hint="report together only experiments trained on the same source env",
        )
    names = [e.name for e in experiments]
    if len(set(names)) < len(names):
        raise BadInputError("the same experiment named twice", hint="name each experiment once")
    targets: list[str] = []
    for e in experiments:
        targets += [t for t in e.targets if t not in targets]
    groups: dict[str, tuple[str, ...]] = {}
    for e in experiments:
        for g, members in e.groups.items():
            if groups.get(g, members) == members:
                groups[g] = members
            else:
                groups[f"{e.name}: {g}"] = members
    statuses = {e.status for e in experiments}
    episodes = {e.episodes_per_evaluation for e in experiments}
    return ExperimentResults(
        name=" + ".join(names),
        status=statuses.pop() if len(statuses) == 1 else "mixed",
        source=experiments[0].source,
        targets=tuple(targets),
        groups=groups,
        threshold=next((e.threshold for e in experiments if e.threshold is not None), None),
        runs=tuple(replace(r, experiment=r.experiment or e.name) for e in experiments for r in e.runs),
        evaluations=tuple(row for e in experiments for row in e.evaluations),
        train=tuple(row for e in experiments for row in e.train),
        evaluations_done=sum(e.evaluations_done for e in experiments),
        evaluations_expected=sum(e.evaluations_expected for e in experiments),
        episodes_per_evaluation=episodes.pop() if len(episodes) == 1 else None,
    )


def _area_scores(data: ReportData, cfg: Configuration, target: str, threshold: float) -> list[float]:
    """Threshold area of each seed's curve on `target`."""
    return [
        an.threshold_area(run.iterations, run.mean, threshold)
        for _, run in data.runs.get((cfg.key, target), [])
    ]


def threshold_areas(data: ReportData) -> dict[tuple[str, str], an.Interval]:
    """(config key, target or group) → IQM of the seeds' threshold areas with a stratified-bootstrap CI.

    For a group the tasks are its targets: runs are resampled within each target (rliable's strata).
    """
    assert data.threshold is not None
    out: dict[tuple[str, str], an.Interval] = {}
    for cfg in data.configs:
        per_target = {t: _area_scores(data, cfg, t, data.threshold) for t in data.targets}
        for t, scores in per_target.items():
            if scores:
                out[(cfg.key, t)] = an.iqm_interval([scores], reps=data.reps)
        for g, members in data.groups.items():
            tasks = [per_target[t] for t in members]
            if all(tasks):
                out[(cfg.key, g)] = an.iqm_interval(tasks, reps=data.reps)
    return out


def _source_of(data: ReportData) -> tuple[dict[tuple[int, int], float], str]:
    """Each snapshot's source return, and where it comes from."""
    source = data.results.source
    if source in data.targets:
        return (
            {(e.run_id, e.iteration): e.mean_return for e in data.by_target[source]},
            f"return on the source env ({source})",
        )
    return (
        {
            (e.run_id, e.iteration): e.train_return
            for e in data.results.evaluations
            if e.train_return is not None
        },
        f"training return (the source {source} is not an evaluated target)",
    )


def correlations(data: ReportData) -> tuple[list[str], dict[tuple[str, str], an.Correlation], str]:
    """Spearman ρ of source vs target return over snapshots: targets, {(config key, target): ρ}, x label.

    The key "" is over all snapshots of the experiment; a config key over that configuration's snapshots.
    """
    source, xlabel = _source_of(data)
    targets = [t for t in data.targets if t != data.results.source]
    config_of = {r: c.key for c in data.configs for r in c.run_ids}
    out: dict[tuple[str, str], an.Correlation] = {}
    for t in targets:
        pairs: dict[str, list[tuple[float, float]]] = {"": []}
        for e in data.by_target[t]:
            x = source.get((e.run_id, e.iteration))
            if x is not None:
                pairs[""].append((x, e.mean_return))
                pairs.setdefault(config_of[e.run_id], []).append((x, e.mean_return))
        for key, p in pairs.items():
            out[(key, t)] = an.rank_correlation([a for a, _ in p], [b for _, b in p])
    return targets, out, xlabel
