"""`orch report`: one self-contained HTML page of Plotly figures and tables from experiments' results.

- `data`: the results reshaped into configurations and curves (`prepare`, `combine`), shared numbers;
- `thesis`: the thesis's policy-buffer tables (5.3 and 5.5) as data;
- `figures`: the Plotly figures; `tables`: the HTML tables; `numbers`: how numbers are written;
- `page`: the page, assembled from a list of `Section`s (`DEFAULT_SECTIONS`, `add_section`).

It reads only the read models of `db.results`; every number comes from `orchestrator.analysis`.
"""

from orchestrator.report.data import (
    ALL_TARGETS,
    X_AXES,
    Configuration,
    NothingToReport,
    ReportData,
    combine,
    correlations,
    prepare,
    threshold_areas,
)
from orchestrator.report.page import (
    BAND_SWITCH,
    CSS,
    DEFAULT_SECTIONS,
    ERROR_RECORDER,
    Page,
    Section,
    TableOptions,
    add_section,
    build_report,
    figure_count,
    render,
)

__all__ = [
    "ALL_TARGETS",
    "BAND_SWITCH",
    "CSS",
    "DEFAULT_SECTIONS",
    "ERROR_RECORDER",
    "X_AXES",
    "Configuration",
    "NothingToReport",
    "Page",
    "ReportData",
    "Section",
    "TableOptions",
    "add_section",
    "build_report",
    "combine",
    "correlations",
    "figure_count",
    "prepare",
    "render",
    "threshold_areas",
]
