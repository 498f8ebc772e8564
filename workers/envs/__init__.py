"""Target environment suite: Gymnasium MuJoCo v5 Hopper and Humanoid with edited physics.

Names are canonical (`hopper?gravity_scale=1.5&torso_mass=6`); `make(name)` builds the env by
editing the v5 model with `mujoco.MjSpec`. See docs/envs.md.
"""

from workers.envs.errors import EnvParamError
from workers.envs.names import TargetSpec, canonical_name, parse_target, target_spec
from workers.envs.registry import EnvInfo, ParamInfo, describe, make

__all__ = [
    "EnvInfo",
    "EnvParamError",
    "ParamInfo",
    "TargetSpec",
    "canonical_name",
    "describe",
    "make",
    "parse_target",
    "target_spec",
]
