"""The strict reading that grid and tune files share: the file, its YAML mapping, unknown keys, checked
values, the name and description, and the algorithms this version trains. Every error is a SpecError
naming the file and the key."""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

from orchestrator.errors import SpecError
from workers import strict_yaml

NAME_RE = re.compile(r"[A-Za-z0-9_-]{1,128}")
"""experiment and group names (matched whole: `fullmatch`)"""


def read_file(path: str | Path, kind: str) -> str:
    """The text of the `kind` file ("grid", "tune") at `path`; SpecError naming the file when it cannot
    be read (the reason shortened: an OS error can quote a long path)."""
    shown = str(path)
    try:
        return Path(path).read_text()
    except FileNotFoundError:
        raise SpecError(shown, None, "no such file", hint="check the path") from None
    except IsADirectoryError:
        raise SpecError(shown, None, f"is a directory, not a {kind} file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SpecError(shown, None, f"cannot read: {strict_yaml.shorten(str(exc), 200)}") from None


def read_mapping(text: str, path: str, keys: Iterable[str], shape: str) -> dict[str, Any]:
    """The file's top-level mapping, read strictly (no aliases, no key twice, bounded nesting), with no
    key outside `keys`; `shape` says what the file must be when it is not a mapping."""
    try:
        raw = strict_yaml.load(text)
    except strict_yaml.StrictYAMLError as exc:
        raise SpecError(path, None, f"malformed YAML: {exc}") from None
    if not isinstance(raw, dict):
        raise SpecError(path, None, shape)
    refuse_unknown(raw, set(keys), path, "")
    return raw


def refuse_unknown(
    d: Mapping[str, Any], allowed: set[str] | Mapping[str, Any] | tuple[str, ...], path: str, prefix: str
) -> None:
    """SpecError for the first key of `d` not in `allowed`, with the nearest known one; the hint lists
    the known keys sorted, or in the order a tuple gives them."""
    for k in d:
        if k not in allowed:
            options = ", ".join(allowed if isinstance(allowed, tuple) else sorted(allowed))
            shown = strict_yaml.shorten(str(k), 60)
            nearest = strict_yaml.nearest(k, allowed)
            raise SpecError(
                path,
                f"{prefix}{shown}",
                f"unknown key; did you mean {nearest}?" if nearest else "unknown key",
                hint=f"known keys: {options}",
            )


def check_value(check: Callable[[Any], Any], value: Any, path: str, key: str) -> Any:
    """`check(value)`, its ValueError a SpecError naming `key`."""
    try:
        return check(value)
    except ValueError as exc:
        raise SpecError(path, key, str(exc)) from None


def boolean(value: Any, path: str, key: str) -> bool:
    if not isinstance(value, bool):
        raise SpecError(path, key, f"must be true or false (got {strict_yaml.quoted(value)})")
    return value


def header(raw: Mapping[str, Any], path: str) -> tuple[str, str]:
    """The file's name (an experiment's) and description."""
    name = raw.get("name")
    if name is None:
        raise SpecError(path, "name", "missing (letters, digits, - and _ only)")
    if not isinstance(name, str) or not NAME_RE.fullmatch(name):
        raise SpecError(
            path, "name", f"must be 1-128 letters, digits, - or _ (got {strict_yaml.quoted(name)})"
        )
    description = raw.get("description") or ""
    if not isinstance(description, str):
        raise SpecError(path, "description", "must be a string")
    return name, description


def refuse_unavailable(algorithms: Iterable[Any], available: tuple[str, ...], path: str, key: str) -> None:
    """SpecError at `key` for the first of `algorithms` this version does not train."""
    for a in algorithms:
        if a not in available:
            raise SpecError(
                path,
                key,
                f"{a!r} is not available in this version",
                hint=f"available: {', '.join(available)}",
            )
