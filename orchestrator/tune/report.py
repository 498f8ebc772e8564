"""The report's tuning section: a study's trials over time, parameter importances, validation against
held-out return per trial (with the rank correlation), and the chosen configuration and snapshot."""

from __future__ import annotations

import html
import math
import warnings
from dataclasses import dataclass
from datetime import datetime
from typing import Any, cast

import plotly.colors
import plotly.graph_objects as go
from sqlalchemy import select

from db.models import HELDOUT, Experiment, TuningStudy, TuningTrial
from db.selection import run_snapshot_returns
from db.session import Database
from orchestrator.analysis import Correlation, rank_correlation
from orchestrator.grid.keys import GridLimits
from orchestrator.tune.spec import param_label, parse_tune
from orchestrator.tune.status import chosen_snapshots

TEMPLATE = "plotly_white"
STATE_COLORS = {"COMPLETE": "#2c6fbb", "PRUNED": "#e08a00", "FAIL": "#b22", "RUNNING": "#999"}


@dataclass(frozen=True)
class TrialRow:
    number: int
    state: str
    """COMPLETE, PRUNED, FAIL or RUNNING"""
    params: dict[str, Any]
    value: float | None
    best_iteration: int | None
    run_id: int | None
    started: datetime | None
    completed: datetime | None
    intermediate: dict[int, float]
    """validation return by snapshot iteration"""
    heldout: float | None
    """mean return over the held-out targets of the trial's chosen snapshot, where evaluated"""


@dataclass(frozen=True)
class StudyData:
    name: str
    validation: tuple[str, ...]
    targets: tuple[str, ...]
    trials: tuple[TrialRow, ...]
    importances: dict[str, float]
    """parameter -> importance (Optuna's PED-ANOVA), empty with fewer than two varied complete trials"""
    chosen_run_id: int | None
    chosen_iteration: int | None
    chosen_returns: dict[str, dict[str, float]]
    """"chosen" / "last" / "source-best" -> held-out target -> mean return"""

    @property
    def best(self) -> TrialRow | None:
        complete = [t for t in self.trials if t.state == "COMPLETE" and t.value is not None]
        return max(complete, key=lambda t: (t.value, -t.number)) if complete else None

    def correlation(self) -> Correlation:
        """Spearman's ρ of the trials' validation objective and their chosen snapshot's held-out return."""
        pairs = [(t.value, t.heldout) for t in self.trials if t.value is not None and t.heldout is not None]
        return rank_correlation([p[0] for p in pairs], [p[1] for p in pairs])


def study_data(db: Database, experiment: str) -> StudyData | None:
    """The study of a tuning experiment, None for an experiment that is not one."""
    with db.session() as s:
        row = s.execute(
            select(TuningStudy, Experiment.id)
            .join(Experiment, Experiment.id == TuningStudy.experiment_id)
            .where(Experiment.name == experiment)
        ).first()
        if row is None:
            return None
        study_row = row[0]
        mapping = dict(
            s.execute(
                select(TuningTrial.trial_number, TuningTrial.run_id).where(
                    TuningTrial.experiment_id == row[1]
                )
            ).all()
        )
    spec = parse_tune(study_row.spec_yaml, f"<study {experiment}>", limits=GridLimits.none())
    from orchestrator.tune.storage import import_optuna, storage_for

    optuna = import_optuna()
    study = optuna.load_study(study_name=spec.name, storage=storage_for(db.url))
    frozen = [t for t in study.get_trials(deepcopy=False) if t.state.name != "WAITING"]
    with db.session() as s:
        returns = run_snapshot_returns(s, sorted(set(mapping.values())), spec.targets, purpose=HELDOUT)

    def heldout(run_id: int | None, iteration: int | None) -> float | None:
        for x in returns.get(run_id or -1, []):
            if x.iteration == iteration and all(t in x.returns for t in spec.targets):
                return sum(x.returns[t] for t in spec.targets) / len(spec.targets)
        return None

    trials = tuple(
        TrialRow(
            number=t.number,
            state=t.state.name,
            params=dict(t.params),
            value=None if t.value is None else float(t.value),
            best_iteration=t.user_attrs.get("best_iteration"),
            run_id=mapping.get(t.number),
            started=t.datetime_start,
            completed=t.datetime_complete,
            intermediate={int(k): float(v) for k, v in t.intermediate_values.items()},
            heldout=heldout(mapping.get(t.number), t.user_attrs.get("best_iteration")),
        )
        for t in frozen
    )
    importances: dict[str, float] = {}
    complete = [t for t in frozen if t.state.name == "COMPLETE"]
    if len(complete) >= 2 and any(
        len({str(t.params.get(p.name)) for t in complete}) > 1 for p in spec.search
    ):
        try:
            with warnings.catch_warnings():  # "quantiles select the same trials": the caveat says so
                warnings.simplefilter("ignore", UserWarning)
                importances = dict(
                    optuna.importance.get_param_importances(
                        study, evaluator=optuna.importance.PedAnovaImportanceEvaluator()
                    )
                )
        except (RuntimeError, ValueError):  # e.g. every complete trial with the same values
            importances = {}
    chosen: dict[str, dict[str, float]] = {}
    picks = chosen_snapshots(returns.get(study_row.chosen_run_id or -1, []), study_row.chosen_iteration)
    for label, x in picks.items():
        if x.returns:
            chosen[label] = {**dict(x.returns), "iteration": float(x.iteration)}
    return StudyData(
        name=spec.name,
        validation=spec.validation,
        targets=spec.targets,
        trials=trials,
        importances=importances,
        chosen_run_id=study_row.chosen_run_id,
        chosen_iteration=study_row.chosen_iteration,
        chosen_returns=chosen,
    )


def _layout(fig: go.Figure, title: str, subtitle: str | None = None, **kw: Any) -> go.Figure:
    """Shared looks. The title is left-aligned and a subtitle (a correlation, a caveat) goes on a line
    of its own under it: Plotly's toolbar takes the figure's top right corner, where a long centred
    title would run under it."""
    heading: dict[str, Any] = {"text": title, "x": 0.01, "xanchor": "left", "font": {"size": 15}}
    if subtitle:
        heading["subtitle"] = {"text": subtitle, "font": {"size": 12}}
    fig.update_layout(
        template=TEMPLATE,
        title=heading,
        height=380,
        margin={"t": 80 if subtitle else 50, "l": 60, "r": 20},
        **kw,
    )
    return fig


TRIAL_COLORS = tuple(plotly.colors.qualitative.Plotly)
"""one colour per trial (cycled), so that trials in the same state are told apart"""
STATE_DASH = {"COMPLETE": "solid", "PRUNED": "dash", "FAIL": "dot", "RUNNING": "dashdot"}
"""a trial's state as its line's pattern"""


def trials_figure(data: StudyData) -> go.Figure:
    """Each trial's validation curve (its intermediate values): a colour per trial, its state as the
    line's pattern (complete solid, pruned dashed, failed dotted, running dash-dotted)."""
    fig = go.Figure()
    for n, t in enumerate(data.trials):
        its = sorted(t.intermediate)
        fig.add_trace(
            go.Scatter(
                x=its,
                y=[t.intermediate[i] for i in its],
                mode="lines+markers",
                name=f"trial {t.number} ({t.state.lower()})",
                line={
                    "color": TRIAL_COLORS[n % len(TRIAL_COLORS)],
                    "width": 2 if t.state == "COMPLETE" else 1.5,
                    "dash": STATE_DASH.get(t.state, "solid"),
                },
                marker={"size": 4},
                hovertext=", ".join(f"{k}={param_label(v)}" for k, v in t.params.items()),
            )
        )
    return _layout(
        fig,
        "Validation return of each trial's snapshots",
        xaxis_title="iteration",
        yaxis_title="validation return",
    )


def history_figure(data: StudyData) -> go.Figure:
    """Trials over time: each finished trial's objective at its completion, and the best so far."""
    done = sorted(
        (t for t in data.trials if t.completed is not None and t.value is not None),
        key=lambda t: cast(datetime, t.completed),  # the ones with a completion time
    )
    best, line = -math.inf, []
    for t in done:
        if t.state == "COMPLETE":
            best = max(best, t.value or -math.inf)
        line.append(best if math.isfinite(best) else None)
    fig = go.Figure()
    fig.add_trace(
        go.Scatter(
            x=[t.completed for t in done],
            y=[t.value for t in done],
            mode="markers",
            name="trial",
            marker={"color": [STATE_COLORS.get(t.state, "#999") for t in done], "size": 9},
            text=[f"trial {t.number} ({t.state.lower()})" for t in done],
        )
    )
    fig.add_trace(
        go.Scatter(
            x=[t.completed for t in done], y=line, mode="lines", name="best so far", line={"shape": "hv"}
        )
    )
    return _layout(fig, "Trials over time", xaxis_title="completed at", yaxis_title="objective (validation)")


IMPORTANCE_TRIALS = 10
"""complete trials under which the importances are marked rough: PED-ANOVA (Optuna's own default, named
so that the label stays true whatever Optuna's default becomes; fANOVA would need scikit-learn) sets
the best 10% of the trials against all of them, one trial under ten"""


def importance_caveat(data: StudyData) -> str:
    """How many trials the importances come from, and whether that is too few to read much into."""
    n = sum(t.state == "COMPLETE" for t in data.trials)
    text = f"from {n} complete trial{'s' if n != 1 else ''}"
    if n < IMPORTANCE_TRIALS:
        text += f": rough with fewer than {IMPORTANCE_TRIALS}, read them as a hint only"
    return text


def importance_figure(data: StudyData) -> go.Figure | None:
    if not data.importances:
        return None
    names = list(data.importances)[::-1]
    fig = go.Figure(go.Bar(x=[data.importances[n] for n in names], y=names, orientation="h"))
    caveat = importance_caveat(data)
    return _layout(fig, "Parameter importances (PED-ANOVA)", caveat, xaxis_title="importance")


def validation_vs_target_figure(data: StudyData) -> go.Figure | None:
    pairs = [t for t in data.trials if t.value is not None and t.heldout is not None]
    if not pairs:
        return None
    c = data.correlation()
    rho = "n/a" if not math.isfinite(c.rho) else f"{c.rho:+.2f}"
    fig = go.Figure(
        go.Scatter(
            x=[t.value for t in pairs],
            y=[t.heldout for t in pairs],
            mode="markers+text",
            text=[str(t.number) for t in pairs],
            textposition="top center",
        )
    )
    return _layout(
        fig,
        "Validation vs held-out return per trial",
        f"Spearman ρ = {rho} over n = {c.n} trial" + ("" if c.n == 1 else "s"),
        xaxis_title="objective on validation",
        yaxis_title="held-out return of its chosen snapshot",
    )


def chosen_html(data: StudyData) -> str:
    best = data.best
    if best is None:
        return "<p>No trial has completed yet.</p>"
    params = ", ".join(f"{html.escape(k)}={html.escape(param_label(v))}" for k, v in best.params.items())
    head = "".join(f"<th>{html.escape(t)}</th>" for t in data.targets)
    rows = "".join(
        f"<tr><td>{html.escape(label)}</td><td class='num'>{int(r['iteration'])}</td>"
        + "".join(f"<td class='num'>{r[t]:.0f}</td>" if t in r else "<td>–</td>" for t in data.targets)
        + "</tr>"
        for label, r in data.chosen_returns.items()
    )
    table = (
        f"<table class='results'><tr><th>snapshot</th><th>iteration</th>{head}</tr>{rows}</table>"
        if rows
        else "<p>The held-out evaluations are not done yet.</p>"
    )
    return (
        f"<p>Chosen configuration: trial {best.number} (run {best.run_id}), {params}; objective "
        f"{best.value:.4g} on {html.escape(', '.join(data.validation))}; chosen snapshot: iteration "
        f"{best.best_iteration}.</p>{table}"
    )


# ------------------------------------------------------------------------------------ the section

STUDY_EXTRA = "study"
"""Page.extras key of the StudyData the tuning section shows"""


def _section(page: Any) -> str | None:
    from orchestrator.report.page import heading

    data = page.extras.get(STUDY_EXTRA)
    if not isinstance(data, StudyData):
        return None
    c = data.correlation()
    rho = "–" if not math.isfinite(c.rho) else f"{c.rho:+.2f}"
    done = sum(t.state in ("COMPLETE", "PRUNED", "FAIL") for t in data.trials)
    return "".join(
        [
            heading("tuning", f"Tuning: study {data.name}"),
            f"<p>{done} trial{'' if done == 1 else 's'} done of {len(data.trials)} asked; validation on "
            f"{html.escape(', '.join(data.validation))}, held out: {html.escape(', '.join(data.targets))}. "
            f"Rank correlation of the trials' validation objective and their chosen snapshot's held-out "
            f"return: ρ = {rho} over {c.n} trial{'' if c.n == 1 else 's'}.</p>",
            chosen_html(data),
            f"<p class='note'>Parameter importances {html.escape(importance_caveat(data))}.</p>"
            if data.importances
            else "",
            "<div class='grid'>",
            page.add(history_figure(data)),
            page.add(trials_figure(data)),
            page.add(importance_figure(data)),
            page.add(validation_vs_target_figure(data)),
            "</div>",
        ]
    )


def with_tuning(
    db: Database, experiments: list[str], sections: Any, extras: dict[str, object] | None
) -> tuple[Any, dict[str, object] | None]:
    """The report's sections and extras with the tuning section added when the (one) experiment is a
    study; unchanged otherwise."""
    if len(experiments) != 1:
        return sections, extras
    data = study_data(db, experiments[0])
    if data is None:
        return sections, extras
    from orchestrator.report.page import DEFAULT_SECTIONS, Section, add_section

    section = Section("tuning", "tuning", _section)
    return add_section(sections or DEFAULT_SECTIONS, section), {**(extras or {}), STUDY_EXTRA: data}
