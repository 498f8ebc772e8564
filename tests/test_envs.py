"""The target env suite: names, the physics each parameter changes, the adversary, sets, `orch envs`."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium
import mujoco
import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from orchestrator.commands.envs import envs_command
from workers.envs import (
    EnvParamError,
    TargetSpec,
    canonical_name,
    describe,
    make,
    parse_target,
    target_spec,
)
from workers.envs import render as render_module
from workers.envs.params import HOPPER_TORSO_MASS
from workers.envs.sets import (
    TargetSetError,
    expand_target_entry,
    expand_targets,
    load_target_sets,
    read_target_set,
)

REPO = Path(__file__).resolve().parents[1]
SETS_DIR = REPO / "configs" / "targets"
GYM_IDS = {"hopper": "Hopper-v5", "humanoid": "Humanoid-v5"}


def _id(model: mujoco.MjModel, kind: mujoco.mjtObj, name: str) -> int:
    i = mujoco.mj_name2id(model, kind, name)
    assert i >= 0, name
    return i


def _random_actions(env: gymnasium.Env, n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    space = env.action_space
    return rng.uniform(space.low, space.high, size=(n, *space.shape)).astype(space.dtype)


# --- names ----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("base", "params", "name"),
    [
        ("hopper", {}, "hopper"),
        ("hopper", {"torso_mass": 6.0}, "hopper?torso_mass=6"),
        ("hopper", {"torso_mass": 6}, "hopper?torso_mass=6"),
        ("hopper", {"torso_mass": "6.0"}, "hopper?torso_mass=6"),
        ("hopper", {"torso_mass": 6, "gravity_scale": 1.5}, "hopper?gravity_scale=1.5&torso_mass=6"),
        ("hopper", {"gravity_scale": 1.75}, "hopper?gravity_scale=1.75"),
        ("hopper", {"gravity_scale": 1}, "hopper?gravity_scale=1"),  # a default value is kept
        ("hopper", {"friction": 0.5}, "hopper?friction=0.5"),
        ("hopper", {"friction": 1e-5}, "hopper?friction=1e-05"),
        ("humanoid", {"morphology": "tall"}, "humanoid?morphology=tall"),
        ("humanoid", {"friction": 3.5, "delivery_mass": 5}, "humanoid?delivery_mass=5&friction=3.5"),
    ],
)
def test_canonical_name(base: str, params: dict[str, object], name: str) -> None:
    assert canonical_name(base, params) == name
    assert target_spec(base, params).name == name
    assert parse_target(name).name == name


def test_parse_target_normalises() -> None:
    spec = parse_target("hopper?torso_mass=6.0&gravity_scale=1.50")
    assert spec == TargetSpec(base="hopper", params=(("gravity_scale", 1.5), ("torso_mass", 6.0)))
    assert spec.name == "hopper?gravity_scale=1.5&torso_mass=6"
    assert parse_target("humanoid").params == ()


def test_every_set_name_round_trips() -> None:
    for entries in load_target_sets(SETS_DIR).values():
        for entry in entries:
            for name in expand_target_entry(entry):
                assert parse_target(name).name == name


@pytest.mark.parametrize(
    ("name", "words"),
    [
        ("hopper?torso_mass=-1", ["hopper", "torso_mass"]),
        ("hopper?torso_mass=0", ["hopper", "torso_mass"]),
        ("hopper?torso_mass=abc", ["hopper", "torso_mass"]),
        ("hopper?torso_mass=nan", ["hopper", "torso_mass"]),
        ("hopper?torso_mass=inf", ["hopper", "torso_mass"]),
        ("hopper?friction=-0.5", ["hopper", "friction"]),
        ("hopper?gravity_scale=-1", ["hopper", "gravity_scale"]),
        ("hopper?mass=3", ["hopper", "mass"]),
        ("humanoid?torso_mass=6", ["humanoid", "torso_mass"]),
        ("humanoid?morphology=giant", ["humanoid", "morphology"]),
        ("humanoid?morphology=7", ["humanoid", "morphology"]),
        ("humanoid?delivery_mass=0", ["humanoid", "delivery_mass"]),
        ("humanoid?friction=-1", ["humanoid", "friction"]),
        ("hopper?torso_mass=1&torso_mass=2", ["hopper", "torso_mass"]),
        ("hopper?torso_mass", ["hopper", "torso_mass"]),
        ("hopper?", ["hopper"]),
        ("walker2d", ["walker2d"]),
        ("../hopper", ["../hopper"]),
        ("hopper/x", ["hopper/x"]),
        ("hopper? torso_mass=1", ["hopper"]),
        ("hopper?torso_mass=1e+3", ["hopper"]),
    ],
)
def test_bad_names(name: str, words: list[str]) -> None:
    with pytest.raises(EnvParamError) as info:
        parse_target(name)
    for word in words:
        assert word in str(info.value)


@pytest.mark.parametrize(
    ("base", "params", "param"),
    [
        ("hopper", {"torso_mass": True}, "torso_mass"),
        ("hopper", {"torso_mass": [1, 2]}, "torso_mass"),
        ("hopper", {"torso_mass": "abc"}, "torso_mass"),
        ("humanoid", {"morphology": 7}, "morphology"),
        ("humanoid", {"gravity_scale": -0.1}, "gravity_scale"),
    ],
)
def test_bad_params(base: str, params: dict[str, object], param: str) -> None:
    with pytest.raises(EnvParamError, match=f"{base}: .*{param}"):
        target_spec(base, params)


def test_bad_name_fails_at_make() -> None:
    with pytest.raises(EnvParamError, match="torso_mass"):
        make("hopper?torso_mass=-1")


# --- default envs equal Gymnasium's ---------------------------------------------------------------


@pytest.mark.parametrize("base", ["hopper", "humanoid"])
def test_default_env_equals_gymnasium(base: str) -> None:
    ours, theirs = make(base), gymnasium.make(GYM_IDS[base])
    assert ours.spec is not None and ours.spec.max_episode_steps == 1000
    assert ours.observation_space == theirs.observation_space
    assert ours.action_space == theirs.action_space
    obs_a, _ = ours.reset(seed=7)
    obs_b, _ = theirs.reset(seed=7)
    assert np.array_equal(obs_a, obs_b)
    resets = 0
    for action in _random_actions(ours, 300):
        a, b = ours.step(action), theirs.step(action)
        assert np.array_equal(a[0], b[0])
        assert a[1:4] == b[1:4]  # reward, terminated, truncated
        if a[2] or a[3]:
            resets += 1
            obs_a, _ = ours.reset()
            obs_b, _ = theirs.reset()
            assert np.array_equal(obs_a, obs_b)
    assert resets > 0  # random actions topple both robots: the comparison covered a reset


def test_pickle_rebuilds_from_name() -> None:
    import pickle

    env = pickle.loads(pickle.dumps(make("hopper?torso_mass=6")))
    assert env.unwrapped.model.body_mass[1] == 6.0


# --- parameters change the physics -----------------------------------------------------------------


def test_hopper_default_torso_mass_constant() -> None:
    model = make("hopper").unwrapped.model
    torso = _id(model, mujoco.mjtObj.mjOBJ_BODY, "torso")
    assert model.body_mass[torso] == pytest.approx(HOPPER_TORSO_MASS, rel=1e-12)


@pytest.mark.parametrize("mass", [1.0, 6.0, 8.0])
def test_torso_mass(mass: float) -> None:
    default = make("hopper").unwrapped.model
    model = make(f"hopper?torso_mass={mass}").unwrapped.model
    torso = _id(model, mujoco.mjtObj.mjOBJ_BODY, "torso")
    assert model.body_mass[torso] == pytest.approx(mass, rel=1e-12)
    ratio = mass / default.body_mass[torso]
    np.testing.assert_allclose(model.body_inertia[torso], default.body_inertia[torso] * ratio, rtol=1e-10)
    others = np.arange(model.nbody) != torso
    np.testing.assert_array_equal(model.body_mass[others], default.body_mass[others])


@pytest.mark.parametrize(("base", "scale"), [("hopper", 0.5), ("hopper", 1.75), ("humanoid", 1.5)])
def test_gravity_scale(base: str, scale: float) -> None:
    env = make(f"{base}?gravity_scale={scale}")
    model, data = env.unwrapped.model, env.unwrapped.data
    np.testing.assert_allclose(model.opt.gravity, [0.0, 0.0, -9.81 * scale])
    # Lift the robot well clear of the floor at rest: its centre of mass falls at g*scale.
    mujoco.mj_resetData(model, data)
    data.qpos[1 if base == "hopper" else 2] += 10.0
    mujoco.mj_forward(model, data)
    z0 = data.subtree_com[0, 2]
    steps = 100
    for _ in range(steps):
        mujoco.mj_step(model, data)
    assert data.ncon == 0
    t = steps * model.opt.timestep
    assert data.subtree_com[0, 2] - z0 == pytest.approx(-0.5 * 9.81 * scale * t**2, rel=1e-6)


def _floor_contact_frictions(name: str, steps: int) -> tuple[set[str], np.ndarray]:
    env = make(name)
    model, data = env.unwrapped.model, env.unwrapped.data
    floor = _id(model, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    env.reset(seed=0)
    touched: set[str] = set()
    frictions: list[np.ndarray] = []
    for action in _random_actions(env, steps):
        _, _, terminated, truncated, _ = env.step(action)
        for c in data.contact[: data.ncon]:
            if floor in (c.geom1, c.geom2):
                other = c.geom2 if c.geom1 == floor else c.geom1
                touched.add(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, other))
                frictions.append(np.array(c.friction))
        if terminated or truncated:
            env.reset()
    return touched, np.array(frictions)


@pytest.mark.parametrize(("name", "value"), [("hopper?friction=0.5", 0.5), ("hopper?friction=3.5", 3.5)])
def test_hopper_friction_of_actual_contacts(name: str, value: float) -> None:
    touched, frictions = _floor_contact_frictions(name, 200)
    assert "foot_geom" in touched
    np.testing.assert_array_equal(frictions[:, :2], value)  # both tangential directions


def test_hopper_default_foot_contact_friction_is_2() -> None:
    _, frictions = _floor_contact_frictions("hopper", 100)
    assert len(frictions) and np.all(frictions[:, 0] == 2.0)


def test_humanoid_friction_of_actual_contacts() -> None:
    touched, frictions = _floor_contact_frictions("humanoid?friction=3.5", 100)
    assert touched & {"right_foot", "left_foot"}
    np.testing.assert_array_equal(frictions[:, :2], 3.5)


@pytest.mark.parametrize("base", ["hopper", "humanoid"])
def test_friction_changes_nothing_else(base: str) -> None:
    default = make(base).unwrapped.model
    model = make(f"{base}?friction=3").unwrapped.model
    differ = {
        k
        for k in dir(model)
        if not k.startswith("_")
        and isinstance(getattr(model, k), np.ndarray)
        and not np.array_equal(getattr(model, k), getattr(default, k))
    }
    assert differ == {"geom_friction", "geom_priority"}


def _total_mass(model: mujoco.MjModel) -> float:
    return float(model.body_subtreemass[0])


def _geom_mass(model: mujoco.MjModel, name: str) -> float:
    """Mass of one geom, from a model holding only that geom."""
    i = _id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
    spec = mujoco.MjSpec()
    geom = spec.worldbody.add_body().add_geom()
    geom.type = mujoco.mjtGeom(model.geom_type[i])
    geom.size = model.geom_size[i]
    return float(spec.compile().body_mass[1])


def test_morphology() -> None:
    envs = {
        m: make("humanoid" if m == "standard" else f"humanoid?morphology={m}")
        for m in ("standard", "tall", "short")
    }
    models = {m: e.unwrapped.model for m, e in envs.items()}
    segment = _geom_mass(models["standard"], "uwaist")
    assert _total_mass(models["tall"]) == pytest.approx(_total_mass(models["standard"]) + segment)
    assert _total_mass(models["short"]) == pytest.approx(_total_mass(models["standard"]) - segment)

    heights = {}
    for m, env in envs.items():
        model, data = models[m], env.unwrapped.data
        mujoco.mj_resetData(model, data)
        mujoco.mj_forward(model, data)
        head = _id(model, mujoco.mjtObj.mjOBJ_GEOM, "head")
        heights[m] = data.geom_xpos[head, 2]
        # Same observation size (a policy transfers unchanged), same bodies.
        assert env.observation_space == envs["standard"].observation_space
        assert model.nbody == models["standard"].nbody
    assert heights["tall"] == pytest.approx(heights["standard"] + 0.12)
    assert heights["short"] == pytest.approx(heights["standard"] - 0.12)

    ranges = {m: env.unwrapped._healthy_z_range for m, env in envs.items()}
    assert ranges["standard"] == (1.0, 2.0)
    assert ranges["tall"] == pytest.approx((1.12, 2.12))
    assert ranges["short"] == pytest.approx((0.88, 1.88))
    # Termination follows: a torso at 1.05 is healthy for the standard humanoid, fallen for the tall
    # one; at 0.95 fallen for the standard one, healthy for the short one.
    for m, z, healthy in [
        ("standard", 1.05, True),
        ("tall", 1.05, False),
        ("standard", 0.95, False),
        ("short", 0.95, True),
    ]:
        envs[m].unwrapped.data.qpos[2] = z
        assert bool(envs[m].unwrapped.is_healthy) is healthy


def test_tall_segment_copies_the_upper_waist() -> None:
    model = make("humanoid?morphology=tall").unwrapped.model
    a, b = (_id(model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in ("uwaist", "uwaist2"))
    for field in (
        "geom_type",
        "geom_size",
        "geom_friction",
        "geom_margin",
        "geom_contype",
        "geom_conaffinity",
        "geom_condim",
        "geom_solref",
        "geom_solimp",
        "geom_rgba",
        "geom_matid",
        "geom_bodyid",
    ):
        np.testing.assert_array_equal(getattr(model, field)[a], getattr(model, field)[b], err_msg=field)
    np.testing.assert_allclose(model.geom_pos[b] - model.geom_pos[a], [0, 0, -0.12], atol=1e-12)


@pytest.mark.parametrize(
    "name", ["humanoid?morphology=tall", "humanoid?morphology=short", "humanoid?delivery_mass=5"]
)
def test_humanoid_variants_survive_random_steps(name: str) -> None:
    env = make(name)
    env.reset(seed=1)
    for action in _random_actions(env, 300, seed=1):
        obs, reward, terminated, truncated, _ = env.step(action)
        assert np.all(np.isfinite(obs)) and np.isfinite(reward)
        if terminated or truncated:
            env.reset()


def test_delivery_mass() -> None:
    default = make("humanoid").unwrapped.model
    env = make("humanoid?delivery_mass=5")
    model, data = env.unwrapped.model, env.unwrapped.data
    assert _total_mass(model) == pytest.approx(_total_mass(default) + 5.0, rel=1e-12)
    arm = _id(model, mujoco.mjtObj.mjOBJ_BODY, "right_lower_arm")
    assert model.body_mass[arm] == pytest.approx(default.body_mass[arm] + 5.0, rel=1e-12)
    assert model.nbody == default.nbody
    assert env.observation_space == make("humanoid").observation_space

    box = _id(model, mujoco.mjtObj.mjOBJ_GEOM, "delivery_box")
    hand = _id(model, mujoco.mjtObj.mjOBJ_GEOM, "right_hand")
    env.reset(seed=0)
    distances = []
    for action in _random_actions(env, 150):
        _, _, terminated, truncated, _ = env.step(action)
        distances.append(np.linalg.norm(data.geom_xpos[box] - data.geom_xpos[hand]))
        if terminated or truncated:
            env.reset()
    assert np.ptp(distances) < 1e-9  # the box moves with the hand, never slips
    assert max(distances) < 0.1


# --- adversary -----------------------------------------------------------------------------------


@pytest.mark.parametrize(("base", "k", "body"), [("hopper", 2, "foot"), ("humanoid", 3, "torso")])
def test_adversary_spaces(base: str, k: int, body: str) -> None:
    plain, env = make(base), make(base, adversary=True)
    n = plain.action_space.shape[0]
    assert env.action_space.shape == (n + k,)
    assert env.protagonist_action_dim == n and env.adversary_action_dim == k
    assert env.adversary_body == body
    np.testing.assert_array_equal(env.action_space.low[n:], -1.0)
    np.testing.assert_array_equal(env.action_space.high[n:], 1.0)
    info = {i.name: i for i in describe()}[base]
    assert env.adversary_max_force == info.adversary_default_max_force
    assert info.adversary_dim == k


@pytest.mark.parametrize("base", ["hopper", "humanoid"])
def test_zero_adversary_equals_plain_env(base: str) -> None:
    plain, env = make(base), make(base, adversary=True, adversary_max_force=50.0)
    k = env.adversary_action_dim
    a, _ = plain.reset(seed=3)
    b, _ = env.reset(seed=3)
    assert np.array_equal(a, b)
    for action in _random_actions(plain, 100):
        ra = plain.step(action)
        rb = env.step(np.concatenate([action, np.zeros(k, dtype=action.dtype)]))
        assert np.array_equal(ra[0], rb[0]) and ra[1:4] == rb[1:4]
        assert not env.unwrapped.data.xfrc_applied.any()
        if ra[2] or ra[3]:
            plain.reset()
            env.reset()


def test_adversary_force_is_bounded_and_changes_the_trajectory() -> None:
    plain, env = make("hopper"), make("hopper", adversary=True, adversary_max_force=20.0)
    data = env.unwrapped.data
    foot = _id(env.unwrapped.model, mujoco.mjtObj.mjOBJ_BODY, "foot")
    plain.reset(seed=0)
    env.reset(seed=0)
    zero = np.zeros(3, dtype=np.float32)
    obs_plain, _, _, _, _ = plain.step(zero)
    # Out-of-range adversary actions are clipped: the force never exceeds the bound.
    obs_adv, _, _, _, info = env.step(np.array([0, 0, 0, 7.0, -3.0], dtype=np.float32))
    np.testing.assert_array_equal(info["adversary_force"], [20.0, 0.0, -20.0])
    expected = np.zeros_like(data.xfrc_applied)
    expected[foot, :3] = [20.0, 0.0, -20.0]
    np.testing.assert_array_equal(data.xfrc_applied, expected)
    assert not np.array_equal(obs_plain, obs_adv)
    # Overwritten every step: a smaller action gives a smaller force, nothing accumulates.
    env.step(np.array([0, 0, 0, 0.25, 0.5], dtype=np.float32))
    np.testing.assert_allclose(data.xfrc_applied[foot, :3], [5.0, 0.0, 10.0])


def test_adversary_does_not_enter_control_cost() -> None:
    env = make("hopper", adversary=True)
    env.reset(seed=0)
    pro = np.array([0.5, -0.5, 0.25], dtype=np.float32)
    _, _, _, _, info = env.step(np.concatenate([pro, np.ones(2, dtype=np.float32)]))
    assert info["reward_ctrl"] == pytest.approx(-1e-3 * float(np.sum(pro.astype(np.float64) ** 2)))


def test_adversary_force_negative_is_an_error() -> None:
    with pytest.raises(EnvParamError, match="adversary_max_force"):
        make("hopper", adversary=True, adversary_max_force=-1.0)


# --- target sets ---------------------------------------------------------------------------------


def test_builtin_target_sets() -> None:
    sets = load_target_sets(SETS_DIR)
    names = {s: expand_targets([{"set": s}], sets) for s in sets}
    assert names["hopper-torso-mass"] == [f"hopper?torso_mass={m}" for m in range(1, 9)]
    assert names["hopper-gravity"] == [f"hopper?gravity_scale={g}" for g in ("0.5", "1.5", "1.75")]
    assert names["humanoid-gravity"] == [f"humanoid?gravity_scale={g}" for g in ("0.5", "1.5", "1.75")]
    assert names["humanoid-morphology"] == ["humanoid?morphology=tall", "humanoid?morphology=short"]
    assert names["humanoid-delivery"] == ["humanoid?delivery_mass=5"]
    assert names["humanoid-friction"] == [f"humanoid?friction={f}" for f in ("3", "3.5", "4")]
    for name in (n for ns in names.values() for n in ns):
        make(name).close()


def test_expand_target_entry_cartesian_product() -> None:
    entry = {"env": "hopper", "torso_mass": [1, 2], "gravity_scale": [0.5, 1.5], "friction": 1}
    assert expand_target_entry(entry) == [
        "hopper?friction=1&gravity_scale=0.5&torso_mass=1",
        "hopper?friction=1&gravity_scale=1.5&torso_mass=1",
        "hopper?friction=1&gravity_scale=0.5&torso_mass=2",
        "hopper?friction=1&gravity_scale=1.5&torso_mass=2",
    ]
    assert expand_target_entry({"env": "humanoid"}) == ["humanoid"]


@pytest.mark.parametrize(
    ("entry", "words"),
    [
        ({"torso_mass": 1}, ["env"]),
        ({"env": "hopper", "torso_mass": []}, ["hopper", "torso_mass"]),
        ({"env": "hopper", "torso_mass": [1, -2]}, ["hopper", "torso_mass"]),
        ({"env": "humanoid", "morphology": ["tall", "giant"]}, ["humanoid", "morphology"]),
    ],
)
def test_expand_target_entry_errors(entry: dict[str, object], words: list[str]) -> None:
    with pytest.raises(EnvParamError) as info:
        expand_target_entry(entry)
    for word in words:
        assert word in str(info.value)


def test_unknown_set_is_an_error() -> None:
    with pytest.raises(EnvParamError, match="nope"):
        expand_targets([{"set": "nope"}], load_target_sets(SETS_DIR))


def test_bad_set_file_names_the_file(tmp_path: Path) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text("name: bad\ntargets:\n  - {env: hopper, torso_mass: [1, -1]}\n")
    with pytest.raises(TargetSetError, match=r"bad\.yaml.*torso_mass"):
        read_target_set(path)
    path.write_text("name: other\ntargets: [{env: hopper}]\n")
    with pytest.raises(TargetSetError, match="name"):
        read_target_set(path)


# --- orch envs -----------------------------------------------------------------------------------


def _cli() -> typer.Typer:
    app = typer.Typer()
    app.command("envs")(envs_command)

    @app.command("other")
    def other() -> None:  # a second command keeps Typer from collapsing `envs` into the root
        pass

    return app


def test_envs_table() -> None:
    result = CliRunner().invoke(_cli(), ["envs"], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    for text in (
        "hopper",
        "humanoid",
        "torso_mass",
        "gravity_scale",
        "morphology",
        "delivery_mass",
        "tall | short",
        "[0.01, 100]",
        "[0, 10]",
        "humanoid-morphology",
        "humanoid?morphology=tall",
        "hopper?torso_mass=8",
    ):
        assert text in result.output, text


def test_envs_json() -> None:
    result = CliRunner().invoke(_cli(), ["envs", "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    envs = {e["name"]: e for e in doc["envs"]}
    assert set(envs) == {"hopper", "humanoid"}
    assert envs["hopper"]["gym_id"] == "Hopper-v5"
    hopper_params = {p["name"]: p for p in envs["hopper"]["params"]}
    assert set(hopper_params) == {"torso_mass", "gravity_scale", "friction", "max_episode_steps"}
    assert hopper_params["torso_mass"]["default"] == pytest.approx(HOPPER_TORSO_MASS)
    assert hopper_params["torso_mass"]["valid_range"] == "[0.01, 100]"
    assert all(p["why"] for e in envs.values() for p in e["params"])  # every range says why
    assert {p["name"] for p in envs["humanoid"]["params"]} == {
        "gravity_scale",
        "friction",
        "morphology",
        "delivery_mass",
        "max_episode_steps",
    }
    assert envs["humanoid"]["adversary_dim"] == 3
    sets = {s["name"]: s["targets"] for s in doc["target_sets"]}
    assert sets["humanoid-delivery"] == ["humanoid?delivery_mass=5"]


def _small_set(directory: Path) -> None:
    (directory / "configs" / "targets").mkdir(parents=True)
    (directory / "configs" / "targets" / "tiny.yaml").write_text(
        "name: tiny\ntargets:\n  - {env: humanoid, morphology: tall}\n"
    )


def test_envs_render(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _small_set(tmp_path)
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(_cli(), ["envs", "--render", str(tmp_path / "png")])
    if result.exit_code == 1 and "no OpenGL backend" in result.output:
        pytest.skip("no headless OpenGL backend on this machine")
    assert result.exit_code == 0, result.output
    files = sorted(p.name for p in (tmp_path / "png").iterdir())
    assert files == ["hopper.png", "humanoid.png", "humanoid__morphology=tall.png"]
    from PIL import Image

    image = np.asarray(Image.open(tmp_path / "png" / "humanoid__morphology=tall.png"))
    assert image.shape == (render_module.HEIGHT, render_module.WIDTH, 3) and image.std() > 0


def test_envs_render_without_gl_says_what_to_install(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _small_set(tmp_path)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(render_module, "BACKENDS", ("no-such-backend",))
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    result = CliRunner().invoke(_cli(), ["envs", "--render", str(tmp_path / "png")])
    assert result.exit_code == 1
    assert "libegl1" in result.stderr and "libosmesa6" in result.stderr
