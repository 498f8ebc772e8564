"""Canonical target env names: `base?key=value&key=value`, keys sorted.

Names become paths in the snapshot store and keys in the database, so the same env has exactly one
name and a name can never escape a directory.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from workers.envs.errors import EnvParamError, shown
from workers.envs.params import (
    GYM_ALIASES,
    GYM_ID_SHAPE,
    ParamValue,
    base_name,
    format_number,
    param_specs,
    unknown_env,
    validate_params,
)

_ALLOWED = re.compile(r"[A-Za-z0-9_.=?&-]+")
MAX_NAME_LENGTH = 200


@dataclass(frozen=True)
class TargetSpec:
    """A validated target env: a base env and its parameters, sorted by key."""

    base: str
    """Base env: "hopper" or "humanoid"."""
    params: tuple[tuple[str, ParamValue], ...]
    """(key, value) pairs sorted by key, values validated and coerced (floats or choice strings)."""

    @property
    def name(self) -> str:
        """The canonical name, e.g. "hopper?gravity_scale=1.5&torso_mass=6"."""
        if not self.params:
            return self.base
        query = "&".join(f"{k}={_format_value(v)}" for k, v in self.params)
        return f"{self.base}?{query}"

    def as_dict(self) -> dict[str, ParamValue]:
        """The parameters as a plain dict."""
        return dict(self.params)


def _format_value(value: ParamValue) -> str:
    return value if isinstance(value, str) else format_number(value)


def target_spec(base: str, params: Mapping[str, Any]) -> TargetSpec:
    """Validate `params` for `base` (a base env or its Gymnasium id, `Hopper-v5`) and build its
    TargetSpec; raises EnvParamError."""
    if not isinstance(base, str):
        raise EnvParamError(f"env must be a string (got {shown(base)})")
    base = base_name(base)
    coerced = validate_params(base, dict(params))
    spec = TargetSpec(base=base, params=tuple(sorted(coerced.items())))
    _check_name_chars(spec.name)
    return spec


def canonical_name(base: str, params: Mapping[str, Any]) -> str:
    """The canonical name of `base` with `params`; raises EnvParamError."""
    return target_spec(base, params).name


def parse_target(name: str) -> TargetSpec:
    """Parse a target name such as "hopper?torso_mass=6&gravity_scale=1.5"; raises EnvParamError.

    Keys may come in any order and numbers in any decimal form, and the base may be given by its
    Gymnasium id (`Hopper-v5?torso_mass=6`, `orch/Hopper-v5`); `.name` of the result is canonical.
    """
    if not isinstance(name, str):
        raise EnvParamError(f"target env name must be a string (got {shown(name)})")
    given, sep, query = name.partition("?")
    base = GYM_ALIASES.get(given, given)
    if base == given and GYM_ID_SHAPE.fullmatch(given):  # `orch/Hopper-v4`: say what it is near
        raise unknown_env(given)
    _check_name_chars(base + sep + query, shown_as=name)
    param_specs(base)  # unknown base: a clear error before looking at parameters
    params: dict[str, str] = {}
    if sep:
        if not query:
            raise EnvParamError(f"{base}: empty parameter list in {name!r}")
        for item in query.split("&"):
            key, eq, value = item.partition("=")
            if not key or not eq or not value or "=" in value:
                raise EnvParamError(f"{base}: malformed parameter {item!r} in {name!r}")
            if key in params:
                raise EnvParamError(f"{base}: parameter {key!r} given twice in {name!r}")
            params[key] = value
    return target_spec(base, params)


def _check_name_chars(name: str, *, shown_as: str | None = None) -> None:
    """EnvParamError unless `name` may be a path in the store; messages show `shown_as` (what was
    written, where a Gymnasium id stood for the base) or else `name`."""
    text = name if shown_as is None else shown_as
    if not name:
        raise EnvParamError("target env name is empty")
    if len(name) > MAX_NAME_LENGTH:
        raise EnvParamError(f"target env name longer than {MAX_NAME_LENGTH} characters: {text[:60]!r}...")
    if ".." in name or not _ALLOWED.fullmatch(name):
        raise EnvParamError(
            f"target env name {text!r} may only use letters, digits and _ . = ? & - (no '..')"
        )
