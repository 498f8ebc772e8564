"""The base envs, `make` and `describe`."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

from workers.envs.errors import EnvParamError
from workers.envs.names import TargetSpec, parse_target
from workers.envs.params import GYM_IDS, MAX_EPISODE_STEPS, PARAMS, ParamSpec, ParamValue, format_number

if TYPE_CHECKING:
    import gymnasium

# Only `make` needs MuJoCo and Gymnasium: grid validation imports this module without them.


@dataclass(frozen=True)
class AdversarySpec:
    """Where and how hard the adversary of a base env pushes."""

    body: str
    """Body the force acts on (at its centre of mass, in world coordinates)."""
    axes: tuple[int, ...]
    """World axes (0=x, 1=y, 2=z) of the force components, one per adversary action dimension."""
    default_max_force: float
    """Default bound of each force component, in newtons."""
    doc: str
    bodies: tuple[str, ...] = ()
    """Bodies `adversary_body` may name instead of `body` (the default is one of them)."""

    @property
    def dim(self) -> int:
        """Adversary action dimension."""
        return len(self.axes)


@dataclass(frozen=True)
class BaseEnv:
    """A base env: the Gymnasium task it edits and its adversary."""

    name: str
    gym_id: str
    entry_point: str
    adversary: AdversarySpec


BASES: dict[str, BaseEnv] = {
    "hopper": BaseEnv(
        name="hopper",
        gym_id=GYM_IDS["hopper"],
        entry_point="workers.envs.hopper:TargetHopperEnv",
        adversary=AdversarySpec(
            body="foot",
            axes=(0, 2),
            default_max_force=5.0,
            doc=(
                "2-D (x, z) force on the foot. Bound 5 N as in the original RARL code (which pushed "
                "the torso): ~3% of the v5 hopper's weight (15.8 kg), ~10% of the foot's (5.3 kg)."
            ),
            bodies=("torso", "thigh", "leg", "foot"),
        ),
    ),
    "humanoid": BaseEnv(
        name="humanoid",
        gym_id=GYM_IDS["humanoid"],
        entry_point="workers.envs.humanoid:TargetHumanoidEnv",
        adversary=AdversarySpec(
            body="torso",
            axes=(0, 1, 2),
            default_max_force=13.0,
            doc=(
                "3-D force on the torso. Bound 13 N: the same fraction of body weight as the "
                "hopper's 5 N (~3% of the v5 humanoid's 42 kg)."
            ),
            bodies=("torso", "lwaist", "pelvis"),
        ),
    ),
}


def adversary_bodies(name: str) -> tuple[str, ...]:
    """The bodies an adversary of env `name` (a target name; its base decides) may push."""
    return BASES[parse_target(name).base].adversary.bodies


def _time_limit(target: TargetSpec, max_episode_steps: int | None) -> int | None:
    """The episode time limit of `target` built with `max_episode_steps` (None: the v5 task's)."""
    named = target.as_dict().get(MAX_EPISODE_STEPS)
    if max_episode_steps is not None and not (
        isinstance(max_episode_steps, int)
        and not isinstance(max_episode_steps, bool)
        and max_episode_steps >= 1
    ):
        raise EnvParamError(
            f"{target.base}: max_episode_steps must be a positive integer (got {max_episode_steps!r})"
        )
    if named is not None and max_episode_steps is not None and int(float(named)) != max_episode_steps:
        raise EnvParamError(
            f"{target.name} has a time limit of its own: max_episode_steps={max_episode_steps} "
            "cannot change it"
        )
    return int(float(named)) if named is not None else max_episode_steps


def make(
    name: str,
    *,
    adversary: bool = False,
    adversary_max_force: float | None = None,
    adversary_body: str | None = None,
    max_episode_steps: int | None = None,
    render_mode: str | None = None,
) -> gymnasium.Env:
    """The target env `name`, wrapped exactly as `gymnasium.make` wraps its v5 base.

    `max_episode_steps`: the time limit (None: the v5 task's, 1000). With `adversary=True` the action
    is (protagonist action, adversary action), see `AdversaryWrapper`; `adversary_max_force`
    (newtons) and `adversary_body` (one of `adversary_bodies(name)`) default per base env and are
    ignored otherwise. Raises EnvParamError for a bad name, body, force or limit.
    """
    import gymnasium

    from workers.envs.adversary import AdversaryWrapper

    target = parse_target(name)
    base = BASES[target.base]
    env_spec = dataclasses.replace(
        gymnasium.spec(base.gym_id),
        entry_point=base.entry_point,
        kwargs={"target": target.name},
    )
    env = gymnasium.make(
        env_spec, render_mode=render_mode, max_episode_steps=_time_limit(target, max_episode_steps)
    )
    if not adversary:
        return env
    force = base.adversary.default_max_force if adversary_max_force is None else adversary_max_force
    if not force >= 0.0:
        raise EnvParamError(f"{target.base}: adversary_max_force must be >= 0 (got {force!r})")
    pushed = base.adversary
    if adversary_body is not None:
        if adversary_body not in pushed.bodies:
            raise EnvParamError(
                f"{target.base}: adversary_body must be one of {', '.join(pushed.bodies)} "
                f"(got {adversary_body!r})"
            )
        pushed = dataclasses.replace(pushed, body=adversary_body)
    return AdversaryWrapper(env, pushed, force)


@dataclass(frozen=True)
class ParamInfo:
    """One parameter of a base env, for `orch envs`."""

    name: str
    type: str
    default: ParamValue | None
    valid_range: str
    doc: str
    unit: str
    why: str
    """what sets the bounds of `valid_range`"""


@dataclass(frozen=True)
class EnvInfo:
    """A base env, for `orch envs`."""

    name: str
    gym_id: str
    params: tuple[ParamInfo, ...]
    adversary_dim: int
    adversary_body: str
    adversary_default_max_force: float
    adversary_doc: str

    def as_dict(self) -> dict[str, object]:
        """Plain JSON-able dict."""
        return dataclasses.asdict(self)


def _param_info(p: ParamSpec) -> ParamInfo:
    return ParamInfo(
        name=p.name,
        type="number" if p.kind == "float" else "choice",
        default=p.default,
        valid_range=p.valid_range,
        doc=p.doc,
        unit=p.unit,
        why=p.why,
    )


def describe() -> list[EnvInfo]:
    """Every base env with its parameters and adversary."""
    return [
        EnvInfo(
            name=b.name,
            gym_id=b.gym_id,
            params=tuple(_param_info(p) for p in PARAMS[b.name]),
            adversary_dim=b.adversary.dim,
            adversary_body=b.adversary.body,
            adversary_default_max_force=b.adversary.default_max_force,
            adversary_doc=b.adversary.doc,
        )
        for b in BASES.values()
    ]


def format_default(value: ParamValue | None) -> str:
    """Default as shown to people: numbers minimal, None as "-"."""
    if value is None:
        return "-"
    return value if isinstance(value, str) else format_number(value)
