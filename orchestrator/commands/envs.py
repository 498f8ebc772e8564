"""`orch envs`: the base envs, their parameters, the named target sets; `--render DIR` for PNGs."""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

import typer
from rich.console import Console

from orchestrator.commands.common import fail, out_console, print_json
from orchestrator.commands.tables import print_table
from workers.config import ADVERSARY_FORCE_RANGE
from workers.envs import describe
from workers.envs.registry import format_default
from workers.envs.sets import TargetSet, default_sets_dir, read_target_sets


def envs_command(
    render: Path | None = typer.Option(
        None,
        "--render",
        help="Write one PNG per named target into this directory (headless).",
    ),
    json_output: bool = typer.Option(False, "--json", help="Print one JSON document instead."),
) -> None:
    """List target env names: base envs, their parameters with defaults and ranges, named sets."""
    sets_dir = default_sets_dir()
    try:
        sets = read_target_sets(sets_dir)
    except ValueError as e:
        raise fail(str(e), code=2) from None
    if render is not None:
        _render(sets, render)
        return
    if json_output:
        print_json(_document(sets, sets_dir))
        return
    _print_tables(out_console(), sets, sets_dir)


def _document(sets: list[TargetSet], sets_dir: Path) -> dict[str, Any]:
    return {
        "name_format": "base?key=value&key=value (keys sorted)",
        "envs": [info.as_dict() for info in describe()],
        "target_sets_dir": str(sets_dir),
        "target_sets": [
            {"name": s.name, "description": s.description, "targets": list(s.names)} for s in sets
        ],
    }


def _print_tables(console: Console, sets: list[TargetSet], sets_dir: Path) -> None:
    """The envs' parameters and the named sets: tables that fit the terminal, plain text when piped."""
    rows = []
    for info in describe():
        rows.append([info.name, "", "", "", "", f"Gymnasium {info.gym_id}"])
        for p in info.params:
            default = shown_default(p.default) + (f" {p.unit}" if p.unit and p.default is not None else "")
            valid = p.valid_range + (f" {p.unit}" if p.unit else "")
            meaning = f"{p.doc} (range: {p.why})" if p.why else p.doc
            rows.append([info.name, p.name, p.type, default, valid, meaning])
        rows.append(
            [
                info.name,
                "adversary",
                f"{info.adversary_dim}-D force",
                f"{shown_default(info.adversary_default_max_force)} N",
                ADVERSARY_FORCE_RANGE.text.removesuffix(" or null") + " N",
                info.adversary_doc,
            ]
        )
    print_table(
        console,
        ["env", "parameter", "type", "default", "valid", "meaning"],
        rows,
        title="Base envs and parameters (name: base?key=value&key=value, keys sorted)",
    )
    console.print("", markup=False)
    if not sets:
        console.print(f"no target sets in {sets_dir}", markup=False)
        return
    print_table(
        console,
        ["set", "targets", "description"],
        [[s.name, ", ".join(s.names), s.description] for s in sets],
        title=f"Named target sets ({sets_dir})",
    )


def shown_default(value: float | str | None) -> str:
    """A default as a person reads it: at most 5 significant digits (3.6652 kg, as the README's tables
    write it, not 3.6651914291880923), whole numbers without a decimal point, none as "-"."""
    if isinstance(value, float) and math.isfinite(value) and not value.is_integer():
        return f"{value:.5g}"
    return format_default(value)


def _render(sets: list[TargetSet], out_dir: Path) -> None:
    from workers.envs.render import NoGLBackendError, png_filename, render_targets

    names = list(dict.fromkeys(["hopper", "humanoid", *(n for s in sets for n in s.names)]))
    try:
        render_targets(names, out_dir)
    except NoGLBackendError as e:
        raise fail(str(e), code=1) from None
    for name in names:
        sys.stdout.write(f"{name}\t{out_dir / png_filename(name)}\n")
