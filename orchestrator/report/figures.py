"""The report's Plotly figures, each built from `ReportData` alone (no database, no HTML)."""

from __future__ import annotations

import html
import math
from typing import Any

import numpy as np
import plotly.graph_objects as go
from plotly.subplots import make_subplots

from orchestrator import analysis as an
from orchestrator.report.data import Configuration, ReportData, _source_of
from orchestrator.report.numbers import fmt, fmt_spread

TRAIN_METRICS = (
    ("train_return", "training return"),
    ("train_length", "training episode length"),
    ("value_loss", "value loss"),
    ("explained_variance", "explained variance of the critic"),
    ("policy_loss", "policy loss"),
    ("entropy", "entropy"),
    ("approx_kl", "approx. KL"),
    ("clip_fraction", "clip fraction"),
)
TEMPLATE = "plotly_white"
SMALL_SPAN = 12
"""an integer axis spanning fewer units than this gets a tick at every integer"""

# ------------------------------------------------------------------------------------ helpers


def _rgba(color: str, alpha: float) -> str:
    c = color.lstrip("#")
    r, g, b = (int(c[i : i + 2], 16) for i in (0, 2, 4))
    return f"rgba({r},{g},{b},{alpha})"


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


def _targets(n: int) -> str:
    return f"{n} target" + ("" if n == 1 else "s")


def _tick(name: str) -> str:
    """A target's name broken after "?" and "&", so that many fit side by side under bars."""
    return name.replace("?", "?<br>").replace("&", "&<br>")


def _target_title(data: ReportData, target: str) -> str:
    return f"{target} (source)" if target == data.results.source else target


# ------------------------------------------------------------------------------------ figures


def x_axis(data: ReportData, values: list[np.ndarray], what: str = "snapshot iteration") -> dict[str, Any]:
    """The x-axis of a curve plot: its title, and for iterations and env steps integer ticks only
    (a tick at every integer over a short span, where Plotly would put one at 0.5)."""
    axis: dict[str, Any] = {"title": {"text": data.x_title(what)}}
    if data.x == "time":
        return axis
    axis["tickformat"] = ",d" if data.x == "iteration" else "~s"
    finite = np.concatenate([v[np.isfinite(v)] for v in values] or [np.zeros(0)])
    if data.x == "iteration" and finite.size and finite.max() - finite.min() < SMALL_SPAN:
        axis.update(tick0=0, dtick=1)
    return axis


def _x_hover(data: ReportData, iteration: int, x: float) -> str:
    if data.x == "steps":
        return f"iteration {iteration} ({x:,.0f} steps)"
    if data.x == "time":
        return f"iteration {iteration} ({fmt(x)} {data.x_unit()[0]})"
    return f"iteration {iteration}"


def target_figure(data: ReportData, target: str) -> go.Figure:
    """Thesis Fig. 5.4: return over snapshot iteration on one target, one line per configuration."""
    fig = go.Figure()
    kinds: list[str] = []  # per trace: "line", "episodes" or "seeds" band
    xs: list[np.ndarray] = []
    for cfg in data.configs:
        seeds = data.over_seeds.get((cfg.key, target))
        episodes = data.over_episodes.get((cfg.key, target))
        if seeds is None or episodes is None:
            continue
        x = data.x_values(cfg.run_ids, seeds.iterations)
        keep = np.isfinite(x)  # a snapshot whose time is unknown is left out of a time axis
        x = x[keep]
        mean, its = seeds.mean[keep], seeds.iterations[keep]
        xs.append(x)
        fig.add_trace(_band(x, mean, episodes.std[keep], cfg, name=f"{cfg.label} ± std (episodes)"))
        kinds.append("episodes")
        if data.multi_seed:
            fig.add_trace(
                _band(x, mean, seeds.std[keep], cfg, name=f"{cfg.label} ± std (seeds)", visible=False)
            )
            kinds.append("seeds")
        hover = [
            "{}: {} ± {} (episodes) ± {} (seeds, n={})".format(
                _x_hover(data, int(it), xi), *fmt_spread(m, se, ss), n
            )
            for it, xi, m, se, ss, n in zip(
                its, x, mean, episodes.std[keep], seeds.std[keep], seeds.n[keep], strict=True
            )
        ]
        fig.add_trace(
            go.Scatter(
                x=x,
                y=mean,
                mode="lines+markers" if len(x) <= 60 else "lines",
                name=cfg.label,
                legendgroup=cfg.label,
                line={"color": cfg.color, "width": 2},
                marker={"size": 4},
                customdata=hover,
                hovertemplate="%{customdata}<extra>" + html.escape(cfg.label) + "</extra>",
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
    fig = _layout(
        fig,
        _target_title(data, target),
        420 if data.many_configs else 400,
        side_legend=data.many_configs,
        yaxis_title="mean return per episode",
    )
    fig.update_xaxes(**x_axis(data, xs))
    return fig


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
                else f"IQM {fmt(iv.point)}, 95% CI [{fmt(iv.low)}, {fmt(iv.high)}]"
                if iv.has_interval
                else f"{fmt(iv.point)} (one seed: no interval)"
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
            btext.append(f"{fmt(bl.best_mean)} @ {bl.best_iteration}" if bl else "—")
            lrow.append(bl.last_mean if bl else math.nan)
            ltext.append(f"{fmt(bl.last_mean)} @ {bl.last_iteration}" if bl else "—")
        best_z.append(brow)
        best_t.append(btext)
        last_z.append(lrow)
        last_t.append(ltext)
    if areas is not None:
        area_z = [
            [(areas.get((c.key, g)) or an.Interval(math.nan, 0, 0)).point for g in groups]
            for c in data.configs
        ]
        area_t = [[fmt(v) for v in row] for row in area_z]
        metrics.append(
            (f"threshold area (IQM, threshold {data.threshold:g})", "area / iteration", area_z, area_t)
        )
    metrics.append(("best snapshot: group mean return @ iteration", "return", best_z, best_t))
    metrics.append(("last snapshot: group mean return", "return", last_z, last_t))
    _, unit0, z0, t0 = metrics[0]
    fig = go.Figure(
        go.Heatmap(
            z=z0,
            x=[f"{g} ({_targets(len(data.groups[g]))})" if g in data.groups else g for g in groups],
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


def scatter_figure(data: ReportData, targets: list[str], rho: dict, xlabel: str) -> go.Figure:
    source, _ = _source_of(data)
    cols = min(3, len(targets))
    rows = math.ceil(len(targets) / cols)
    titles = [
        f"{t}<br>ρ = {fmt(rho[('', t)].rho, 2)} (n={rho[('', t)].n})" if ("", t) in rho else t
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
                    text.append(
                        f"seed {seed_of[e.run_id]}, iteration {e.iteration}<br>"
                        f"source {fmt(x)} → target {fmt(e.mean_return)}"
                    )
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
                    hovertemplate="%{text}<extra>" + html.escape(cfg.label) + "</extra>",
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
    xs: list[np.ndarray] = []
    for i, (metric, phase, _) in enumerate(panels):
        for cfg in data.configs:
            runs = []
            for run_id in cfg.run_ids:
                pts = [
                    (r.iteration, value)
                    for r in data.train_by_run.get((run_id, phase), [])
                    if (value := r.values.get(metric)) is not None
                ]
                if pts:
                    runs.append(an.RunEvaluations.of([p[0] for p in pts], [float(p[1]) for p in pts]))
            if not runs:
                continue
            c = an.curve_over_seeds(runs)
            x = data.x_values(cfg.run_ids, c.iterations)
            keep = np.isfinite(x)
            x, mean, std, its = x[keep], c.mean[keep], c.std[keep], c.iterations[keep]
            xs.append(x)
            at = {"row": i // cols + 1, "col": i % cols + 1}
            if len(runs) > 1:
                fig.add_trace(_band(x, mean, std, cfg, name=f"{cfg.label} ± std (seeds)"), **at)
            fig.add_trace(
                go.Scatter(
                    x=x,
                    y=mean,
                    mode="lines",
                    name=cfg.label,
                    legendgroup=cfg.label,
                    showlegend=i == 0,
                    line={"color": cfg.color, "width": 1.5},
                    customdata=[
                        f"{_x_hover(data, int(it), xi)}: {fmt(m)}"
                        for it, xi, m in zip(its, x, mean, strict=True)
                    ],
                    hovertemplate="%{customdata}<extra>" + html.escape(cfg.label) + "</extra>",
                ),
                **at,
            )
    fig.update_xaxes(**x_axis(data, xs, "training iteration"))
    title = "Training (train_metrics)" + (", mean ± std over seeds" if data.multi_seed else "")
    fig = _layout(fig, title, 110 + 300 * rows, side_legend=data.many_configs)
    fig.update_annotations(font_size=12)
    return fig
