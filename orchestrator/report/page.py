"""The report's page: one self-contained HTML file assembled from a list of sections.

The page embeds plotly.js once, in its head, so it works offline. A section is a function of the
page's context that returns its HTML (heading included) or None to be left out; `DEFAULT_SECTIONS`
is the page as `orch report` writes it, and `add_section` puts another one in, e.g.

    build_report(results, sections=add_section(DEFAULT_SECTIONS, Section("tuning", "tuning", fn)))
"""

from __future__ import annotations

import html
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from functools import cached_property

import plotly.graph_objects as go
from plotly.offline import get_plotlyjs

from db.results import ExperimentResults
from orchestrator import analysis as an
from orchestrator.report import figures, tables
from orchestrator.report.data import ALL_TARGETS, ReportData, correlations, prepare, threshold_areas
from orchestrator.report.thesis import best_iterations, chosen_iterations

PLOT_CONFIG = {"displaylogo": False, "responsive": True}


@dataclass(frozen=True)
class TableOptions:
    """Which thesis tables the page shows (`orch report --config/--iterations/--validation/--best-on`).

    Table 5.3 (chosen iterations × every target) is shown for `config` and/or `validation`; without
    either, the validation target is the source env when it is an evaluated target. Table 5.5 (best
    iterations per configuration) is shown on `best_on`.
    """

    config: str | None = None
    iterations: tuple[int, ...] = ()
    validation: str | None = None
    best_on: str | None = None
    top: int = 3


@dataclass
class Page:
    """What sections build from: the data, the options, the figures added so far, shared numbers."""

    data: ReportData
    tables: TableOptions = field(default_factory=TableOptions)
    extras: dict[str, object] = field(default_factory=dict)
    """anything a caller's own section needs (e.g. rendered videos)"""
    figures: list[go.Figure] = field(default_factory=list)

    def add(self, fig: go.Figure | None) -> str:
        """A figure's HTML, counted in the page's figures; "" for None."""
        if fig is None:
            return ""
        self.figures.append(fig)
        return _figure_html(fig, len(self.figures))

    @cached_property
    def areas(self) -> dict[tuple[str, str], an.Interval] | None:
        return threshold_areas(self.data) if self.data.threshold is not None else None

    @cached_property
    def correlations(self) -> tuple[list[str], dict[tuple[str, str], an.Correlation], str]:
        return correlations(self.data)


@dataclass(frozen=True)
class Section:
    anchor: str
    """the id of its heading, the target of its link in the page's navigation"""
    nav: str
    """the navigation link's text"""
    build: Callable[[Page], str | None]
    """its HTML, heading included; None leaves the section (and its link) out"""


def add_section(
    sections: Sequence[Section], section: Section, *, before: str | None = "methods"
) -> tuple[Section, ...]:
    """`sections` with `section` inserted before the one anchored `before` (at the end if None or absent)."""
    out = list(sections)
    at = next((i for i, s in enumerate(out) if s.anchor == before), len(out))
    out.insert(at, section)
    return tuple(out)


def heading(section: str, title: str) -> str:
    return f"<h2 id='{section}'>{html.escape(title)}</h2>"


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
.clips { display: flex; flex-wrap: wrap; gap: 12px; } figure.clip { margin: 0; max-width: 340px; }
figure.clip figcaption { font-size: 13px; color: #444; }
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


def methods_html(data: ReportData, xlabel: str) -> str:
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


# ------------------------------------------------------------------------------------ sections


def _targets(page: Page) -> str:
    data = page.data
    x = {"iteration": "snapshot iteration", "steps": "env steps", "time": "training wall time"}[data.x]
    return "".join(
        [
            heading("targets", f"Return on each target over {x}"),
            _band_switch_html() if data.multi_seed else "",
            f"<div class='grid{' wide' if data.many_configs else ''}'>",
            *(page.add(figures.target_figure(data, t)) for t in data.targets),
            "</div>",
        ]
    )


def _groups(page: Page) -> str:
    return heading("groups", "Grouped comparison") + page.add(figures.group_heatmap(page.data, page.areas))


def _threshold(page: Page) -> str | None:
    if page.areas is None:
        return None
    return heading("threshold", "Threshold area") + page.add(figures.threshold_figure(page.data, page.areas))


def _best(page: Page) -> str:
    return heading("best", "Best iteration per target") + tables.best_table_html(page.data)


def _chosen(page: Page) -> str | None:
    """Thesis Table 5.3."""
    data, opts = page.data, page.tables
    validation = opts.validation
    if opts.config is None and validation is None and not opts.iterations:
        if data.results.source not in data.targets or len(data.targets) < 2:
            return None
        validation = data.results.source
    table = chosen_iterations(data, config=opts.config, iterations=opts.iterations, validation=validation)
    how = (
        f"the best iteration on <b>{html.escape(table.validation)}</b>"
        if table.validation is not None
        else "the iterations asked for"
    )
    if table.validation is not None and opts.iterations:
        how += " and the iterations asked for"
    return "".join(
        [
            heading("chosen", "Chosen iterations on every target"),
            f"<p>Snapshots of <b>{html.escape(table.config.label)}</b> chosen as {how}, on every target "
            f"(the thesis's Table 5.3): mean return ± std over episodes.</p>",
            tables.chosen_iterations_html(data, table),
        ]
    )


def _best_on(page: Page) -> str | None:
    """Thesis Table 5.5."""
    if page.tables.best_on is None:
        return None
    table = best_iterations(page.data, page.tables.best_on, page.tables.top)
    return "".join(
        [
            heading("best-on", f"Best iterations on {table.target}"),
            f"<p>Each configuration's {table.top} best snapshots on {html.escape(table.target)} (the "
            "thesis's Table 5.5).</p>",
            tables.best_iterations_html(page.data, table),
        ]
    )


def _transfer(page: Page) -> str | None:
    targets_rho, rho, xlabel = page.correlations
    if not targets_rho:
        return None
    return "".join(
        [
            heading("transfer", "Does source return predict target return?"),
            "<p>Spearman's rank correlation between source and target return over snapshots.</p>",
            tables.correlation_table_html(page.data, targets_rho, rho),
            page.add(figures.scatter_figure(page.data, targets_rho, rho, xlabel)),
        ]
    )


def _training(page: Page) -> str | None:
    train = page.add(figures.train_figure(page.data))
    return heading("training", "Training") + train if train else None


def _finetuning(page: Page) -> str | None:
    from orchestrator.report.finetuning import finetuning_html

    table = finetuning_html(page.data)
    return heading("finetuning", "Fine-tuned against from scratch") + table if table else None


def _methods(page: Page) -> str:
    return heading("methods", "How these numbers are computed") + methods_html(
        page.data, page.correlations[2]
    )


DEFAULT_SECTIONS: tuple[Section, ...] = (
    Section("targets", "targets", _targets),
    Section("groups", "groups", _groups),
    Section("threshold", "threshold area", _threshold),
    Section("best", "best iteration", _best),
    Section("chosen", "chosen iterations", _chosen),
    Section("best-on", "best iterations", _best_on),
    Section("transfer", "source vs target", _transfer),
    Section("training", "training", _training),
    Section("finetuning", "fine-tuning", _finetuning),
    Section("methods", "methods", _methods),
)


# ------------------------------------------------------------------------------------ the page


def _count(n: int, word: str) -> str:
    """'1 target', '3 targets'."""
    return f"{n:,} {word}{'' if n == 1 else 's'}"


def render(
    data: ReportData,
    *,
    generated_at: datetime | None = None,
    sections: Sequence[Section] = DEFAULT_SECTIONS,
    table_options: TableOptions | None = None,
    extras: dict[str, object] | None = None,
) -> str:
    r = data.results
    when = (generated_at or datetime.now(UTC)).strftime("%Y-%m-%d %H:%M UTC")
    page = Page(data, table_options or TableOptions(), dict(extras or {}))
    notes = []
    if r.evaluations_done < r.evaluations_expected:
        notes.append(
            f"In progress: {r.evaluations_done} of {r.evaluations_expected} evaluations done; "
            f"curves end where the evaluations do."
        )
    if r.evaluations_non_finite or r.evaluations_failed:
        notes.append(
            f"Left out: {r.evaluations_non_finite} evaluations with a NaN or infinite return and "
            f"{r.evaluations_failed} that failed (a corrupt or missing snapshot); "
            "`orch sql \"SELECT * FROM evaluations WHERE status != 'ok'\"` says why."
        )
    if data.threshold is None:
        notes.append(
            "No threshold: set evaluate.threshold in the grid, or pass --threshold, for threshold areas."
        )
    built = [(s, s.build(page)) for s in sections]
    body = "".join(h for _, h in built if h)
    nav = " ".join(f"<a href='#{s.anchor}'>{s.nav}</a>" for s, h in built if h)
    seeds = sorted({s for c in data.configs for s in c.seeds})
    groups_text = "; ".join(
        f"{html.escape(g)}: {', '.join(map(html.escape, m))}"
        for g, m in data.groups.items()
        if g != ALL_TARGETS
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
<body data-figures="{len(page.figures)}">
<h1>{html.escape(r.name)}</h1>
<p class="meta">source <b>{html.escape(r.source)}</b> · status {html.escape(r.status)} ·
{_count(len(data.configs), "configuration")} × {_count(len(seeds), "seed")} ({_count(len(r.runs), "run")}) ·
{_count(len(data.targets), "target")} · {r.evaluations_done}/{r.evaluations_expected} evaluations
{f"of {r.episodes_per_evaluation} episodes" if r.episodes_per_evaluation else ""} ·
threshold {"—" if data.threshold is None else f"{data.threshold:g}"} · generated {when}</p>
{f'<p class="meta">groups: {groups_text}</p>' if groups_text else ""}
{"".join(f'<p class="note">{html.escape(n)}</p>' for n in notes)}
<nav>{nav}</nav>
{body}
</body>
</html>
"""


def build_report(
    results: ExperimentResults,
    *,
    threshold: float | None = None,
    reps: int = 10_000,
    generated_at: datetime | None = None,
    x: str = "iteration",
    sections: Sequence[Section] = DEFAULT_SECTIONS,
    table_options: TableOptions | None = None,
    extras: dict[str, object] | None = None,
) -> str:
    """The report's HTML. Raises NothingToReport when the experiment has no evaluation yet."""
    return render(
        prepare(results, threshold=threshold, reps=reps, x=x),
        generated_at=generated_at,
        sections=sections,
        table_options=table_options,
        extras=extras,
    )


def figure_count(page: str) -> int:
    """How many Plotly figures a page built by `build_report` holds."""
    marker = 'data-figures="'
    start = page.index(marker) + len(marker)
    return int(page[start : page.index('"', start)])
