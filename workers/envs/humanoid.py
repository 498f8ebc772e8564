"""Humanoid target envs: Gymnasium's Humanoid-v5 with its MuJoCo model edited.

Edits add or remove geoms only, never bodies: the v5 observation has per-body blocks (cinert, cvel,
cfrc_ext), so a policy trained on the standard humanoid must see the same observation size.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np
from gymnasium.envs.mujoco.humanoid_v5 import HumanoidEnv

from workers.envs.errors import EnvParamError
from workers.envs.model import TargetEnv, edit_shared, load_spec
from workers.envs.names import TargetSpec

BASE = "humanoid"
GYM_ID = "Humanoid-v5"
ADVERSARY_BODY = "torso"
HEALTHY_Z_RANGE = (1.0, 2.0)
"""Humanoid-v5's default healthy range of the torso height."""

WAIST_SEGMENT = 0.12
"""Height of one upper-waist segment: the torso capsule is at z=0 and the "uwaist" capsule at -0.12
in the torso frame. Tall adds a second one 0.12 lower; short removes it; the lower body moves with it."""

DELIVERY_BOX_HALF_SIZE = 0.075
"""Half the side of the delivery box (a 15 cm cube), centred on the right hand sphere."""
DELIVERY_BOX_RGBA = (0.55, 0.35, 0.15, 1.0)


def build_spec(target: TargetSpec) -> tuple[mujoco.MjSpec, dict[str, Any]]:
    """The edited spec of `target` and the HumanoidEnv keyword arguments it needs."""
    params = target.as_dict()
    spec = load_spec(BASE)
    kwargs: dict[str, Any] = {}
    if "morphology" in params:
        shift = _change_waist(spec, str(params["morphology"]))
        kwargs["healthy_z_range"] = (
            HEALTHY_Z_RANGE[0] + shift,
            HEALTHY_Z_RANGE[1] + shift,
        )
    if "delivery_mass" in params:
        _add_delivery_box(spec, float(params["delivery_mass"]))
    edit_shared(spec, params)
    return spec, kwargs


def _change_waist(spec: mujoco.MjSpec, morphology: str) -> float:
    """Add (tall) or remove (short) one upper-waist segment; return the change of torso height."""
    torso = spec.body("torso")
    lwaist = spec.body("lwaist")
    uwaist = spec.geom("uwaist")
    if morphology == "tall":
        shift = WAIST_SEGMENT
        extra = torso.add_geom()
        for attr in _GEOM_ATTRS:
            if hasattr(uwaist, attr):  # MuJoCo 4.2 dropped solmix from MjsGeom
                setattr(extra, attr, getattr(uwaist, attr))
        extra.name = "uwaist2"
        fromto = np.array(uwaist.fromto, dtype=float)
        fromto[[2, 5]] -= WAIST_SEGMENT
        extra.fromto = fromto
    elif morphology == "short":
        shift = -WAIST_SEGMENT
        spec.delete(uwaist)
    else:  # params.py already restricts the choices
        raise EnvParamError(f"{BASE}: morphology must be tall or short (got {morphology!r})")
    # The lower body hangs lower (higher) by one segment; the robot starts as high above the
    # floor as the standard one, so the torso starts higher (lower) by the same amount.
    up = np.array([0.0, 0.0, shift])
    lwaist.pos = np.asarray(lwaist.pos, dtype=float) - up
    torso.pos = np.asarray(torso.pos, dtype=float) + up
    return shift


_GEOM_ATTRS = (
    "type",
    "size",
    "material",
    "rgba",
    "margin",
    "gap",
    "condim",
    "contype",
    "conaffinity",
    "friction",
    "solref",
    "solimp",
    "solmix",
    "density",
    "group",
    "priority",
)


def _add_delivery_box(spec: mujoco.MjSpec, mass: float) -> None:
    """A box of `mass` rigidly part of the right lower arm, centred on the hand.

    A geom of the lower-arm body rather than a welded body: it cannot slip out of the hand, and the
    number of bodies (hence the observation size) stays that of Humanoid-v5.
    """
    arm = spec.body("right_lower_arm")
    hand = spec.geom("right_hand")
    box = arm.add_geom()
    box.name = "delivery_box"
    box.type = mujoco.mjtGeom.mjGEOM_BOX
    box.size = [DELIVERY_BOX_HALF_SIZE] * 3
    box.pos = np.array(hand.pos, dtype=float)
    box.mass = mass
    box.margin = hand.margin
    box.rgba = DELIVERY_BOX_RGBA
    box.material = ""


class TargetHumanoidEnv(TargetEnv, HumanoidEnv):
    """HumanoidEnv running the model of a target name; everything else is Humanoid-v5's."""

    base = BASE
    build_spec = staticmethod(build_spec)
