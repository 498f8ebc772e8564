"""Hopper target envs: Gymnasium's Hopper-v5 with its MuJoCo model edited."""

from __future__ import annotations

from typing import Any

import mujoco
from gymnasium.envs.mujoco.hopper_v5 import HopperEnv

from workers.envs.model import TargetEnv, edit_shared, load_spec
from workers.envs.names import TargetSpec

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
    edit_shared(spec, params)
    return spec, {}


class TargetHopperEnv(TargetEnv, HopperEnv):
    """HopperEnv running the model of a target name; everything else is Hopper-v5's."""

    base = BASE
    build_spec = staticmethod(build_spec)
