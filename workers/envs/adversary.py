"""The RARL adversary: an extra action that pushes one body through `data.xfrc_applied`."""

from __future__ import annotations

from typing import Any, Protocol, SupportsFloat, cast

import gymnasium
import mujoco
import numpy as np
from gymnasium import spaces
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv


class AdversarySpec(Protocol):
    """What the wrapper reads of `workers.envs.registry.AdversarySpec` (a protocol: the registry
    imports this module, so this one does not import it back)."""

    @property
    def body(self) -> str: ...

    @property
    def axes(self) -> tuple[int, ...]: ...

    @property
    def dim(self) -> int: ...


class AdversaryWrapper(gymnasium.Wrapper):
    """Action = concatenation (protagonist action, adversary action) as one Box.

    The adversary part is clipped to [-1, 1]^k, scaled by `adversary_max_force` and written to
    `xfrc_applied` of the pushed body before every step (all other rows are cleared, so nothing
    persists between steps). The inner env sees only the protagonist action, so its observation,
    reward and control cost are the base env's.
    """

    def __init__(self, env: gymnasium.Env, adversary: AdversarySpec, max_force: float) -> None:
        super().__init__(env)
        pro_space = env.action_space
        assert isinstance(pro_space, spaces.Box) and len(pro_space.shape) == 1
        self.protagonist_action_dim: int = int(pro_space.shape[0])
        self.adversary_action_dim: int = adversary.dim
        self.adversary_max_force: float = float(max_force)
        self.adversary_body: str = adversary.body
        self.protagonist_action_space = pro_space
        self.adversary_action_space = spaces.Box(-1.0, 1.0, (adversary.dim,), dtype=pro_space.dtype)
        self.action_space = spaces.Box(
            low=np.concatenate([pro_space.low, self.adversary_action_space.low]),
            high=np.concatenate([pro_space.high, self.adversary_action_space.high]),
            dtype=pro_space.dtype,
        )
        self._mujoco = cast(MujocoEnv, env.unwrapped)
        model = self._mujoco.model
        self._body_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, adversary.body)
        assert self._body_id >= 0, adversary.body
        self._axes = np.asarray(adversary.axes, dtype=int)

    def split_action(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(protagonist action, adversary action) of a joint action."""
        action = np.asarray(action)
        n = self.protagonist_action_dim
        if action.shape != (n + self.adversary_action_dim,):
            raise ValueError(
                f"expected an action of shape ({n + self.adversary_action_dim},), got {action.shape}"
            )
        return action[:n], action[n:]

    def adversary_force(self, adversary_action: np.ndarray) -> np.ndarray:
        """The 3-D world force that `adversary_action` applies, bounded by adversary_max_force."""
        force = np.zeros(3)
        clipped = np.clip(np.asarray(adversary_action, dtype=float), -1.0, 1.0)
        force[self._axes] = clipped * self.adversary_max_force
        return force

    def step(self, action: np.ndarray) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        protagonist, adversary = self.split_action(action)
        force = self.adversary_force(adversary)
        xfrc = self._mujoco.data.xfrc_applied
        xfrc[:] = 0.0
        xfrc[self._body_id, :3] = force
        obs, reward, terminated, truncated, info = self.env.step(protagonist)
        info["adversary_force"] = force
        return obs, reward, terminated, truncated, info

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        self._mujoco.data.xfrc_applied[:] = 0.0
        return self.env.reset(seed=seed, options=options)
