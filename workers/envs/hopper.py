"""Hopper target envs: Gymnasium's Hopper-v5 with its MuJoCo model edited."""

from __future__ import annotations

from typing import Any

import mujoco
from gymnasium import utils
from gymnasium.envs.mujoco.hopper_v5 import HopperEnv

from workers.envs.errors import EnvParamError
from workers.envs.model import (
    asset_path,
    compile_for_env,
    load_spec,
    scale_gravity,
    set_floor_friction,
)
from workers.envs.names import TargetSpec, parse_target

BASE = "hopper"
GYM_ID = "Hopper-v5"
TORSO_BODY = "torso"
TORSO_GEOM = "torso_geom"
ADVERSARY_BODY = "foot"


def build_spec(target: TargetSpec) -> tuple[mujoco.MjSpec, dict[str, Any]]:
    """The edited spec of `target` and the HopperEnv keyword arguments it needs (none)."""
    params = target.as_dict()
    spec = load_spec(BASE)
    if "torso_mass" in params:
        # The torso body has one geom and inertia comes from geoms: giving the geom a mass makes
        # MuJoCo derive its density, so mass and inertia stay consistent (inertia ∝ mass).
        spec.geom(TORSO_GEOM).mass = float(params["torso_mass"])
    if "gravity_scale" in params:
        scale_gravity(spec, float(params["gravity_scale"]))
    if "friction" in params:
        set_floor_friction(spec, float(params["friction"]))
    return spec, {}


class TargetHopperEnv(HopperEnv):
    """HopperEnv running the model of a target name; everything else is Hopper-v5's."""

    def __init__(self, target: str = BASE, **kwargs: Any) -> None:
        spec = parse_target(target)
        if spec.base != BASE:
            raise EnvParamError(f"{spec.name} is not a {BASE} target")
        self.target = spec
        self._mjspec, extra = build_spec(spec)
        super().__init__(xml_file=str(asset_path(BASE)), **{**extra, **kwargs})
        # Pickle/copy must rebuild from the name, not from HopperEnv's arguments.
        utils.EzPickle.__init__(self, target, **kwargs)

    def _initialize_simulation(self) -> tuple[mujoco.MjModel, mujoco.MjData]:
        model_data = compile_for_env(self._mjspec, self.width, self.height)
        del self._mjspec
        return model_data
