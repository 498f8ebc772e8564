"""The parameters of each base env: type, default, valid range and meaning.

Pure data and validation, no MuJoCo: grid validation imports this to fail at `orch submit`.
"""

from __future__ import annotations

import difflib
import math
import re
from dataclasses import dataclass
from typing import Any, Literal

from workers import strict_yaml
from workers.envs.errors import EnvParamError
from workers.envs.errors import shown as _shown

ParamValue = float | str

# Decimal numbers only: no "nan", "inf", "1_000" or hex, which float() would accept.
_NUMBER = re.compile(r"-?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?")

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
    maximum: float | None = None
    """Upper bound (inclusive)."""
    choices: tuple[str, ...] = ()
    unit: str = ""
    why: str = ""
    """What physical or practical reason sets the bounds."""
    integer: bool = False
    """A count: whole numbers only."""

    @property
    def valid_range(self) -> str:
        """Human-readable valid range, e.g. "(0, 100]" or "tall | short"."""
        if self.kind == "choice":
            return " | ".join(self.choices)
        lo = "-inf" if self.minimum is None else format_number(self.minimum)
        hi = "inf" if self.maximum is None else format_number(self.maximum)
        left = "[" if self.min_inclusive and self.minimum is not None else "("
        right = "]" if self.maximum is not None else ")"
        return f"{left}{lo}, {hi}{right}"

    def coerce(self, base: str, value: Any) -> ParamValue:
        """Validate `value` (a number, or a string from a name or YAML) and return it typed."""
        if self.kind == "choice":
            if not isinstance(value, str) or value not in self.choices:
                raise EnvParamError(
                    f"{base}: {self.name} must be one of {', '.join(self.choices)} (got {_shown(value)})"
                )
            return value
        number = _to_float(value)
        if number is None:
            raise EnvParamError(f"{base}: {self.name} must be a number (got {_shown(value)})")
        too_small = self.minimum is not None and (
            number < self.minimum if self.min_inclusive else number <= self.minimum
        )
        too_large = self.maximum is not None and number > self.maximum
        if self.integer and not number.is_integer():
            raise EnvParamError(f"{base}: {self.name} must be a whole number (got {format_number(number)})")
        if too_small or too_large:
            unit = f" {self.unit}" if self.unit else ""
            raise EnvParamError(
                f"{base}: {self.name} must be in {self.valid_range}{unit} (got {format_number(number)})"
            )
        return number


def _to_float(value: Any) -> float | None:
    if isinstance(value, bool):  # YAML `true` is not a mass
        return None
    try:
        if isinstance(value, int | float):
            number = float(value)
        elif isinstance(value, str) and _NUMBER.fullmatch(value.strip()):
            number = float(value.strip())
        else:
            return None
    except OverflowError:  # an int too large for a float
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
    maximum=10.0,
    why="0 is weightless; 10 g is four times Jupiter's, past which no v5 controller can stand",
)
MAX_EPISODE_STEPS = "max_episode_steps"
"""the parameter that sets an env's time limit (Gymnasium's TimeLimit), not its physics"""
_TIME_LIMIT = ParamSpec(
    name=MAX_EPISODE_STEPS,
    kind="float",
    doc="time limit of an episode in steps (v5: 1000; the thesis truncates at its 2048-step horizon)",
    default=1000.0,
    minimum=1.0,
    maximum=1e6,
    unit="steps",
    why="an episode ends by time at most once per 10^6 steps: past that it is one endless episode",
    integer=True,
)
_FRICTION_WHY = "0 is frictionless; real dry contacts are below 2 (rubber on concrete ~1): 10 is far past any"

PARAMS: dict[str, tuple[ParamSpec, ...]] = {
    "hopper": (
        ParamSpec(
            name="friction",
            kind="float",
            doc="tangential friction of every contact with the floor (the v5 foot-floor contact has 2)",
            default=2.0,
            minimum=0.0,
            maximum=10.0,
            why=_FRICTION_WHY,
        ),
        _GRAVITY,
        _TIME_LIMIT,
        ParamSpec(
            name="torso_mass",
            kind="float",
            doc="torso mass in kg; its inertia scales with it",
            default=HOPPER_TORSO_MASS,
            minimum=0.01,
            maximum=100.0,
            unit="kg",
            why=(
                "the thesis sweeps 1-8 kg; 100 kg is six whole Hoppers (15.8 kg); under 0.01 kg "
                "(1/500 of the foot) the contact solver loses precision"
            ),
        ),
    ),
    "humanoid": (
        ParamSpec(
            name="delivery_mass",
            kind="float",
            doc="mass of a 15 cm box held in the right hand (absent: no box; thesis uses 5)",
            minimum=0.01,
            maximum=100.0,
            unit="kg",
            why="the thesis carries 5 kg; 100 kg is more than twice the Humanoid (42 kg), 0.01 kg is no load",
        ),
        ParamSpec(
            name="friction",
            kind="float",
            doc="tangential friction of every contact with the floor (v5: 1)",
            default=1.0,
            minimum=0.0,
            maximum=10.0,
            why=_FRICTION_WHY,
        ),
        _GRAVITY,
        _TIME_LIMIT,
        ParamSpec(
            name="morphology",
            kind="choice",
            doc="tall: one upper-waist segment added; short: removed (absent: standard)",
            choices=("tall", "short"),
            why="the thesis's two morphology variants",
        ),
    ),
}


GYM_NAMESPACE = "orch"
"""the Gymnasium namespace of the suite's own ids (`orch/Hopper-v5`, registered by workers.envs.gym_ids)"""
GYM_IDS: dict[str, str] = {"hopper": "Hopper-v5", "humanoid": "Humanoid-v5"}
"""the Gymnasium task each base env edits"""
GYM_ALIASES: dict[str, str] = {
    alias: base for base, gym_id in GYM_IDS.items() for alias in (gym_id, f"{GYM_NAMESPACE}/{gym_id}")
}
"""Gymnasium ids a name may use for its base: `Hopper-v5` and `orch/Hopper-v5` are `hopper`"""
GYM_ID_SHAPE = re.compile(r"[A-Za-z][A-Za-z0-9_]*/[A-Za-z0-9_-]+-v[0-9]+")
"""a namespaced Gymnasium id (`orch/Hopper-v4`): an unknown one is an unknown env, not a bad character"""


def base_name(name: object) -> str:
    """The base env `name` names: a base ("hopper") or one of its Gymnasium ids ("Hopper-v5",
    "orch/Hopper-v5"); EnvParamError naming the nearest known base otherwise."""
    if isinstance(name, str) and name in PARAMS:
        return name
    if isinstance(name, str) and name in GYM_ALIASES:
        return GYM_ALIASES[name]
    raise unknown_env(name)


def unknown_env(name: object) -> EnvParamError:
    """The error for an env name that is no base env: the known ones, and the nearest if one is near."""
    message = f"unknown env {_shown(name)} (known: {', '.join(sorted(PARAMS))})"
    nearest = nearest_base(name)
    return EnvParamError(f"{message}; did you mean {nearest}?" if nearest else message)


def nearest_base(name: object) -> str | None:
    """The base env whose name or Gymnasium id is closest to `name` (case aside), if any is close."""
    if not isinstance(name, str) or len(name) > 100:
        return None
    spellings = {base: base for base in PARAMS} | GYM_ALIASES
    spellings = {spelling.lower(): base for spelling, base in spellings.items()}
    close = difflib.get_close_matches(name.lower(), list(spellings), n=1, cutoff=0.6)
    return spellings[close[0]] if close else None


def param_specs(base: str) -> dict[str, ParamSpec]:
    """The parameters of `base` by name; EnvParamError for an unknown base."""
    if base not in PARAMS:
        raise unknown_env(base)
    return {p.name: p for p in PARAMS[base]}


def validate_params(base: str, params: dict[str, Any]) -> dict[str, ParamValue]:
    """Check every key and value of `params` for `base`; return the coerced values."""
    specs = param_specs(base)
    out: dict[str, ParamValue] = {}
    for key, value in params.items():
        if not isinstance(key, str) or key not in specs:
            nearest = strict_yaml.nearest(key, specs)
            raise EnvParamError(
                f"{base}: unknown parameter {_shown(key)} (known: {', '.join(sorted(specs))})"
                + (f"; did you mean {nearest}?" if nearest else "")
            )
        out[key] = specs[key].coerce(base, value)
    return out
