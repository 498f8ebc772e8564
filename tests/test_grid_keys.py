"""Hostile grid files, ranges, limits, and the README's key tables against the declarations."""

from __future__ import annotations

import dataclasses
import re
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from orchestrator.errors import MAX_MESSAGE, SpecError
from orchestrator.grid.keys import EVALUATE_KEYS, GridLimits, key_tables
from orchestrator.grid.spec import TRAIN_KEYS, parse_grid
from workers.config import TrainConfig, grid_keys
from workers.envs.params import PARAMS

ROOT = Path(__file__).resolve().parent.parent

GRID = """\
name: g
source: hopper
train:
  algorithm: ppo
  clip: [0.01, 0.2]
  seed: [0, 1]
  num_envs: 2
  horizon: 64
  batch_size: 32
  total_timesteps: 1000
evaluate:
  episodes: 3
  steps_per_seed: 100
  targets: [hopper, "hopper?torso_mass=2"]
"""


def _set(key: str, value: str) -> str:
    """GRID with `train.key` (or `evaluate.key`) set to the YAML text `value`."""
    lines = GRID.splitlines(keepends=True)
    for i, line in enumerate(lines):
        if line.startswith(f"  {key}:"):
            lines[i] = f"  {key}: {value}\n"
            return "".join(lines)
    at = lines.index("evaluate:\n")
    return "".join([*lines[:at], f"  {key}: {value}\n", *lines[at:]])


def _bomb(depth: int) -> str:
    lines = ["a0: &a0 [x, x, x, x, x, x, x, x, x, x]"]
    for i in range(1, depth):
        lines.append(f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 10) + "]")
    return "\n".join(lines) + "\n" + GRID


HOSTILE = {
    # YAML itself
    "alias bomb": (_bomb(5), "alias"),
    "alias in a valid place": (
        GRID.replace("clip: [0.01, 0.2]", "clip: &c [0.01, 0.2]") + "variants: [{clip: *c}]\n",
        "alias",
    ),
    "duplicate train key": (GRID.replace("  num_envs: 2\n", "  num_envs: 2\n  num_envs: 4\n"), "line 8"),
    "duplicate top key": (GRID + "name: h\n", "duplicate key 'name'"),
    "duplicate key in a flow mapping": (
        GRID.replace("targets: [hopper,", "targets: [{env: hopper, env: hopper},"),
        "duplicate key 'env'",
    ),
    "100k nested brackets": ("train: " + "[" * 100_000 + "]" * 100_000 + "\n", "nested"),
    "int of 5000 digits": (_set("seed", "9" * 5000), "malformed YAML"),
    # names
    "name ending in a newline": (GRID.replace("name: g", 'name: "g\\n"'), "name"),
    "group name ending in a newline": (GRID + '  groups: {"light\\n": [hopper]}\n', "group names"),
    # integers and floats past any range
    "seed 2^63": (_set("seed", str(2**63)), "train.seed"),
    "seed 2^64 in an axis": (_set("seed", f"[0, {2**64}]"), "train.seed[1]"),
    "total_timesteps 1e20": (_set("total_timesteps", "1.0e+20"), "train.total_timesteps"),
    "lr of 400 digits": (_set("lr", "1" + "0" * 400), "train.lr"),
    "num_envs 1e9": (_set("num_envs", "1.0e+9"), "train.num_envs"),
    "horizon 1e12": (_set("horizon", "1.0e+12"), "train.horizon"),
    "entropy_coef 1e308": (_set("entropy_coef", "1.0e+308"), "train.entropy_coef"),
    "vf_coef 1e308": (_set("vf_coef", "1.0e+308"), "train.vf_coef"),
    "epochs 1e6": (_set("epochs", "1000000"), "train.epochs"),
    "adversary force 1e308": (_set("adversary_max_force", "1.0e+308"), "train.adversary_max_force"),
    "snapshot_every 1e9": (_set("snapshot_every", "1000000000"), "train.snapshot_every"),
    "samples per iteration past 2^20": (
        _set("num_envs", "1024").replace("horizon: 64", "horizon: 2048"),
        "train.horizon",
    ),
    "iterations past 10^6": (_set("total_timesteps", "10000000000"), "train.total_timesteps"),
    "episodes 1e12": (GRID.replace("episodes: 3", "episodes: 1.0e+12"), "evaluate.episodes"),
    "steps_per_seed 1e12": (
        GRID.replace("steps_per_seed: 100", "steps_per_seed: 1.0e+12"),
        "evaluate.steps_per_seed",
    ),
    "torso_mass 1e308": (GRID.replace("torso_mass=2", "torso_mass=1e308"), "evaluate.targets[1]"),
    "gravity_scale 1e308": (GRID.replace("torso_mass=2", "gravity_scale=1e308"), "evaluate.targets[1]"),
    "friction 1e3": (GRID.replace('"hopper?torso_mass=2"', "{env: hopper, friction: 1000}"), "friction"),
    "delivery_mass 1e6 source": (
        GRID.replace("source: hopper", "source: humanoid?delivery_mass=1000000"),
        "source",
    ),
    "target entry of 10^6 targets": (
        GRID.replace(
            '"hopper?torso_mass=2"',
            "{env: hopper, torso_mass: [" + ", ".join(str(1 + i / 100) for i in range(100)) + "], "
            "gravity_scale: [" + ", ".join(str(i / 100) for i in range(100)) + "], "
            "friction: [" + ", ".join(str(i / 10) for i in range(100)) + "], "
            "}",
        ),
        "targets",
    ),
    # values echoed back
    "a key of 1000 characters": (_set("k" * 1000, "1"), "unknown key"),
    "a value of 100k characters": (_set("clip_schedule", "x" * 100_000), "train.clip_schedule"),
    "a name of 100k characters": (GRID.replace("name: g", "name: " + "n" * 100_000), "name"),
}


@pytest.mark.parametrize("case", sorted(HOSTILE))
def test_hostile_grids_are_one_short_line(case: str) -> None:
    text, expected = HOSTILE[case]
    with pytest.raises(SpecError) as info:
        parse_grid(text, "g.yaml")
    message = str(info.value)
    assert expected in message
    assert "\n" not in message
    assert len(message) <= MAX_MESSAGE
    assert info.value.exit_code == 2


def test_duplicate_keys_name_both_lines() -> None:
    text = GRID.replace("  num_envs: 2\n", "  num_envs: 2\n  num_envs: 4\n")
    with pytest.raises(SpecError, match=r"line 8: duplicate key 'num_envs' \(first given at line 7\)"):
        parse_grid(text, "g.yaml")


def test_duplicate_keys_in_a_target_set_are_refused(tmp_path: Path) -> None:
    from workers.envs.sets import TargetSetError, read_target_set

    path = tmp_path / "s.yaml"
    path.write_text("name: s\ntargets:\n  - {env: hopper}\ntargets:\n  - {env: humanoid}\n")
    with pytest.raises(TargetSetError, match=r"line 4: duplicate key .targets. \(first given at line 2\)"):
        read_target_set(path)


def test_target_set_aliases_are_refused(tmp_path: Path) -> None:
    from workers.envs.sets import TargetSetError, read_target_set

    path = tmp_path / "s.yaml"
    path.write_text("name: s\ndescription: &d x\ntargets:\n  - {env: hopper, torso_mass: *d}\n")
    with pytest.raises(TargetSetError, match="alias"):
        read_target_set(path)


@pytest.mark.parametrize("name", ["hopper\n", "hopper?torso_mass=2\n"])
def test_target_names_are_matched_whole(name: str) -> None:
    from workers.envs import EnvParamError, parse_target

    with pytest.raises(EnvParamError):
        parse_target(name)


# --- limits on the grid's size ----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("limits", "variable"),
    [
        (GridLimits(runs=3), "ORCH_MAX_RUNS"),
        (GridLimits(train_steps=1000), "ORCH_MAX_TRAIN_STEPS"),
        (GridLimits(eval_steps=1000), "ORCH_MAX_EVAL_STEPS"),
    ],
)
def test_a_grid_past_a_limit_names_the_variable_that_raises_it(limits: GridLimits, variable: str) -> None:
    with pytest.raises(SpecError, match="more than the limit") as info:
        parse_grid(GRID, "g.yaml", limits=limits)
    assert info.value.hint is not None and variable in info.value.hint


def test_the_run_limit_is_checked_before_the_product_is_built() -> None:
    seeds = "[" + ", ".join(map(str, range(1000))) + "]"
    text = _set("seed", seeds).replace(
        "clip: [0.01, 0.2]", "clip: [" + ", ".join(f"0.{i:03d}" for i in range(1, 1000)) + "]"
    )
    with pytest.raises(SpecError, match="999,000 is more than the limit of 100,000"):
        parse_grid(text, "g.yaml")  # would take minutes and gigabytes if it expanded first


def test_limits_are_raised_from_the_environment() -> None:
    assert GridLimits.from_env({"ORCH_MAX_RUNS": "3"}).runs == 3
    assert GridLimits.from_env({"ORCH_MAX_TRAIN_STEPS": "1e12"}).train_steps == 10**12
    assert GridLimits.from_env({}) == GridLimits()
    with pytest.raises(SpecError, match="ORCH_MAX_RUNS"):
        GridLimits.from_env({"ORCH_MAX_RUNS": "lots"})


# --- the CLI: a dry run validates what a submit validates -------------------------------------------


@pytest.mark.parametrize("case", ["seed 2^63", "total_timesteps 1e20", "alias bomb", "100k nested brackets"])
@pytest.mark.parametrize("dry_run", [True, False])
def test_submit_and_dry_run_refuse_alike(case: str, dry_run: bool, tmp_path: Path) -> None:
    from orchestrator.cli import app

    grid = tmp_path / "g.yaml"
    grid.write_text(HOSTILE[case][0])
    db = tmp_path / "orch.db"
    args = ["submit", str(grid), "--db", f"sqlite:///{db}", *(["--dry-run"] if dry_run else [])]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert lines[0].startswith("error: ") and len(lines) <= 2  # the error, and a hint
    assert all(len(line) < MAX_MESSAGE + 20 for line in lines)
    assert not db.exists()


# --- MuJoCo's reason is kept --------------------------------------------------------------------------


def test_a_model_mujoco_refuses_keeps_the_reason_on_one_line() -> None:
    from workers.envs.errors import ModelError
    from workers.envs.model import compile_for_env, load_spec

    spec = load_spec("hopper")
    spec.geom("torso_geom").mass = -1
    with pytest.raises(ModelError) as info:
        compile_for_env(spec, 8, 8)
    message = str(info.value)
    assert "mass, inertia or density are negative" in message  # MuJoCo's reason ...
    assert "torso_geom" in message and "line" in message  # ... and where
    assert "\n" not in message


# --- one definition of the keys -----------------------------------------------------------------------


def test_every_key_is_declared_once_with_doc_and_range() -> None:
    fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    assert set(TRAIN_KEYS) == set(fields) - {"source"}
    for name, spec in TRAIN_KEYS.items():
        assert spec.doc and spec.doc == fields[name].metadata["doc"]
        if spec.range.kind in ("int", "float"):
            assert spec.range.lo is not None and spec.range.hi is not None, name
            assert spec.range.why, name
    for base, params in PARAMS.items():
        for p in params:
            assert p.why, (base, p.name)
            if p.kind == "float":
                assert p.minimum is not None and p.maximum is not None, (base, p.name)
    for name, spec in EVALUATE_KEYS.items():
        if spec.range.kind in ("int", "float"):
            assert spec.range.lo is not None and spec.range.hi is not None and spec.range.why, name


@pytest.mark.parametrize("name", sorted(grid_keys()))
def test_trainconfig_refuses_what_the_grid_refuses(name: str) -> None:
    spec = TRAIN_KEYS[name]
    bad = "nope" if spec.range.kind == "choice" else (spec.range.hi or 0) * 10 + 1
    with pytest.raises(ValueError, match=name):
        TrainConfig(**{name: bad})
    with pytest.raises(SpecError, match=f"train.{name}"):
        parse_grid(_set(name, str(bad)), "g.yaml")


def test_spec_does_not_import_torch() -> None:
    import subprocess

    code = "import sys, orchestrator.grid.spec, orchestrator.grid.keys; sys.exit('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


def test_readme_key_tables_are_the_generated_ones() -> None:
    readme = (ROOT / "README.md").read_text()
    found = re.search(r"<!-- key tables:[^\n]*-->\n(.*?)<!-- end of key tables -->", readme, re.S)
    assert found, "README.md lost its key-table markers"
    assert found.group(1) == key_tables(), "regenerate with `python -m orchestrator.grid.keys`"
    for key in [*TRAIN_KEYS, *EVALUATE_KEYS, "vf_coef"]:
        assert f"| `{key}` |" in found.group(1), key
    for params in PARAMS.values():
        for p in params:
            assert f"| `{p.name}` |" in found.group(1)
