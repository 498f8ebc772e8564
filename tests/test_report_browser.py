"""The report in a real headless Chromium: no JavaScript error, and every figure drew its plot.

Chromium loads the page offline, runs its scripts within a virtual-time budget and dumps the resulting
DOM; the page's own error recorder marks <html data-js-errors="..."> on any error, and Plotly leaves
an <svg class="main-svg"> with drawn traces in each figure it plotted.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import pytest
from test_report import build_experiment

from db.results import experiment_results
from db.session import Database
from orchestrator.report import ERROR_RECORDER, build_report, figure_count

CHROMIUM = next((p for p in map(shutil.which, ("chromium", "chromium-browser")) if p), None)
# Skipped on a laptop without Chromium; in CI (CI=true), where .ci/run installs it, a missing one fails.
pytestmark = pytest.mark.skipif(
    CHROMIUM is None and not os.environ.get("CI"),
    reason="needs a chromium binary (Debian's `chromium` package; .ci/run installs it)",
)
VOID = {"area", "base", "br", "col", "embed", "hr", "img", "input", "link", "meta", "source", "track", "wbr"}


def dump_dom(page: Path, profile: Path) -> tuple[str, str]:
    """The page's DOM after its scripts ran, and Chromium's log (console messages included)."""
    assert CHROMIUM is not None, "CI=true but no chromium on PATH: .ci/run should have installed it"
    proc = subprocess.run(
        [
            CHROMIUM,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            f"--user-data-dir={profile}",
            "--enable-logging=stderr",
            "--v=0",
            "--window-size=1400,2000",
            "--virtual-time-budget=10000",
            "--dump-dom",
            page.as_uri(),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout, proc.stderr


class Plots(HTMLParser):
    """Collects <html>'s attributes, and per Plotly figure div the classes and tags found inside it."""

    def __init__(self) -> None:
        super().__init__()
        self.root: dict[str, str | None] = {}
        self.body: dict[str, str | None] = {}
        self.figures: list[dict[str, set[str]]] = []
        self.band_buttons: dict[str, str] = {}
        """data-band → class of the band switch's buttons"""
        self._open: list[dict[str, set[str]] | None] = []

    def _inside(self, tag: str, classes: set[str]) -> None:
        for fig in self._open:
            if fig is not None:
                fig["classes"] |= classes
                fig["tags"].add(tag)

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = dict(attrs)
        if tag == "html":
            self.root = a
        elif tag == "body":
            self.body = a
        classes = set((a.get("class") or "").split())
        if tag == "button" and a.get("data-band"):
            self.band_buttons[a["data-band"] or ""] = a.get("class") or ""
        self._inside(tag, classes)
        if tag in VOID:
            return
        fig = None
        if "plotly-graph-div" in classes:
            fig = {"id": {a.get("id") or "?"}, "classes": set(), "tags": set()}
            self.figures.append(fig)
        self._open.append(fig)

    def handle_startendtag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self._inside(tag, set((dict(attrs).get("class") or "").split()))

    def handle_endtag(self, tag: str) -> None:
        if tag not in VOID and self._open:
            self._open.pop()


def drew(fig: dict[str, set[str]]) -> bool:
    c, tags = fig["classes"], fig["tags"]
    if "main-svg" not in c:
        return False
    lines_or_marks = "trace" in c and bool({"js-line", "point"} & c)
    heatmap = "hm" in c and "image" in tags
    return lines_or_marks or heatmap


def test_report_runs_without_errors_and_draws_every_figure(db: Database, tmp_path: Path) -> None:
    build_experiment(db)
    with db.session() as s:
        page = build_report(experiment_results(s, "synthetic"), reps=500)
    # as a reader would: hide the first configuration of the first plot (a legend click), then switch
    # the bands to the std over seeds; the page notes the first plot's trace visibility afterwards
    click = """<script>
window.addEventListener("load", function () {
  var gd = document.getElementById("figure-1");
  Plotly.restyle(gd, {visible: "legendonly"}, [gd.layout.meta.bands.indexOf("line")]);
  showBands("seeds");
  setTimeout(function () {
    var visible = gd.data.map(function (t) { return t.visible; });
    document.body.setAttribute("data-visible", JSON.stringify(visible));
  }, 100);
});
</script>"""
    path = tmp_path / "report.html"
    path.write_text(page.replace("</body>", click + "</body>"), encoding="utf-8")

    dom, log = dump_dom(path, tmp_path / "profile")
    parsed = Plots()
    parsed.feed(dom)
    assert "data-js-errors" not in parsed.root, parsed.root.get("data-js-errors")
    assert "Uncaught" not in log, [line for line in log.splitlines() if "Uncaught" in line]
    assert len(parsed.figures) == figure_count(page) == 7
    not_drawn = [sorted(f["id"]) for f in parsed.figures if not drew(f)]
    assert not not_drawn, f"figures with no plot drawn: {not_drawn}"
    assert parsed.band_buttons == {"episodes": "", "seeds": "active"}
    # per configuration: episodes band, seeds band, line; the hidden one stays hidden
    assert json.loads(parsed.body["data-visible"] or "") == [
        False,
        "legendonly",
        "legendonly",
        False,
        True,
        True,
    ]


def test_the_error_check_catches_errors(tmp_path: Path) -> None:
    """The check above is only as good as the recorder: a throwing page must be caught."""
    path = tmp_path / "bad.html"
    path.write_text(
        f"<!DOCTYPE html><html><head><script>{ERROR_RECORDER}</script></head>"
        "<body><div class='plotly-graph-div' id='f'></div><script>notAFunction();</script></body></html>"
    )
    dom, log = dump_dom(path, tmp_path / "profile")
    parsed = Plots()
    parsed.feed(dom)
    assert "notAFunction" in (parsed.root.get("data-js-errors") or "")
    assert "Uncaught" in log
    assert [drew(f) for f in parsed.figures] == [False]
