"""The report's HTML tables, each built from `ReportData` (and the thesis tables' data)."""

from __future__ import annotations

import html
import math

from orchestrator import analysis as an
from orchestrator.report.data import Configuration, ReportData
from orchestrator.report.numbers import fmt, fmt_pm
from orchestrator.report.thesis import BestIterations, Cell, ChosenIterations


def target_title(data: ReportData, target: str) -> str:
    return f"{target} (source)" if target == data.results.source else target


def _config_cell(cfg: Configuration) -> str:
    return (
        f"<td class='config'><span class='swatch' style='background:{cfg.color}'></span>"
        f"{html.escape(cfg.label)}</td>"
    )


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
                f"<td rowspan='{len(rows)}' class='target'>{html.escape(target_title(data, t))}</td>"
                if j == 0
                else "",
                _config_cell(cfg),
                f"<td class='num'>{bl.best_iteration}</td>",
                f"<td class='num'>{fmt_pm(bl.best_mean, best_std)}</td>",
            ]
            if seeds_col:
                cells.append(f"<td class='num'>{fmt(bl.best_std)} (n={len(cfg.seeds)})</td>")
            cells += [
                f"<td class='num'>{bl.last_iteration}</td>",
                f"<td class='num'>{fmt_pm(bl.last_mean, last_std)}</td>",
                f"<td class='num'>{fmt(bl.gap)}</td>",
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
            tip = f"Spearman ρ over {c.n} snapshots; p = {fmt(c.pvalue, 2)}"
            cells.append(
                f"<td class='num' style='background:{_rho_color(c.rho)}' title='{tip}'>"
                f"{fmt(c.rho, 2)} <span class='dim'>(n={c.n})</span></td>"
            )
        out.append(f"<tr><td>{html.escape(label)}</td>{''.join(cells)}</tr>")
    out.append("</tbody></table>")
    return "".join(out)


def _cell_html(c: Cell | None, top: bool = False) -> str:
    if c is None:
        return "<td class='num'>—</td>"
    seeds = f" <span class='dim'>(n={c.seeds})</span>" if c.seeds > 1 else ""
    cls = "num top" if top else "num"
    return f"<td class='{cls}'>{fmt_pm(c.mean, c.std)}{seeds}</td>"


def chosen_iterations_html(data: ReportData, table: ChosenIterations) -> str:
    """Thesis Table 5.3: targets × the chosen iterations; the better iteration on each target in bold."""
    head = "".join(f"<th>iteration {i}</th>" for i in table.iterations)
    out = [f"<table class='results'><thead><tr><th>target</th>{head}</tr></thead><tbody>"]
    for t in data.targets:
        cells = table.cells[t]
        best = max((c.mean for c in cells if c is not None), default=math.nan)
        row = "".join(_cell_html(c, len(cells) > 1 and c is not None and c.mean == best) for c in cells)
        mark = " <span class='dim'>(validation)</span>" if t == table.validation else ""
        out.append(f"<tr><td class='target'>{html.escape(target_title(data, t))}{mark}</td>{row}</tr>")
    out.append("</tbody></table>")
    return "".join(out)


def best_iterations_html(data: ReportData, table: BestIterations) -> str:
    """Thesis Table 5.5: per configuration, its best iterations on one target and their returns."""
    out = [
        "<table class='results'><thead><tr><th>configuration</th><th>rank</th><th>iteration</th>"
        "<th>return ± std (episodes)</th></tr></thead><tbody>"
    ]
    for cfg, cells in table.rows:
        for j, c in enumerate(cells):
            first = (
                f"<td rowspan='{len(cells)}' class='config'><span class='swatch' "
                f"style='background:{cfg.color}'></span>{html.escape(cfg.label)}</td>"
                if j == 0
                else ""
            )
            out.append(
                f"<tr>{first}<td class='num'>{j + 1}</td><td class='num'>{c.iteration}</td>"
                f"{_cell_html(c)}</tr>"
            )
    out.append("</tbody></table>")
    return "".join(out)
