"""YAML for files people write by hand (grids, target sets): no aliases, no duplicate keys, bounded depth.

`yaml.safe_load` accepts an alias bomb (a few hundred bytes that expand to gigabytes), takes the last
of two equal keys without a word, and raises RecursionError or MemoryError on deep nesting. `load`
refuses each of these with a `StrictYAMLError` whose message is one line with the line number.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable
from typing import Any

import yaml
from yaml.nodes import MappingNode, Node

MAX_DEPTH = 64
"""nesting of mappings and lists: a grid needs 4"""
MAX_SHOWN = 80


class StrictYAMLError(ValueError):
    """The text is not YAML this project reads; the message is one line."""


def shorten(text: str, limit: int = MAX_SHOWN) -> str:
    """`text` on one line, cut to `limit` characters."""
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def quoted(value: object) -> str:
    """A value as an error message quotes it: its repr on one line, cut to 60 characters."""
    return shorten(repr(value), 60)


def nearest(word: object, known: Iterable[str]) -> str | None:
    """The known name closest to a mistyped `word` (`cilp` -> `clip`, case aside), if one is close."""
    if not isinstance(word, str) or len(word) > 100:
        return None
    spellings = {k.lower(): k for k in known}
    close = difflib.get_close_matches(word.lower(), list(spellings), n=1, cutoff=0.6)
    return spellings[close[0]] if close else None


class _Loader(yaml.SafeLoader):
    _depth = 0

    def compose_node(self, parent: Node | None, index: Any) -> Node:
        if self.check_event(yaml.AliasEvent):
            mark = self.peek_event().start_mark
            raise StrictYAMLError(
                f"line {mark.line + 1}: aliases (*name) are not allowed; write the value out"
            )
        self._depth += 1
        try:
            if self._depth > MAX_DEPTH:
                mark = self.peek_event().start_mark
                raise StrictYAMLError(f"line {mark.line + 1}: nested more than {MAX_DEPTH} levels deep")
            # a Node (or an error); types-PyYAML's stubs before 6.0.12.20261223 said Node | None
            composed: Any = super().compose_node(parent, index)
            return composed
        finally:
            self._depth -= 1

    def construct_mapping(self, node: MappingNode, deep: bool = False) -> dict[Any, Any]:
        first: dict[Any, int] = {}
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = self.construct_object(key_node, deep=True)
            line = key_node.start_mark.line + 1
            try:
                earlier = first.get(key)
            except TypeError:
                continue  # unhashable: the base constructor reports it
            if earlier is not None:
                raise StrictYAMLError(
                    f"line {line}: duplicate key {shorten(repr(key))} (first given at line {earlier})"
                )
            first[key] = line
        return super().construct_mapping(node, deep=deep)


def load(text: str) -> Any:
    """Parse `text`; StrictYAMLError (one line, with the line number where known) if it is refused."""
    try:
        return yaml.load(text, Loader=_Loader)
    except StrictYAMLError:
        raise
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        problem = getattr(exc, "problem", None) or "invalid YAML"
        raise StrictYAMLError(f"{where}{shorten(problem)}") from None
    except (ValueError, RecursionError, MemoryError) as exc:  # e.g. an int of more than 4300 digits
        raise StrictYAMLError(f"cannot read: {shorten(str(exc))}") from None
