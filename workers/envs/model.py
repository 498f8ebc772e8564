"""Load Gymnasium's v5 MuJoCo models as `MjSpec`s, apply the edits shared by all bases, and run a
Gymnasium env on a compiled spec (`TargetEnv`, which each base's env class builds on).

Compiling the spec directly (rather than round-tripping `spec.to_xml()` through a file) gives a model
bit-identical to `MjModel.from_xml_path` on the unedited XML; the XML round trip does not (it
reprints floats and re-derives inertias), and chaotic rollouts then diverge after a few hundred steps.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar

import gymnasium.envs.mujoco
import mujoco
import numpy as np
from gymnasium import utils
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv

from workers.envs.errors import EnvParamError, ModelError, mujoco_reason
from workers.envs.names import TargetSpec, parse_target
from workers.envs.params import ParamValue

ASSETS = Path(gymnasium.envs.mujoco.__file__).parent / "assets"
FLOOR_GEOM = "floor"


def asset_path(base: str) -> Path:
    """Path of the v5 XML that Gymnasium ships for `base` ("hopper" -> assets/hopper.xml)."""
    return ASSETS / f"{base}.xml"


def load_spec(base: str) -> mujoco.MjSpec:
    """A fresh, editable spec of the v5 model of `base`; ModelError with MuJoCo's reason if it refuses."""
    path = asset_path(base)
    try:
        return mujoco.MjSpec.from_file(str(path))
    except ValueError as exc:
        raise ModelError(f"MuJoCo refused {path}: {mujoco_reason(exc)}") from None


def scale_gravity(spec: mujoco.MjSpec, scale: float) -> None:
    """Multiply opt.gravity by `scale`."""
    spec.option.gravity = np.asarray(spec.option.gravity, dtype=float) * scale


def set_floor_friction(spec: mujoco.MjSpec, friction: float) -> None:
    """Make the tangential friction of every contact with the floor equal `friction`.

    MuJoCo combines two geoms' friction with a max when their priorities are equal, and takes the
    higher-priority geom's contact parameters (condim, friction, solref, solimp) when they differ.
    Raising the floor's priority makes its friction the contact's, whatever the robot geom has
    (the v5 Hopper foot has 2). The floor's condim, solref and solimp equal what the same-priority
    mix gives in both v5 models, so nothing but the tangential friction changes; self-contacts of
    the robot keep their own friction.
    """
    floor = spec.geom(FLOOR_GEOM)
    floor.priority = 1
    torsion, rolling = floor.friction[1], floor.friction[2]
    floor.friction = [friction, torsion, rolling]


def edit_shared(spec: mujoco.MjSpec, params: Mapping[str, ParamValue]) -> None:
    """The edits every base takes, where a target's `params` name them: gravity_scale, friction."""
    if "gravity_scale" in params:
        scale_gravity(spec, float(params["gravity_scale"]))
    if "friction" in params:
        set_floor_friction(spec, float(params["friction"]))


def compile_for_env(spec: mujoco.MjSpec, width: int, height: int) -> tuple[mujoco.MjModel, mujoco.MjData]:
    """Compile `spec` the way `MujocoEnv._initialize_simulation` loads its XML.

    ModelError (one line, MuJoCo's whole reason) if MuJoCo refuses the edited model.
    """
    try:
        model = spec.compile()
    except ValueError as exc:
        raise ModelError(f"MuJoCo refused the model {spec.modelname!r}: {mujoco_reason(exc)}") from None
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, height)
    return model, mujoco.MjData(model)


class TargetEnv(MujocoEnv, utils.EzPickle):
    """A Gymnasium v5 env running the model of a target name; everything else is the v5 env's.

    A base's env class names the base and how to build its targets' specs, and comes before the v5
    env class: `class TargetHopperEnv(TargetEnv, HopperEnv)` with `base = "hopper"` and
    `build_spec = staticmethod(hopper.build_spec)`. The spec is built before the v5 `__init__` runs
    and compiled where that `__init__` loads its model (`_initialize_simulation`).
    """

    base: ClassVar[str]
    """The base env whose targets this runs."""

    @staticmethod
    def build_spec(target: TargetSpec) -> tuple[mujoco.MjSpec, dict[str, Any]]:
        """The edited spec of `target` and the keyword arguments the v5 env needs for it."""
        raise NotImplementedError

    def __init__(self, target: str | None = None, **kwargs: Any) -> None:
        """`target`: a target name of `base` (None: the base itself); `kwargs`: the v5 env's."""
        target = self.base if target is None else target
        spec = parse_target(target)
        if spec.base != self.base:
            raise EnvParamError(f"{spec.name} is not a {self.base} target")
        self.target = spec
        self._mjspec, extra = self.build_spec(spec)
        super().__init__(**{"xml_file": str(asset_path(self.base)), **extra, **kwargs})
        # Pickle/copy must rebuild from the name, not from the v5 env's arguments.
        utils.EzPickle.__init__(self, target, **kwargs)

    def _initialize_simulation(self) -> tuple[mujoco.MjModel, mujoco.MjData]:
        model_data = compile_for_env(self._mjspec, self.width, self.height)
        del self._mjspec
        return model_data
