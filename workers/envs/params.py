"""The parameters of each base env: type, default, valid range and meaning.

Pure data and validation, no MuJoCo: grid validation imports this to fail at `orch submit`.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any, Literal

from workers.envs.errors import EnvParamError

ParamValue = float | str

# Decimal numbers only: no "nan", "inf", "1_000" or hex, which float() would accept.
_NUMBER = re.compile(r"^-?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")

# Torso mass of the compiled Gymnasium v5 Hopper (MuJoCo >= 2 capsule volume; the thesis's
# Table 5.2 gives 3.53429174 from an older MuJoCo). A test checks it against the model.
HOPPER_TORSO_MASS = 3.6651914291880923


@dataclass(frozen=True)
class ParamSpec:
    """One parameter of a base env."""

    name: str
    kind: Literal["float", "choice"]
    doc: str
    default: ParamValue | None = None
    """Value of the unmodified env; None where absence means "not applied" (e.g. no box)."""
    minimum: float | None = None
    min_inclusive: bool = True
    choices: tuple[str, ...] = ()
    unit: str = ""

    @property
    def valid_range(self) -> str:
        """Human-readable valid range, e.g. "> 0" or "tall | short"."""
        if self.kind == "choice":
            return " | ".join(self.choices)
        if self.minimum is None:
            return "any"
        return f"{'>=' if self.min_inclusive else '>'} {format_number(self.minimum)}"

    def coerce(self, base: str, value: Any) -> ParamValue:
        """Validate `value` (a number, or a string from a name or YAML) and return it typed."""
        if self.kind == "choice":
            if not isinstance(value, str) or value not in self.choices:
                raise EnvParamError(
                    f"{base}: {self.name} must be one of {', '.join(self.choices)} (got {value!r})"
                )
            return value
        number = _to_float(value)
        if number is None:
            raise EnvParamError(f"{base}: {self.name} must be a number (got {value!r})")
        if self.minimum is not None:
            too_small = number < self.minimum if self.min_inclusive else number <= self.minimum
            if too_small:
                raise EnvParamError(
                    f"{base}: {self.name} must be {self.valid_range} (got {format_number(number)})"
                )
        return number


def _to_float(value: Any) -> float | None:
    if isinstance(value, bool):  # YAML `true` is not a mass
        return None
    if isinstance(value, int | float):
        number = float(value)
    elif isinstance(value, str) and _NUMBER.match(value.strip()):
        number = float(value.strip())
    else:
        return None
    return number if math.isfinite(number) else None


def format_number(x: float) -> str:
    """Minimal, stable text for a number: "6" for 6.0, "1.75", "0.5", repr() otherwise.

    "e+" becomes "e" ("1e20"), since "+" is not allowed in names.
    """
    x = float(x)
    if x.is_integer() and abs(x) < 1e15:
        return str(int(x))
    return repr(x).replace("e+", "e")


_GRAVITY = ParamSpec(
    name="gravity_scale",
    kind="float",
    doc="multiplies opt.gravity (1 = Earth, -9.81 m/s^2)",
    default=1.0,
    minimum=0.0,
)

PARAMS: dict[str, tuple[ParamSpec, ...]] = {
    "hopper": (
        ParamSpec(
            name="friction",
            kind="float",
            doc="tangential friction of every contact with the floor (the v5 foot-floor contact has 2)",
            default=2.0,
            minimum=0.0,
        ),
        _GRAVITY,
        ParamSpec(
            name="torso_mass",
            kind="float",
            doc="torso mass in kg; its inertia scales with it",
            default=HOPPER_TORSO_MASS,
            minimum=0.0,
            min_inclusive=False,
            unit="kg",
        ),
    ),
    "humanoid": (
        ParamSpec(
            name="delivery_mass",
            kind="float",
            doc="mass of a 15 cm box held in the right hand (absent: no box; thesis uses 5)",
            minimum=0.0,
            min_inclusive=False,
            unit="kg",
        ),
        ParamSpec(
            name="friction",
            kind="float",
            doc="tangential friction of every contact with the floor (v5: 1)",
            default=1.0,
            minimum=0.0,
        ),
        _GRAVITY,
        ParamSpec(
            name="morphology",
            kind="choice",
            doc="tall: one upper-waist segment added; short: removed (absent: standard)",
            choices=("tall", "short"),
        ),
    ),
}


def param_specs(base: str) -> dict[str, ParamSpec]:
    """The parameters of `base` by name; EnvParamError for an unknown base."""
    if base not in PARAMS:
        raise EnvParamError(f"unknown env {base!r} (known: {', '.join(sorted(PARAMS))})")
    return {p.name: p for p in PARAMS[base]}


def validate_params(base: str, params: dict[str, Any]) -> dict[str, ParamValue]:
    """Check every key and value of `params` for `base`; return the coerced values."""
    specs = param_specs(base)
    out: dict[str, ParamValue] = {}
    for key, value in params.items():
        if not isinstance(key, str) or key not in specs:
            raise EnvParamError(f"{base}: unknown parameter {key!r} (known: {', '.join(sorted(specs))})")
        out[key] = specs[key].coerce(base, value)
    return out
