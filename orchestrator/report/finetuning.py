"""The report's fine-tuning section: each fine-tuned configuration (a grid's `init_from:`) against
the from-scratch runs of the same configuration on the page (the same experiment, or one reported
with it), by the transfer metrics of `orchestrator.transfer`, on the env the runs train on."""

from __future__ import annotations

import html
import json
from typing import Any

from orchestrator.grid.labels import init_label
from orchestrator.report.data import Configuration, ReportData
from orchestrator.report.numbers import fmt
from orchestrator.transfer import ASYMPTOTE_POINTS, TransferMetrics, transfer_metrics


def _config_of(data: ReportData) -> dict[str, dict[str, Any]]:
    by_run = {r.id: r.config for r in data.results.runs}
    return {c.key: by_run[c.run_ids[0]] for c in data.configs}


def _twin_key(config: dict[str, Any]) -> str:
    """What a fine-tuned configuration and its from-scratch twin share: all but the start and seed."""
    return json.dumps({k: v for k, v in config.items() if k not in ("init_from", "seed")}, sort_keys=True)


def pairs(data: ReportData) -> list[tuple[Configuration, Configuration | None]]:
    """(fine-tuned configuration, its from-scratch twin or None), in the page's order."""
    configs = _config_of(data)
    scratch = {
        _twin_key(configs[c.key]): c for c in reversed(data.configs) if not configs[c.key].get("init_from")
    }
    return [
        (c, scratch.get(_twin_key(configs[c.key]))) for c in data.configs if configs[c.key].get("init_from")
    ]


def training_target(data: ReportData) -> str | None:
    """The env the runs train on, where it is evaluated (else the first target)."""
    if data.results.source in data.targets:
        return data.results.source
    return data.targets[0] if data.targets else None


def _curve(data: ReportData, cfg: Configuration, target: str) -> tuple[list[float], list[float]]:
    curve = data.curve(cfg, target)
    if curve is None:
        return [], []
    return list(data.x_values(cfg.run_ids, curve.iterations)), [float(y) for y in curve.mean]


def metrics(data: ReportData) -> list[tuple[Configuration, Configuration | None, TransferMetrics | None]]:
    target = training_target(data)
    out: list[tuple[Configuration, Configuration | None, TransferMetrics | None]] = []
    for tuned, twin in pairs(data):
        if twin is None or target is None:
            out.append((tuned, twin, None))
            continue
        out.append(
            (
                tuned,
                twin,
                transfer_metrics(_curve(data, tuned, target), _curve(data, twin, target), data.threshold),
            )
        )
    return out


def finetuning_html(data: ReportData) -> str | None:
    rows = metrics(data)
    if not rows:
        return None
    target = training_target(data) or ""
    configs = _config_of(data)
    unit = data.x_title("iteration")
    head = [
        "fine-tuned",
        "starts from",
        "from scratch",
        "jump-start",
        f"{unit} to threshold (fine-tuned / scratch)",
        f"asymptote, last {ASYMPTOTE_POINTS} (fine-tuned / scratch)",
        "asymptote gain",
    ]
    body = []
    for tuned, twin, m in rows:
        start = html.escape(init_label(configs[tuned.key]["init_from"]))
        if twin is None or m is None:
            cells = [
                html.escape(tuned.label),
                start,
                "no from-scratch run of this configuration",
                "",
                "",
                "",
                "",
            ]
        else:
            cells = [
                html.escape(tuned.label),
                start,
                html.escape(twin.label),
                fmt(m.jump_start),
                f"{fmt(m.tuned_time)} / {fmt(m.scratch_time)}",
                f"{fmt(m.tuned_asymptote)} / {fmt(m.scratch_asymptote)}",
                fmt(m.asymptote_gain),
            ]
        body.append("<tr>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
    threshold = "no threshold set" if data.threshold is None else f"threshold {fmt(data.threshold)}"
    return (
        f"<p>Mean evaluation return on <b>{html.escape(target)}</b> over seeds; {threshold}. Jump-start: "
        "the fine-tuned curve's first snapshot minus the from-scratch one's. Time to threshold: the first "
        f"{html.escape(unit)} whose return reaches the threshold (— never). Asymptote: the mean of the last "
        f"{ASYMPTOTE_POINTS} snapshots.</p>"
        "<table><thead><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in head) + "</tr></thead><tbody>"
        + "".join(body) + "</tbody></table>"
    )  # fmt: skip
