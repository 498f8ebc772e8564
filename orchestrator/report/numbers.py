"""How the report writes numbers: one rule for every table cell, heatmap label and hover text."""

from __future__ import annotations

import math

DIGITS = 4
"""significant digits of a return, a loss or an area"""


def fmt(x: float | None, digits: int = DIGITS) -> str:
    """`digits` significant digits; from 10^digits on, a whole number with thousands separators.

    None, nan and ±inf are "—"; -0 is "0". E.g. 3132.4 → "3132", 12345.6 → "12,346", 0.012345 →
    "0.01235", 444.44 → "444.4".
    """
    if x is None or not math.isfinite(x):
        return "—"
    text = f"{x:.{digits}g}" if abs(x) < 10**digits else f"{x:,.0f}"
    return "0" if text in ("-0", "-0.0") else text


def fmt_pm(mean: float | None, std: float | None, digits: int = DIGITS) -> str:
    """ "mean ± std", each with `digits` significant digits (as the thesis's tables: 2903 ± 11.74)."""
    return f"{fmt(mean, digits)} ± {fmt(std, digits)}"


def fmt_count(n: int | float) -> str:
    """A count of things (steps, episodes): a whole number with thousands separators."""
    return f"{round(n):,}"
