"""`orch report`: one self-contained HTML page of Plotly figures and tables from an experiment's results.

The page embeds plotly.js once, in its head, so it works offline. It reads only the read models of
`db.results`; every number comes from `orchestrator.analysis`.
"""

from __future__ import annotations

import html
import math
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Any

import numpy as np
import plotly.graph_objects as go
from plotly.colors import qualitative
from plotly.offline import get_plotlyjs
from plotly.subplots import make_subplots

from db.results import EvaluationRow, ExperimentResults, TrainRow
from orchestrator import analysis as an
from orchestrator.errors import OrchError

ALL_TARGETS = "all targets"
TRAIN_METRICS = (
    ("train_return", "training return"),
    ("train_length", "training episode length"),
    ("value_loss", "value loss"),
    ("policy_loss", "policy loss"),
    ("entropy", "entropy"),
    ("approx_kl", "approx. KL"),
    ("clip_fraction", "clip fraction"),
)
TEMPLATE = "plotly_white"
PLOT_CONFIG = {"displaylogo": False, "responsive": True}


class NothingToReport(OrchError):
    """The experiment exists but has no evaluation to show yet."""


# ------------------------------------------------------------------------------------ the data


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

    @property
    def many_configs(self) -> bool:
        """Too many for a legend under each plot"""
        return len(self.configs) > 6

    @property
    def multi_seed(self) -> bool:
        return any(len(c.seeds) > 1 for c in self.configs)

    def curve(self, cfg: Configuration, target: str) -> an.Curve | None:
        return self.over_seeds.get((cfg.key, target))


def prepare(results: ExperimentResults, *, threshold: float | None = None, reps: int = 10_000) -> ReportData:
    if not results.evaluations:
        raise NothingToReport(
            f"experiment {results.name!r} has no evaluations yet "
            f"({results.evaluations_done}/{results.evaluations_expected} done)",
            hint=f"`orch status {results.name}` shows its progress; report again once some are done",
        )
    by_key: dict[str, list[int]] = {}
    config_of: dict[int, str] = {}
    first_config: dict[str, dict[str, Any]] = {}
    seed_of = {r.id: r.seed for r in results.runs}
    for r in results.runs:
        key = an.configuration_key(r.config)
        by_key.setdefault(key, []).append(r.id)
        first_config.setdefault(key, r.config)
        config_of[r.id] = key
    keys = list(by_key)
    labels = an.configuration_labels([first_config[k] for k in keys])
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
    data = ReportData(
        results=results,
        threshold=results.threshold if threshold is None else threshold,
        reps=reps,
        configs=configs,
        targets=targets,
        groups=groups,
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


# ------------------------------------------------------------------------------------ helpers


def _rgba(color: str, alpha: float) -> str:
    c = color.lstrip("#")
    r, g, b = (int(c[i : i + 2], 16) for i in (0, 2, 4))
    return f"rgba({r},{g},{b},{alpha})"


def _fmt(x: float | None, digits: int = 4) -> str:
    if x is None or not math.isfinite(x):
        return "—"
    return f"{x:.{digits}g}" if abs(x) < 10**digits else f"{x:.0f}"


def _band(x: np.ndarray, mean: np.ndarray, std: np.ndarray, cfg: Configuration, **kw: Any) -> go.Scatter:
    """A shaded mean ± std band as one closed polygon."""
    return go.Scatter(
        x=np.concatenate([x, x[::-1]]),
        y=np.concatenate([mean + std, (mean - std)[::-1]]),
        mode="lines",
        fill="toself",
        fillcolor=_rgba(cfg.color, 0.18),
        line={"width": 0},
        hoverinfo="skip",
        showlegend=False,
        legendgroup=cfg.label,
        **kw,
    )


def _layout(fig: go.Figure, title: str, height: int, *, side_legend: bool = False, **kw: Any) -> go.Figure:
    """Shared looks; with many configurations the legend goes to the right, where it has room."""
    legend = (
        {"orientation": "v", "x": 1.01, "xanchor": "left", "y": 1, "yanchor": "top", "font": {"size": 11}}
        if side_legend
        else {"orientation": "h", "yanchor": "top", "y": -70 / height, "x": 0}
    )
    fig.update_layout(
        title={"text": title, "x": 0.01, "xanchor": "left", "font": {"size": 15}},
        template=TEMPLATE,
        height=height,
        margin={"l": 60, "r": 20, "t": 60, "b": 50},
        legend=legend,
        hoverlabel={"namelength": -1},
        **kw,
    )
    return fig


def _tick(name: str) -> str:
    """A target's name broken after "?" and "&", so that many fit side by side under bars."""
    return name.replace("?", "?<br>").replace("&", "&<br>")


def _target_title(data: ReportData, target: str) -> str:
    return f"{target} (source)" if target == data.results.source else target


# ------------------------------------------------------------------------------------ figures


def target_figure(data: ReportData, target: str) -> go.Figure:
    """Thesis Fig. 5.4: return over snapshot iteration on one target, one line per configuration."""
    fig = go.Figure()
    kinds: list[str] = []  # per trace: "line", "episodes" or "seeds" band
    for cfg in data.configs:
        seeds = data.over_seeds.get((cfg.key, target))
        episodes = data.over_episodes.get((cfg.key, target))
        if seeds is None or episodes is None:
            continue
        x = seeds.iterations
        fig.add_trace(_band(x, seeds.mean, episodes.std, cfg, name=f"{cfg.label} ± std (episodes)"))
        kinds.append("episodes")
        if data.multi_seed:
            fig.add_trace(
                _band(x, seeds.mean, seeds.std, cfg, name=f"{cfg.label} ± std (seeds)", visible=False)
            )
            kinds.append("seeds")
        hover = [
            f"{_fmt(m)} ± {_fmt(se)} (episodes) ± {_fmt(ss)} (seeds, n={n})"
            for m, se, ss, n in zip(seeds.mean, episodes.std, seeds.std, seeds.n, strict=True)
        ]
        fig.add_trace(
            go.Scatter(
                x=x,
                y=seeds.mean,
                mode="lines+markers" if len(x) <= 60 else "lines",
                name=cfg.label,
                legendgroup=cfg.label,
                line={"color": cfg.color, "width": 2},
                marker={"size": 4},
                customdata=hover,
                hovertemplate="iteration %{x}: %{customdata}<extra>" + html.escape(cfg.label) + "</extra>",
            )
        )
        kinds.append("line")
    if data.threshold is not None:
        fig.add_hline(
            y=data.threshold,
            line={"dash": "dash", "color": "#222", "width": 1.5},
            layer="above",
            annotation_text=f"threshold {data.threshold:g}",
            annotation_position="top left",
        )
    fig.update_layout(meta={"bands": kinds})  # read by the page's band switch (BAND_SWITCH)
    return _layout(
        fig,
        _target_title(data, target),
        420 if data.many_configs else 400,
        side_legend=data.many_configs,
        xaxis_title="snapshot iteration",
        yaxis_title="mean return per episode",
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


def threshold_figure(data: ReportData, areas: dict[tuple[str, str], an.Interval]) -> go.Figure:
    """Threshold-area bars per configuration: per group and per target, IQM with a 95% CI over seeds."""
    panels = [(list(data.groups), "per group (IQM over seeds × targets)")] if data.groups else []
    panels.append((data.targets, "per target (IQM over seeds)"))
    fig = make_subplots(
        rows=1,
        cols=len(panels),
        column_widths=[max(len(c), 1) for c, _ in panels],
        subplot_titles=[t for _, t in panels],
        horizontal_spacing=0.06,
        shared_yaxes=True,
    )
    for col, (categories, _) in enumerate(panels, start=1):
        for cfg in data.configs:
            ivs = [areas.get((cfg.key, c)) for c in categories]
            y = [iv.point if iv else None for iv in ivs]
            up = [iv.high - iv.point if iv and iv.has_interval else 0.0 for iv in ivs]
            down = [iv.point - iv.low if iv and iv.has_interval else 0.0 for iv in ivs]
            hover = [
                "no evaluation"
                if iv is None
                else f"IQM {_fmt(iv.point)}, 95% CI [{_fmt(iv.low)}, {_fmt(iv.high)}]"
                if iv.has_interval
                else f"{_fmt(iv.point)} (one seed: no interval)"
                for iv in ivs
            ]
            fig.add_trace(
                go.Bar(
                    x=[_tick(c) for c in categories],
                    y=y,
                    name=cfg.label,
                    legendgroup=cfg.label,
                    showlegend=col == 1,
                    marker_color=cfg.color,
                    error_y={
                        "type": "data",
                        "symmetric": False,
                        "array": up,
                        "arrayminus": down,
                        "visible": any(iv is not None and iv.has_interval for iv in ivs),
                        "thickness": 1.2,
                        "width": 3,
                    },
                    customdata=hover,
                    hovertemplate="%{x}: %{customdata}<extra>" + html.escape(cfg.label) + "</extra>",
                ),
                row=1,
                col=col,
            )
    fig.update_yaxes(title_text="area above threshold / iteration", row=1, col=1)
    return _layout(
        fig,
        f"Threshold area (threshold {data.threshold:g}; per iteration of training)",
        440,
        side_legend=data.many_configs,
        barmode="group",
    )


def group_heatmap(data: ReportData, areas: dict[tuple[str, str], an.Interval] | None) -> go.Figure:
    """Configurations × target groups; a menu switches between the grouped metrics."""
    groups = list(data.groups) or data.targets
    metrics: list[tuple[str, str, list[list[float]], list[list[str]]]] = []  # label, unit, z, text
    best_z, best_t, last_z, last_t = [], [], [], []
    for cfg in data.configs:
        brow, btext, lrow, ltext = [], [], [], []
        for g in groups:
            members = data.groups.get(g, (g,))
            curves = [data.curve(cfg, t) for t in members]
            bl = (
                an.best_and_last(an.mean_over_targets([c for c in curves if c is not None]))
                if all(c is not None for c in curves)
                else None
            )
            brow.append(bl.best_mean if bl else math.nan)
            btext.append(f"{_fmt(bl.best_mean)} @ {bl.best_iteration}" if bl else "—")
            lrow.append(bl.last_mean if bl else math.nan)
            ltext.append(f"{_fmt(bl.last_mean)} @ {bl.last_iteration}" if bl else "—")
        best_z.append(brow)
        best_t.append(btext)
        last_z.append(lrow)
        last_t.append(ltext)
    if areas is not None:
        area_z = [
            [(areas.get((c.key, g)) or an.Interval(math.nan, 0, 0)).point for g in groups]
            for c in data.configs
        ]
        area_t = [[_fmt(v) for v in row] for row in area_z]
        metrics.append(
            (f"threshold area (IQM, threshold {data.threshold:g})", "area / iteration", area_z, area_t)
        )
    metrics.append(("best snapshot: group mean return @ iteration", "return", best_z, best_t))
    metrics.append(("last snapshot: group mean return", "return", last_z, last_t))
    _, unit0, z0, t0 = metrics[0]
    fig = go.Figure(
        go.Heatmap(
            z=z0,
            x=[f"{g} ({len(data.groups.get(g, (g,)))} targets)" if g in data.groups else g for g in groups],
            y=[c.label for c in data.configs],
            text=t0,
            texttemplate="%{text}",
            colorscale="Viridis",
            colorbar={"title": {"text": unit0}},
            hovertemplate="%{y} on %{x}: %{text}<extra></extra>",
            xgap=2,
            ygap=2,
        )
    )
    fig.update_layout(
        updatemenus=[
            {
                "type": "dropdown",
                "x": 1,
                "xanchor": "right",
                "y": 1.16,
                "yanchor": "top",
                "buttons": [
                    {
                        "label": label,
                        "method": "restyle",
                        "args": [{"z": [z], "text": [t], "colorbar.title.text": unit}],
                    }
                    for label, unit, z, t in metrics
                ],
            }
        ]
    )
    height = max(300, 90 + 36 * len(data.configs))
    fig = _layout(fig, "Grouped comparison: mean over each group's targets", height)
    fig.update_yaxes(autorange="reversed")
    return fig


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


def scatter_figure(data: ReportData, targets: list[str], rho: dict, xlabel: str) -> go.Figure:
    source, _ = _source_of(data)
    cols = min(3, len(targets))
    rows = math.ceil(len(targets) / cols)
    titles = [
        f"{t}<br>ρ = {_fmt(rho[('', t)].rho, 2)} (n={rho[('', t)].n})" if ("", t) in rho else t
        for t in targets
    ]
    fig = make_subplots(rows=rows, cols=cols, subplot_titles=titles, vertical_spacing=0.5 / max(rows, 1))
    seed_of = {r.id: r.seed for r in data.results.runs}
    for i, t in enumerate(targets):
        for cfg in data.configs:
            xs, ys, text = [], [], []
            for e in data.by_target[t]:
                x = source.get((e.run_id, e.iteration))
                if e.run_id in cfg.run_ids and x is not None:
                    xs.append(x)
                    ys.append(e.mean_return)
                    text.append(f"seed {seed_of[e.run_id]}, iteration {e.iteration}")
            fig.add_trace(
                go.Scatter(
                    x=xs,
                    y=ys,
                    mode="markers",
                    name=cfg.label,
                    legendgroup=cfg.label,
                    showlegend=i == 0,
                    marker={"color": cfg.color, "size": 6, "opacity": 0.75},
                    text=text,
                    hovertemplate="%{text}<br>source %{x:.4g} → target %{y:.4g}<extra>"
                    + html.escape(cfg.label)
                    + "</extra>",
                ),
                row=i // cols + 1,
                col=i % cols + 1,
            )
    fig.update_xaxes(title_text=xlabel)
    fig.update_yaxes(title_text="return on the target")
    fig = _layout(
        fig,
        "Source return vs target return, one point per snapshot",
        140 + 340 * rows,
        side_legend=data.many_configs,
    )
    fig.update_layout(margin={"t": 100})
    fig.update_annotations(font_size=12)
    return fig


def train_figure(data: ReportData) -> go.Figure | None:
    """Learning curves from train_metrics: mean ± std over seeds by iteration, per configuration."""
    panels: list[tuple[str, str, str]] = []  # (metric, phase, title)
    phases = {phase for _, phase in data.train_by_run}
    protagonist = [
        r for (_, phase), rows in data.train_by_run.items() if phase == "protagonist" for r in rows
    ]
    for metric, title in TRAIN_METRICS:
        if any(r.values.get(metric) is not None for r in protagonist):
            panels.append((metric, "protagonist", title))
    if "adversary" in phases:
        panels.insert(1, ("train_return", "adversary", "adversary training return"))
    if not panels:
        return None
    cols = min(3, len(panels))
    rows = math.ceil(len(panels) / cols)
    fig = make_subplots(
        rows=rows, cols=cols, subplot_titles=[t for *_, t in panels], vertical_spacing=0.4 / rows
    )
    for i, (metric, phase, _) in enumerate(panels):
        for cfg in data.configs:
            runs = []
            for run_id in cfg.run_ids:
                pts = [
                    (r.iteration, r.values[metric])
                    for r in data.train_by_run.get((run_id, phase), [])
                    if r.values.get(metric) is not None
                ]
                if pts:
                    runs.append(an.RunEvaluations.of([p[0] for p in pts], [float(p[1]) for p in pts]))
            if not runs:
                continue
            c = an.curve_over_seeds(runs)
            at = {"row": i // cols + 1, "col": i % cols + 1}
            if len(runs) > 1:
                fig.add_trace(
                    _band(c.iterations, c.mean, c.std, cfg, name=f"{cfg.label} ± std (seeds)"), **at
                )
            fig.add_trace(
                go.Scatter(
                    x=c.iterations,
                    y=c.mean,
                    mode="lines",
                    name=cfg.label,
                    legendgroup=cfg.label,
                    showlegend=i == 0,
                    line={"color": cfg.color, "width": 1.5},
                    hovertemplate="iteration %{x}: %{y:.4g}<extra>" + html.escape(cfg.label) + "</extra>",
                ),
                **at,
            )
    fig.update_xaxes(title_text="training iteration")
    title = "Training (train_metrics)" + (", mean ± std over seeds" if data.multi_seed else "")
    fig = _layout(fig, title, 110 + 300 * rows, side_legend=data.many_configs)
    fig.update_annotations(font_size=12)
    return fig


# ------------------------------------------------------------------------------------ tables


def best_table_html(data: ReportData) -> str:
    """Thesis Table 5.3 per target: each configuration's best snapshot, and its last one (the jumpstart)."""
    seeds_col = data.multi_seed
    head = ["target", "configuration", "best iteration", "return ± std (episodes)"]
    if seeds_col:
        head.append("± std (seeds)")
    head += ["last iteration", "last return ± std (episodes)", "best − last"]
    out = ["<table class='results'><thead><tr>", *(f"<th>{h}</th>" for h in head), "</tr></thead><tbody>"]
    for t in data.targets:
        rows = []
        for cfg in data.configs:
            seeds = data.over_seeds.get((cfg.key, t))
            episodes = data.over_episodes.get((cfg.key, t))
            bl = an.best_and_last(seeds) if seeds is not None else None
            if bl is None or episodes is None:
                continue
            best_ep = an.value_at(episodes, bl.best_iteration)
            last_ep = an.value_at(episodes, bl.last_iteration)
            rows.append((cfg, bl, best_ep[1] if best_ep else math.nan, last_ep[1] if last_ep else math.nan))
        top = max((bl.best_mean for _, bl, _, _ in rows), default=math.nan)
        for j, (cfg, bl, best_std, last_std) in enumerate(rows):
            cls = " class='top'" if bl.best_mean == top else ""
            cells = [
                f"<td rowspan='{len(rows)}' class='target'>{html.escape(_target_title(data, t))}</td>"
                if j == 0
                else "",
                f"<td class='config'><span class='swatch' style='background:{cfg.color}'></span>"
                f"{html.escape(cfg.label)}</td>",
                f"<td class='num'>{bl.best_iteration}</td>",
                f"<td class='num'>{_fmt(bl.best_mean)} ± {_fmt(best_std)}</td>",
            ]
            if seeds_col:
                cells.append(f"<td class='num'>{_fmt(bl.best_std)} (n={len(cfg.seeds)})</td>")
            cells += [
                f"<td class='num'>{bl.last_iteration}</td>",
                f"<td class='num'>{_fmt(bl.last_mean)} ± {_fmt(last_std)}</td>",
                f"<td class='num'>{_fmt(bl.gap)}</td>",
            ]
            out.append(f"<tr{cls}>{''.join(cells)}</tr>")
    out.append("</tbody></table>")
    return "".join(out)


def _rho_color(rho: float) -> str:
    if not math.isfinite(rho):
        return "transparent"
    return f"rgba(33,102,172,{abs(rho) * 0.45:.2f})" if rho >= 0 else f"rgba(178,24,43,{abs(rho) * 0.45:.2f})"


def correlation_table_html(
    data: ReportData, targets: list[str], rho: dict[tuple[str, str], an.Correlation]
) -> str:
    head = "".join(f"<th>{html.escape(t)}</th>" for t in targets)
    out = [f"<table class='results'><thead><tr><th>snapshots of</th>{head}</tr></thead><tbody>"]
    for key, label in [("", "all configurations"), *((c.key, c.label) for c in data.configs)]:
        cells = []
        for t in targets:
            c = rho.get((key, t))
            if c is None:
                cells.append("<td class='num'>—</td>")
                continue
            tip = f"Spearman ρ over {c.n} snapshots; p = {_fmt(c.pvalue, 2)}"
            cells.append(
                f"<td class='num' style='background:{_rho_color(c.rho)}' title='{tip}'>"
                f"{_fmt(c.rho, 2)} <span class='dim'>(n={c.n})</span></td>"
            )
        out.append(f"<tr><td>{html.escape(label)}</td>{''.join(cells)}</tr>")
    out.append("</tbody></table>")
    return "".join(out)


# ------------------------------------------------------------------------------------ the page


CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; margin: 0 auto;
       max-width: 1500px; padding: 0 24px 48px; color: #222; line-height: 1.45; }
h1 { margin: 24px 0 4px; font-size: 26px; } h2 { margin-top: 36px; border-bottom: 1px solid #ddd; }
.meta { color: #555; margin: 0 0 8px; } .dim { color: #777; font-size: 0.85em; }
.note { background: #fff8e1; border-left: 4px solid #f0b400; padding: 6px 12px; margin: 8px 0; }
.grid { display: grid; grid-template-columns: repeat(auto-fill, minmax(620px, 1fr)); gap: 8px 16px; }
.grid.wide { grid-template-columns: 1fr; } .figure { min-width: 0; }
table.results { border-collapse: collapse; font-size: 14px; margin: 8px 0; }
table.results th, table.results td { border-bottom: 1px solid #e5e5e5; padding: 4px 10px; text-align: left; }
table.results th { background: #f5f5f5; position: sticky; top: 0; }
table.results td.num { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
table.results td.target { vertical-align: top; font-weight: 600; border-right: 1px solid #e5e5e5;
                          white-space: nowrap; }
table.results td.config { white-space: nowrap; }
table.results tr.top td:not(.target) { font-weight: 600; background: #eef6ee; }
.swatch { display: inline-block; width: 10px; height: 10px; border-radius: 2px; margin-right: 6px; }
.controls button { font: inherit; font-size: 13px; padding: 3px 10px; margin-left: 6px;
                   border: 1px solid #bbb; background: #fff; border-radius: 4px; cursor: pointer; }
.controls button.active { background: #2c6fbb; color: #fff; border-color: #2c6fbb; }
nav a { margin-right: 14px; } dl dt { font-weight: 600; margin-top: 8px; } dl dd { margin-left: 16px; }
"""

# Records JavaScript errors on <html data-js-errors="...">, so a test (or a curious reader) can see them.
ERROR_RECORDER = """
window.reportErrors = [];
function recordReportError(message) {
  window.reportErrors.push(String(message));
  document.documentElement.setAttribute("data-js-errors", window.reportErrors.join(" | "));
}
window.addEventListener("error", function (e) { recordReportError(e.message || "error"); });
window.addEventListener("unhandledrejection", function (e) {
  recordReportError("unhandled rejection: " + ((e.reason && e.reason.message) || e.reason));
});
"""


# One switch for every target figure: which std the bands show (layout.meta.bands names each trace's kind).
BAND_SWITCH = """
function showBands(kind) {
  document.querySelectorAll(".js-plotly-plot").forEach(function (gd) {
    var kinds = gd.layout && gd.layout.meta && gd.layout.meta.bands;
    if (!kinds) return;
    // configurations hidden from the legend stay hidden
    var hidden = {};
    gd.data.forEach(function (t, i) {
      if (kinds[i] === "line" && t.visible === "legendonly") hidden[t.legendgroup] = true;
    });
    Plotly.restyle(gd, {visible: gd.data.map(function (t, i) {
      if (kinds[i] === "line") return t.visible === undefined ? true : t.visible;
      if (kinds[i] !== kind) return false;
      return hidden[t.legendgroup] ? "legendonly" : true;
    })});
  });
  document.querySelectorAll("button[data-band]").forEach(function (b) {
    b.classList.toggle("active", b.getAttribute("data-band") === kind);
  });
}
"""


def _band_switch_html() -> str:
    buttons = "".join(
        f"<button type='button' data-band='{k}' class='{'active' if k == 'episodes' else ''}' "
        f"onclick=\"showBands('{k}')\">± std over {k}</button>"
        for k in ("episodes", "seeds")
    )
    return f"<p class='controls'>bands: {buttons}</p>"


def _figure_html(fig: go.Figure, index: int) -> str:
    height = fig.layout.height or 400
    div = fig.to_html(
        full_html=False,
        include_plotlyjs=False,
        div_id=f"figure-{index}",
        config=PLOT_CONFIG,
        default_height=f"{height}px",
    )
    return f"<div class='figure'>{div}</div>"


def _methods_html(data: ReportData, xlabel: str) -> str:
    return f"""
<dl>
<dt>Curves</dt><dd>A line is a configuration (a run's config without its seed): the mean over seeds of each
run's mean return per episode at that snapshot. The band is ± the std over all episodes of all seeds
(pooled){", or ± the std across the seeds' means (the switch above the plots)" if data.multi_seed else ""}.
Standard deviations are population ones.</dd>
<dt>Threshold area</dt><dd>For one seed's curve on one target: the exact area between the straight-line
curve and the threshold where the curve is above it (the trapezoid rule on max(return − threshold, 0) after
inserting the crossing points), divided by the span of snapshot iterations. It reads as the return above
the threshold averaged over training, so runs with different snapshot intervals compare. Bars are the IQM
(25% trimmed mean) over seeds, or over seeds × targets for a group, with a 95% stratified-bootstrap
percentile interval ({data.reps:,} resamples): seeds resampled within each target, as rliable does.
One seed gives no interval.</dd>
<dt>Groups</dt><dd>A group's curve is the mean over its targets' curves at the iterations they all have.
"{ALL_TARGETS}" is every evaluated target.</dd>
<dt>Best iteration</dt><dd>Per target, the snapshot whose mean return there is highest (chosen on the target
itself, as in the thesis's Table 5.3 — an oracle choice, not a validation one). "Last" is the final snapshot
evaluated: the jumpstart one gets by transferring the trained policy as it is.</dd>
<dt>Rank correlation</dt><dd>Spearman's ρ between each snapshot's source return — {html.escape(xlabel)} —
and its return on the target, over all snapshots of the experiment (first row) or of one configuration.
ρ near 1 means the source ranks snapshots as the target does.</dd>
</dl>"""


def render(data: ReportData, *, generated_at: datetime | None = None) -> str:
    r = data.results
    when = (generated_at or datetime.now(timezone.utc)).strftime("%Y-%m-%d %H:%M UTC")
    figures: list[go.Figure] = []

    def add(fig: go.Figure | None) -> str:
        if fig is None:
            return ""
        figures.append(fig)
        return _figure_html(fig, len(figures))

    notes = []
    if r.evaluations_done < r.evaluations_expected:
        notes.append(
            f"In progress: {r.evaluations_done} of {r.evaluations_expected} evaluations done; "
            f"curves end where the evaluations do."
        )
    if data.threshold is None:
        notes.append(
            "No threshold: set evaluate.threshold in the grid, or pass --threshold, for threshold areas."
        )
    areas = threshold_areas(data) if data.threshold is not None else None
    targets_rho, rho, xlabel = correlations(data)

    seeds = sorted({s for c in data.configs for s in c.seeds})
    sections = [
        "<h2 id='targets'>Return on each target over snapshot iteration</h2>",
        _band_switch_html() if data.multi_seed else "",
        f"<div class='grid{' wide' if data.many_configs else ''}'>",
        *(add(target_figure(data, t)) for t in data.targets),
        "</div>",
        "<h2 id='groups'>Grouped comparison</h2>",
        add(group_heatmap(data, areas)),
    ]
    if areas is not None:
        sections += ["<h2 id='threshold'>Threshold area</h2>", add(threshold_figure(data, areas))]
    sections += ["<h2 id='best'>Best iteration per target</h2>", best_table_html(data)]
    if targets_rho:
        sections += [
            "<h2 id='transfer'>Does source return predict target return?</h2>",
            "<p>Spearman's rank correlation between source and target return over snapshots.</p>",
            correlation_table_html(data, targets_rho, rho),
            add(scatter_figure(data, targets_rho, rho, xlabel)),
        ]
    train = add(train_figure(data))
    if train:
        sections += ["<h2 id='training'>Training</h2>", train]
    sections += ["<h2 id='methods'>How these numbers are computed</h2>", _methods_html(data, xlabel)]

    groups_text = "; ".join(
        f"{html.escape(g)}: {', '.join(map(html.escape, m))}"
        for g, m in data.groups.items()
        if g != ALL_TARGETS
    )
    nav = " ".join(
        f"<a href='#{a}'>{t}</a>"
        for a, t in [
            ("targets", "targets"),
            ("groups", "groups"),
            ("threshold", "threshold area"),
            ("best", "best iteration"),
            ("transfer", "source vs target"),
            ("training", "training"),
            ("methods", "methods"),
        ]
        if f"id='{a}'" in "".join(sections)
    )
    title = f"orch report: {r.name}"
    return f"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{html.escape(title)}</title>
<script>{ERROR_RECORDER}</script>
<script>{get_plotlyjs()}</script>
<script>{BAND_SWITCH}</script>
<style>{CSS}</style>
</head>
<body data-figures="{len(figures)}">
<h1>{html.escape(r.name)}</h1>
<p class="meta">source <b>{html.escape(r.source)}</b> · status {html.escape(r.status)} ·
{len(data.configs)} configurations × {len(seeds)} seed{"s" if len(seeds) != 1 else ""} ({len(r.runs)} runs) ·
{len(data.targets)} targets · {r.evaluations_done}/{r.evaluations_expected} evaluations
{f"of {r.episodes_per_evaluation} episodes" if r.episodes_per_evaluation else ""} ·
threshold {"—" if data.threshold is None else f"{data.threshold:g}"} · generated {when}</p>
{f'<p class="meta">groups: {groups_text}</p>' if groups_text else ""}
{"".join(f'<p class="note">{html.escape(n)}</p>' for n in notes)}
<nav>{nav}</nav>
{"".join(sections)}
</body>
</html>
"""


def build_report(
    results: ExperimentResults,
    *,
    threshold: float | None = None,
    reps: int = 10_000,
    generated_at: datetime | None = None,
) -> str:
    """The report's HTML. Raises NothingToReport when the experiment has no evaluation yet."""
    return render(prepare(results, threshold=threshold, reps=reps), generated_at=generated_at)


def figure_count(page: str) -> int:
    """How many Plotly figures a page built by `build_report` holds."""
    marker = 'data-figures="'
    start = page.index(marker) + len(marker)
    return int(page[start : page.index('"', start)])
