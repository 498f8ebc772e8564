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


SPREAD_DIGITS = 2
"""significant digits of a standard deviation shown beside its mean"""


def fmt_pm(mean: float | None, std: float | None, digits: int = DIGITS) -> str:
    """ "mean ± std" written to one decimal place (`fmt_spread`): 2903 ± 12, 239.0 ± 0.6, 300 ± 10."""
    shown_mean, shown_std = fmt_spread(mean, std, digits=digits)
    return f"{shown_mean} ± {shown_std}"


def fmt_spread(mean: float | None, *spreads: float | None, digits: int = DIGITS) -> list[str]:
    """A mean and its spreads (standard deviations) to one common decimal place: that of the smallest
    spread's second significant digit, but no finer than the mean's `digits` significant digits (the
    usual rule for a value and its uncertainty: never "239 ± 0.5939"). A missing or zero spread leaves
    the numbers as `fmt` writes them."""
    finite = [abs(s) for s in spreads if s is not None and math.isfinite(s) and s != 0]
    if mean is None or not math.isfinite(mean) or not finite:
        return [fmt(mean, digits), *(fmt(s, digits) for s in spreads)]
    place = SPREAD_DIGITS - 1 - math.floor(math.log10(min(finite)))
    if mean != 0:
        place = min(place, digits - 1 - math.floor(math.log10(abs(mean))))
    place = max(place, 0)
    return [_fixed(mean, place), *(_fixed(s, place) if s is not None else fmt(s) for s in spreads)]


def _fixed(x: float, places: int) -> str:
    if not math.isfinite(x):
        return "—"
    text = f"{x:,.{places}f}" if abs(x) >= 10**DIGITS else f"{x:.{places}f}"  # separators as `fmt`'s
    return text[1:] if text.startswith("-") and float(text.replace(",", "")) == 0 else text


def fmt_count(n: int | float) -> str:
    """A count of things (steps, episodes): a whole number with thousands separators."""
    return f"{round(n):,}"
