"""What the fast path needs to know about an env, read off a Gymnasium env built by `workers.envs.make`.

`fast_spec(env)` inspects the wrapper chain and the unwrapped MuJoCo env. It returns a `FastSpec`
only for what `workers.fastenv` reproduces exactly: Gymnasium's `HopperEnv` / `HumanoidEnv` (or a
subclass that changes nothing but how the model is built, as the target envs do), their
`TimeLimit`, `OrderEnforcing` and `PassiveEnvChecker` wrappers, and orch's `AdversaryWrapper`.
Anything else gives None, and the caller steps the Gymnasium envs themselves.

The spec carries the env's compiled `MjModel` (never rebuilt: a target env's edited model is used as
it is) and the env's own reward and termination parameters.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, cast

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium.envs.mujoco.hopper_v5 import HopperEnv
from gymnasium.envs.mujoco.humanoid_v5 import HumanoidEnv
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
from gymnasium.wrappers import OrderEnforcing, PassiveEnvChecker, TimeLimit

from workers.envs.adversary import AdversaryWrapper

# Methods whose behaviour the fast path reimplements; a subclass overriding any of them is not ours.
_REIMPLEMENTED = (
    "step",
    "reset",
    "reset_model",
    "_get_obs",
    "_get_rew",
    "is_healthy",
    "healthy_reward",
    "control_cost",
    "contact_cost",
    "do_simulation",
    "_step_mujoco_simulation",
    "set_state",
    "state_vector",
    "dt",
)
_HARMLESS_WRAPPERS = (OrderEnforcing, PassiveEnvChecker)
"""wrappers that check call order and spaces but change nothing the env returns"""


@dataclass(frozen=True)
class AdversarySpec:
    """`AdversaryWrapper`: the last `dim` action entries push `body_id` along `axes`."""

    protagonist_dim: int
    body_id: int
    axes: tuple[int, ...]
    max_force: float


@dataclass(frozen=True, eq=False)
class FastSpec:
    """Everything `EnvBatch` needs to step copies of one env without Gymnasium."""

    kind: str
    """hopper | humanoid"""
    model: mujoco.MjModel
    frame_skip: int
    max_episode_steps: int | None
    """TimeLimit's bound (None: no TimeLimit wrapper)"""
    init_qpos: np.ndarray
    init_qvel: np.ndarray
    reset_noise_scale: float
    obs_dim: int
    act_dim: int
    """the env's whole action: protagonist and adversary parts together"""
    params: dict[str, Any] = field(default_factory=dict)
    """the task's reward and health parameters, named as the Gymnasium env's attributes"""
    adversary: AdversarySpec | None = None

    @property
    def dt(self) -> float:
        """As `MujocoEnv.dt` computes it (the same float every time)."""
        return self.model.opt.timestep * self.frame_skip


_HOPPER_PARAMS = (
    "_forward_reward_weight",
    "_ctrl_cost_weight",
    "_healthy_reward",
    "_terminate_when_unhealthy",
    "_healthy_state_range",
    "_healthy_z_range",
    "_healthy_angle_range",
    "_exclude_current_positions_from_observation",
)
_HUMANOID_PARAMS = (
    "_forward_reward_weight",
    "_ctrl_cost_weight",
    "_contact_cost_weight",
    "_contact_cost_range",
    "_healthy_reward",
    "_terminate_when_unhealthy",
    "_healthy_z_range",
)
_HUMANOID_OBS_FLAGS = (
    "_exclude_current_positions_from_observation",
    "_include_cinert_in_observation",
    "_include_cvel_in_observation",
    "_include_qfrc_actuator_in_observation",
    "_include_cfrc_ext_in_observation",
)


def fast_spec(env: gym.Env) -> FastSpec | None:
    """The fast-path description of `env`, or None where the fast path would not be exact."""
    adversary: AdversarySpec | None = None
    max_steps: int | None = None
    inner: Any = env
    if isinstance(inner, AdversaryWrapper):
        if type(inner).step is not AdversaryWrapper.step or type(inner).reset is not AdversaryWrapper.reset:
            return None
        adversary = AdversarySpec(
            protagonist_dim=inner.protagonist_action_dim,
            body_id=int(inner._body_id),
            axes=tuple(int(a) for a in inner._axes),
            max_force=float(inner.adversary_max_force),
        )
        inner = inner.env
    while isinstance(inner, gym.Wrapper):
        if type(inner) is TimeLimit and max_steps is None:
            max_steps = int(inner._max_episode_steps)
        elif type(inner) not in _HARMLESS_WRAPPERS:
            return None
        inner = inner.env
    base: type[MujocoEnv]
    names: tuple[str, ...]
    if isinstance(inner, HopperEnv):
        kind, base, names = "hopper", HopperEnv, _HOPPER_PARAMS
    elif isinstance(inner, HumanoidEnv):
        kind, base, names = "humanoid", HumanoidEnv, _HUMANOID_PARAMS
        if not all(getattr(inner, flag) is True for flag in _HUMANOID_OBS_FLAGS):
            return None
    else:
        return None
    if not _same_behaviour(type(inner), base) or inner.render_mode is not None:
        return None
    model = inner.model
    if model.na != 0 or model.nu != inner.action_space.shape[0]:
        return None
    return FastSpec(
        kind=kind,
        model=model,
        frame_skip=int(inner.frame_skip),
        max_episode_steps=max_steps,
        init_qpos=np.array(inner.init_qpos, dtype=np.float64),
        init_qvel=np.array(inner.init_qvel, dtype=np.float64),
        reset_noise_scale=float(inner._reset_noise_scale),
        obs_dim=int(_shape(inner.observation_space)[0]),
        act_dim=int(_shape(env.action_space)[0]),
        params={name.lstrip("_"): getattr(inner, name) for name in names},
        adversary=adversary,
    )


def _shape(space: gym.Space[Any]) -> tuple[int, ...]:
    """A Box's shape (`fast_spec` is only reached with Box spaces)."""
    return cast(tuple[int, ...], space.shape)


def _same_behaviour(cls: type, base: type) -> bool:
    """`cls` inherits every reimplemented method from `base` (or from MujocoEnv through it)."""
    for name in _REIMPLEMENTED:
        ours = getattr(cls, name, None)
        theirs = getattr(base, name, None)
        if ours is not theirs:
            return False
    return issubclass(base, MujocoEnv)
