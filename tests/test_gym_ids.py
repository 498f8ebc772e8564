"""The target suite by Gymnasium ids: `gymnasium.make("orch/Hopper-v5", torso_mass=6)` builds what
`workers.envs.make` builds, Stable-Baselines3 trains on it, and grids take the Gymnasium ids as names of
the base envs (canonical names stay orch's)."""

from __future__ import annotations

import subprocess
import sys
import warnings
from typing import Any

import gymnasium
import mujoco
import numpy as np
import pytest

import workers.envs.gym_ids as gym_ids
from orchestrator.errors import SpecError
from orchestrator.grid.spec import parse_grid
from workers.envs import EnvParamError, canonical_name, make, parse_target, target_spec
from workers.envs.params import GYM_IDS, PARAMS
from workers.envs.sets import expand_target_entry

CASES = [
    ("hopper", {}),
    ("hopper", {"torso_mass": 6}),
    ("hopper", {"gravity_scale": 1.5, "friction": 1.0}),
    ("humanoid", {"morphology": "tall"}),
    ("humanoid", {"delivery_mass": 5.0, "gravity_scale": 0.5}),
]


def wrappers(env: gymnasium.Env) -> list[str]:
    """The classes from the outermost wrapper down to the env."""
    chain = [type(env).__name__]
    while hasattr(env, "env"):
        env = env.env
        chain.append(type(env).__name__)
    return chain


def model_arrays(model: mujoco.MjModel) -> dict[str, np.ndarray]:
    """Every array of a compiled model, by attribute name."""
    arrays = {}
    for attr in dir(model):
        if attr.startswith("_"):
            continue
        value = getattr(model, attr)
        if isinstance(value, np.ndarray):
            arrays[attr] = value
    return arrays


def assert_same_rollout(a: gymnasium.Env, b: gymnasium.Env, steps: int) -> None:
    """Same seeded reset, then the same random actions: the same observations, rewards and ends."""
    obs_a, _ = a.reset(seed=3)
    obs_b, _ = b.reset(seed=3)
    np.testing.assert_array_equal(obs_a, obs_b)
    rng = np.random.default_rng(0)
    for _ in range(steps):
        action = rng.uniform(a.action_space.low, a.action_space.high).astype(a.action_space.dtype)
        sa, sb = a.step(action), b.step(action)
        np.testing.assert_array_equal(sa[0], sb[0])
        assert sa[1:4] == sb[1:4]
        if sa[2] or sa[3]:
            np.testing.assert_array_equal(a.reset()[0], b.reset()[0])


# --- gymnasium.make on the registered ids --------------------------------------------------------


@pytest.mark.parametrize(("base", "params"), CASES)
def test_a_registered_id_builds_what_make_builds(base: str, params: dict[str, Any]) -> None:
    ours = make(canonical_name(base, params))
    theirs = gymnasium.make(f"orch/{GYM_IDS[base]}", **params)
    assert wrappers(theirs) == wrappers(ours)
    assert theirs.unwrapped.target == ours.unwrapped.target
    assert theirs.spec is not None and ours.spec is not None
    assert theirs.spec.max_episode_steps == ours.spec.max_episode_steps == 1000
    assert theirs.observation_space == ours.observation_space
    assert theirs.action_space == ours.action_space
    a, b = model_arrays(ours.unwrapped.model), model_arrays(theirs.unwrapped.model)
    assert a.keys() == b.keys()
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    assert_same_rollout(ours, theirs, 60)


def test_the_registered_model_carries_the_edit() -> None:
    model = gymnasium.make("orch/Hopper-v5", torso_mass=6).unwrapped.model
    torso = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "torso")
    assert model.body_mass[torso] == 6.0
    tall = gymnasium.make("orch/Humanoid-v5", morphology="tall").unwrapped
    assert tall.target.name == "humanoid?morphology=tall"
    assert tall.model.body_mass.sum() > gymnasium.make("Humanoid-v5").unwrapped.model.body_mass.sum()


def test_max_episode_steps_is_gymnasium_s_argument() -> None:
    theirs = gymnasium.make("orch/Hopper-v5", torso_mass=6, max_episode_steps=25)
    ours = make("hopper?torso_mass=6", max_episode_steps=25)
    assert theirs.spec is not None and theirs.spec.max_episode_steps == 25
    assert wrappers(theirs) == wrappers(ours)
    theirs.reset(seed=0)
    steps, truncated, terminated = 0, False, False
    while not (truncated or terminated):
        _, _, terminated, truncated, _ = theirs.step(np.zeros(theirs.action_space.shape, np.float32))
        steps += 1
    assert (steps, truncated, terminated) == (25, True, False)  # standing still: only time ends it
    assert_same_rollout(ours, theirs, 60)


@pytest.mark.parametrize(
    ("base", "params"),
    [
        ("hopper", {"torso_mass": -1}),
        ("hopper", {"torso_mass": "abc"}),
        ("hopper", {"torso_mass": True}),
        ("hopper", {"morphology": "tall"}),
        ("hopper", {"forward_reward_weight": 2.0}),  # a HopperEnv argument, but no target parameter
        ("humanoid", {"morphology": "giant"}),
        ("humanoid", {"delivery_mass": 0}),
    ],
)
def test_bad_parameters_raise_the_suite_s_error(base: str, params: dict[str, Any]) -> None:
    with pytest.raises(EnvParamError) as expected:
        canonical_name(base, params)
    with pytest.raises(EnvParamError) as raised:
        gymnasium.make(f"orch/{GYM_IDS[base]}", **params)
    assert str(raised.value) == str(expected.value)


def test_every_base_has_an_id_and_registering_again_changes_nothing() -> None:
    assert sorted(GYM_IDS) == sorted(PARAMS)
    specs = {base: gymnasium.spec(gym_ids.gym_id(base)) for base in GYM_IDS}
    for base, spec in specs.items():
        assert spec.entry_point == f"workers.envs.gym_ids:{base}"
        assert spec.max_episode_steps == gymnasium.spec(GYM_IDS[base]).max_episode_steps
        assert spec.to_json()  # a string entry point: the spec serialises
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # Gymnasium warns when an id is registered over
        gym_ids.register_envs()
    assert {base: gymnasium.spec(gym_ids.gym_id(base)) for base in GYM_IDS} == specs


@pytest.mark.parametrize("module", ["workers.envs.gym_ids", "orch"])
def test_gymnasium_imports_the_module_from_the_id(module: str) -> None:
    code = (
        "import gymnasium, sys\n"
        f"env = gymnasium.make('{module}:orch/Hopper-v5', torso_mass=6)\n"
        "assert env.unwrapped.target.name == 'hopper?torso_mass=6', env.unwrapped.target\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr


def test_importing_orch_registers_the_ids() -> None:
    code = "import gymnasium, orch\nassert gymnasium.make('orch/Humanoid-v5', morphology='tall')\n"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr


def test_stable_baselines3_trains_on_a_registered_target() -> None:
    from stable_baselines3 import PPO

    env = gymnasium.make("orch/Hopper-v5", torso_mass=6)
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=32, seed=0, device="cpu")
    model.learn(128)
    assert model.num_timesteps >= 128
    trained_on = model.get_env().envs[0].unwrapped  # type: ignore[union-attr]
    assert trained_on.target.name == "hopper?torso_mass=6"
    action, _ = model.predict(env.reset(seed=0)[0], deterministic=True)
    assert env.action_space.contains(action)


# --- the ids as names in grids -------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "canonical"),
    [
        ("Hopper-v5", "hopper"),
        ("orch/Hopper-v5", "hopper"),
        ("Humanoid-v5", "humanoid"),
        ("orch/Humanoid-v5?morphology=tall", "humanoid?morphology=tall"),
        ("Hopper-v5?torso_mass=6.0&gravity_scale=1.50", "hopper?gravity_scale=1.5&torso_mass=6"),
    ],
)
def test_a_gymnasium_id_names_its_base(name: str, canonical: str) -> None:
    spec = parse_target(name)
    assert spec.name == canonical
    assert spec.base in PARAMS
    assert parse_target(canonical) == spec


def test_entries_and_canonical_names_take_the_ids() -> None:
    assert canonical_name("Hopper-v5", {"torso_mass": 6}) == "hopper?torso_mass=6"
    assert target_spec("orch/Humanoid-v5", {}).name == "humanoid"
    assert expand_target_entry({"env": "orch/Hopper-v5", "torso_mass": [1, 2.0]}) == [
        "hopper?torso_mass=1",
        "hopper?torso_mass=2",
    ]


GRID = """
name: g
source: {source}
train:
  algorithm: ppo
  num_envs: 2
  horizon: 64
  batch_size: 32
  total_timesteps: 1000
evaluate:
  targets:
    - Hopper-v5
    - {{env: Hopper-v5, torso_mass: 6}}
    - {{env: orch/Hopper-v5, gravity_scale: [1.5]}}
    - "orch/Hopper-v5?friction=1"
  groups:
    heavy: ["Hopper-v5?torso_mass=6.0"]
"""


@pytest.mark.parametrize(
    ("source", "canonical"),
    [
        ("Hopper-v5", "hopper"),
        ("orch/Hopper-v5", "hopper"),
        ("hopper", "hopper"),
        ("{env: Hopper-v5, torso_mass: 6}", "hopper?torso_mass=6"),
        ("'Hopper-v5?torso_mass=6'", "hopper?torso_mass=6"),
    ],
)
def test_a_grid_takes_gymnasium_ids(source: str, canonical: str) -> None:
    grid = parse_grid(GRID.format(source=source), "g.yaml")
    assert grid.source == canonical
    assert {r.config["source"] for r in grid.runs} == {canonical}
    assert grid.evaluate.targets == (
        "hopper",
        "hopper?torso_mass=6",
        "hopper?gravity_scale=1.5",
        "hopper?friction=1",
    )
    assert grid.evaluate.groups == {"heavy": ("hopper?torso_mass=6",)}


# --- unknown names: the nearest known one --------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "nearest"),
    [
        ("hoper", "hopper"),
        ("Hopper", "hopper"),
        ("Hopper-v4", "hopper"),
        ("hopper-v5", "hopper"),  # Gymnasium ids are case-sensitive: only suggested
        ("orch/Hopper-v4", "hopper"),
        ("orch/Humanoid-v4?morphology=tall", "humanoid"),
        ("humanoids", "humanoid"),
        ("Humanoid-v5x", "humanoid"),
    ],
)
def test_an_unknown_env_suggests_the_nearest(name: str, nearest: str) -> None:
    given = name.partition("?")[0]
    with pytest.raises(EnvParamError) as info:
        parse_target(name)
    assert str(info.value) == f"unknown env {given!r} (known: hopper, humanoid); did you mean {nearest}?"
    with pytest.raises(EnvParamError, match=f"did you mean {nearest}\\?"):
        canonical_name(given, {})


def test_a_far_name_gets_no_suggestion() -> None:
    with pytest.raises(EnvParamError) as info:
        parse_target("walker2d")
    assert str(info.value) == "unknown env 'walker2d' (known: hopper, humanoid)"


@pytest.mark.parametrize(
    "name",
    ["../hopper", "hopper/x", "orch/../Hopper-v5", "orch/Hopper-v5/x", "Hopper-v5?a=../b", "orch/Hopper-v5?"],
)
def test_names_that_are_no_path_stay_errors(name: str) -> None:
    with pytest.raises(EnvParamError) as info:
        parse_target(name)
    assert name in str(info.value)


def test_a_grid_with_an_unknown_env_says_which_is_near() -> None:
    with pytest.raises(SpecError, match=r"g.yaml: source: unknown env 'Hoper' .*did you mean hopper\?"):
        parse_grid(GRID.format(source="Hoper"), "g.yaml")
    text = GRID.format(source="hopper").replace("- Hopper-v5\n", "- Hopper-v4\n", 1)
    with pytest.raises(
        SpecError, match=r"evaluate.targets\[0\]: unknown env 'Hopper-v4'.*did you mean hopper"
    ):
        parse_grid(text, "g.yaml")
