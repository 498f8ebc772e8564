"""The target suite under Gymnasium ids: `orch/Hopper-v5` and `orch/Humanoid-v5`.

Importing this module registers them, so that

    import workers.envs.gym_ids
    env = gymnasium.make("orch/Hopper-v5", torso_mass=6)

builds exactly what `workers.envs.make(canonical_name("hopper", {"torso_mass": 6}))` builds: the same
edited model, wrappers and time limit (`max_episode_steps` is `gymnasium.make`'s argument, as for any
id). The keyword arguments are the target's parameters, checked by the same code (EnvParamError);
`render_mode` is Gymnasium's. `gymnasium.make("workers.envs.gym_ids:orch/Hopper-v5")` imports this
module itself.

Gymnasium 1.x loads no plugins through entry points (0.26-0.29 did, from `gymnasium.envs`), so the
ids exist once this module is imported.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, cast

import gymnasium
from gymnasium.envs.registration import load_env_creator

from workers.envs.names import canonical_name
from workers.envs.params import GYM_IDS, GYM_NAMESPACE
from workers.envs.registry import BASES


@dataclass(frozen=True)
class TargetCreator:
    """The entry point of one base env's Gymnasium id: its parameters in, the unwrapped env out (the
    wrappers are `gymnasium.make`'s, as for the base's own id)."""

    base: str

    def __call__(self, render_mode: str | None = None, **params: Any) -> gymnasium.Env:
        """The target env of `params` (as `gymnasium.make` passes them), before wrapping."""
        name = canonical_name(self.base, params)
        return self.env_class()(target=name, render_mode=render_mode)

    def env_class(self) -> Callable[..., gymnasium.Env]:
        """The env class `workers.envs.make` builds for the base (imported here: it imports MuJoCo)."""
        return cast(Callable[..., gymnasium.Env], load_env_creator(BASES[self.base].entry_point))

    @property
    def metadata(self) -> dict[str, Any]:
        """The env class's metadata: `gymnasium.make` reads the render modes from it, as it does for
        the class entry point of `workers.envs.make`."""
        return cast(dict[str, Any], cast(Any, self.env_class()).metadata)  # the class's own


hopper = TargetCreator("hopper")
humanoid = TargetCreator("humanoid")


def gym_id(base: str) -> str:
    """The Gymnasium id of base env `base`: "orch/Hopper-v5"."""
    return f"{GYM_NAMESPACE}/{GYM_IDS[base]}"


def register_envs() -> None:
    """Register every base env under its Gymnasium id, with its v5 task's time limit and checks;
    an id already registered is left as it is."""
    for base, task in GYM_IDS.items():
        if gym_id(base) in gymnasium.registry:
            continue
        v5 = gymnasium.spec(task)
        gymnasium.register(
            id=gym_id(base),
            entry_point=f"{__name__}:{base}",
            reward_threshold=v5.reward_threshold,
            nondeterministic=v5.nondeterministic,
            max_episode_steps=v5.max_episode_steps,
            order_enforce=v5.order_enforce,
            disable_env_checker=v5.disable_env_checker,
        )


register_envs()
