"""Tables that read: fitted to the terminal, a block per record when a row does not fit, plain when piped.

- On a terminal, a table whose columns fit (wrapping cells only between words) is drawn as a Rich
  table with a rule under its header; headers and values never break inside a word.
- On a terminal too narrow for that, each row is printed as a block of ``column | value`` lines, as
  psql's expanded mode (``\\x``) does.
- When stdout is not a terminal, columns are aligned with spaces, without box drawing, colour or
  truncation, so the output can be read in a log and cut with standard tools.
"""

from __future__ import annotations

import textwrap
from collections.abc import Sequence

from rich import box
from rich.console import Console
from rich.table import Table

GAP = "  "


def plural(n: int, word: str, many: str | None = None) -> str:
    """'1 run', '2 runs', '0 runs' (`many` for irregular plurals)."""
    return f"{n:,} {word if n == 1 else (many or word + 's')}"


def print_table(
    console: Console,
    columns: Sequence[str],
    rows: Sequence[Sequence[str]],
    *,
    title: str | None = None,
    right: Sequence[str] = (),
    expanded: bool | None = None,
    header: bool = True,
) -> None:
    """Print `rows` (already formatted as strings) under `columns` in the form the console suits.

    `right` names columns aligned to the right (numbers); `expanded` forces (True) or forbids (False)
    the one-record-per-block form on a terminal; None chooses it when the table does not fit.
    `header=False` prints no header line: a table of `name  value` rows, whose first column names
    each row (the expanded form then shows each row as `name | value`).
    """
    if title:  # on a line of its own: a long URL in it stays whole
        _line(console, title)
    if not console.is_terminal:
        _print_plain(console, columns, rows, right=right, header=header)
        return
    if expanded is None:
        expanded = bool(columns) and (
            min_width(columns, rows) > console.width or squeezed(columns, rows, console.width)
        )
    if expanded and not header:
        _print_pairs(console, rows)
    elif expanded:
        _print_expanded(console, columns, rows)
    else:
        console.print(_rich_table(columns, rows, right=right, width=console.width, header=header))


def print_text(console: Console, text: str, *, style: str | None = None) -> None:
    """A paragraph: on a terminal wrapped between words to its width, piped one line (never cut)."""
    lines = [text]
    if console.is_terminal:
        lines = textwrap.wrap(text, console.width, break_on_hyphens=False, break_long_words=False) or [""]
    for line in lines:
        console.print(line, markup=False, highlight=False, soft_wrap=True, emoji=False, style=style)


def min_width(columns: Sequence[str], rows: Sequence[Sequence[str]]) -> int:
    """The narrowest a boxed table of these cells can be with cells wrapped only between words."""
    longest = [max(len(w) for w in (name.split() or [""])) for name in columns]
    for row in rows:
        for i, cell in enumerate(row):
            longest[i] = max(longest[i], max((len(w) for w in cell.split()), default=0))
    return sum(longest) + 3 * len(columns) - 3  # three spaces between columns, none at the edges


READABLE = 20
"""a column of long text is not narrowed below this many characters: under it a sentence is a word
per line, and the table is shown one record per block instead"""


def squeezed(columns: Sequence[str], rows: Sequence[Sequence[str]], width: int) -> bool:
    """Whether fitting the table into `width` would narrow a column of long text (READABLE characters
    or more) below READABLE: a sentence cut into a column of single words."""
    natural, widths = _fitted_widths(columns, rows, width)
    return any(w < READABLE <= n for w, n in zip(widths, natural, strict=True))


def _fitted_widths(
    columns: Sequence[str], rows: Sequence[Sequence[str]], width: int
) -> tuple[list[int], list[int]]:
    """(natural widths, widths fitted into `width`): the widest columns give way first, down to their
    longest word, so no word is ever broken."""
    cells = [list(columns), *(list(r) for r in rows)]
    natural = [
        max(len(line) for row in cells for line in (row[i].splitlines() or [""])) for i in range(len(columns))
    ]
    minimum = [max(len(w) for row in cells for w in (row[i].split() or [""])) for i in range(len(columns))]
    widths = list(natural)
    excess = sum(widths) + 3 * len(columns) - 3 - width
    while excess > 0:
        shrinkable = [i for i in range(len(widths)) if widths[i] > minimum[i]]
        if not shrinkable:
            break
        widest = max(shrinkable, key=lambda i: widths[i])
        widths[widest] -= 1
        excess -= 1
    return natural, widths


def _rich_table(
    columns: Sequence[str],
    rows: Sequence[Sequence[str]],
    *,
    right: Sequence[str],
    width: int,
    header: bool = True,
) -> Table:
    """A table with the column widths chosen here (`_fitted_widths`), so Rich never has to break a
    word."""
    _, widths = _fitted_widths(columns, rows, width)
    table = Table(box=box.SIMPLE_HEAD, show_edge=False, pad_edge=False, show_header=header)
    for name, w in zip(columns, widths, strict=True):
        table.add_column(name, justify="right" if name in right else "left", overflow="fold", width=w)
    for row in rows:
        table.add_row(*row)
    return table


def _print_plain(
    console: Console,
    columns: Sequence[str],
    rows: Sequence[Sequence[str]],
    *,
    right: Sequence[str],
    header: bool = True,
) -> None:
    cells = [[_one_line(c) for c in columns]] if header else []
    cells += [[_one_line(c) for c in row] for row in rows]
    if not cells:
        return
    widths = [max(len(r[i]) for r in cells) for i in range(len(columns))]
    for row in cells:
        parts = [
            c.rjust(w) if name in right else c.ljust(w)
            for c, w, name in zip(row, widths, columns, strict=True)
        ]
        _line(console, GAP.join(parts).rstrip())


def _print_expanded(console: Console, columns: Sequence[str], rows: Sequence[Sequence[str]]) -> None:
    label_width = max(len(c) for c in columns)
    value_width = max(console.width - label_width - 3, 16)
    for n, row in enumerate(rows, start=1):
        header = f"-[ RECORD {n} ]"
        _line(console, header + "-" * max(console.width - len(header) - 1, 3))
        for name, value in zip(columns, row, strict=True):
            lines = [
                piece
                for part in (value.splitlines() or [""])
                for piece in (
                    textwrap.wrap(part, value_width, break_on_hyphens=False, break_long_words=False) or [""]
                )
            ]
            _line(console, f"{name.ljust(label_width)} | {lines[0]}".rstrip())
            for more in lines[1:]:
                _line(console, f"{' ' * label_width} | {more}".rstrip())


def _print_pairs(console: Console, rows: Sequence[Sequence[str]]) -> None:
    """`name | value` lines of a header-less table too wide for the terminal, values wrapped at spaces."""
    label_width = max((len(r[0]) for r in rows), default=0)
    value_width = max(console.width - label_width - 3, 16)
    for name, *values in rows:
        value = "  ".join(values)
        lines = [
            piece
            for part in (value.splitlines() or [""])
            for piece in (
                textwrap.wrap(part, value_width, break_on_hyphens=False, break_long_words=False) or [""]
            )
        ]
        _line(console, f"{name.ljust(label_width)} | {lines[0]}".rstrip())
        for more in lines[1:]:
            _line(console, f"{' ' * label_width} | {more}".rstrip())


def _one_line(value: str) -> str:
    return " ".join(value.split("\n"))


def _line(console: Console, text: str) -> None:
    console.print(text, markup=False, highlight=False, soft_wrap=True, emoji=False)
