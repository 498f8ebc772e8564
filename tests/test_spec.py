from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from db.models import PROTOCOL
from orchestrator.errors import SpecError
from orchestrator.grid.spec import TRAIN_KEYS, Budget, EvaluateSpec, load_grid, parse_grid, run_key

GRID = """
name: g
source: hopper
train:
  algorithm: ppo
  clip: [0.01, 0.2]
  seed: [0, 1, 2]
  num_envs: 2
  horizon: 64
  batch_size: 32
  total_timesteps: 1000
  snapshot_every: 2
evaluate:
  episodes: 3
  steps_per_seed: 100
  targets:
    - hopper
    - {env: hopper, torso_mass: [1, 2, 3]}
    - "hopper?gravity_scale=1.5"
  groups:
    light: ["hopper?torso_mass=1", "hopper?torso_mass=2.0"]
"""


def test_every_list_is_an_axis_and_the_product_is_expanded() -> None:
    grid = parse_grid(GRID, "g.yaml")
    assert len(grid.runs) == 6
    combos = {(r.clip, r.seed) for r in grid.runs}
    assert combos == {(c, s) for c in (0.01, 0.2) for s in (0, 1, 2)}
    assert all(r.config["num_envs"] == 2 and r.config["source"] == "hopper" for r in grid.runs)


def test_run_sizes_follow_the_budget() -> None:
    run = parse_grid(GRID, "g.yaml").runs[0]
    assert run.total_iterations == 8  # ceil(1000 / (2 * 64))
    assert run.total_timesteps == 8 * 128
    assert run.snapshots == 4  # iterations 2, 4, 6, 8


def test_targets_expand_to_canonical_names_and_groups_are_canonicalised() -> None:
    grid = parse_grid(GRID, "g.yaml")
    assert grid.evaluate.targets == (
        "hopper",
        "hopper?torso_mass=1",
        "hopper?torso_mass=2",
        "hopper?torso_mass=3",
        "hopper?gravity_scale=1.5",
    )
    assert grid.evaluate.groups == {"light": ("hopper?torso_mass=1", "hopper?torso_mass=2")}
    assert grid.eval_episodes == 6 * 4 * 5 * 3


def test_target_sets_are_included_by_name() -> None:
    text = GRID.replace("    - hopper\n", "    - {set: hopper-torso-mass}\n")
    grid = parse_grid(text, "g.yaml")
    assert [t for t in grid.evaluate.targets if "torso_mass" in t] == [
        f"hopper?torso_mass={m}" for m in range(1, 9)
    ]


def test_run_key_is_a_hash_of_the_resolved_config() -> None:
    a = parse_grid(GRID, "g.yaml")
    b = parse_grid(GRID.replace("clip: [0.01, 0.2]", "clip: [0.2, 0.01]"), "other.yaml")
    assert {r.key for r in a.runs} == {r.key for r in b.runs}
    assert len({r.key for r in a.runs}) == 6
    # a default written out explicitly resolves to the same run
    c = parse_grid(GRID.replace("  seed: [0, 1, 2]\n", "  seed: [0, 1, 2]\n  gamma: 0.99\n"), "c.yaml")
    assert {r.key for r in a.runs} == {r.key for r in c.runs}
    run = a.runs[0]
    changed = dict(run.config, lr=1e-4)
    assert run_key(changed) != run.key
    assert run_key(dict(reversed(list(run.config.items())))) == run.key


def test_rarl_only_keys_do_not_split_ppo_runs() -> None:
    text = GRID.replace("  algorithm: ppo\n", "  algorithm: ppo\n  adversary_entropy_coef: [0.0, 0.001]\n")
    assert len(parse_grid(text, "g.yaml").runs) == 6


def test_every_train_key_is_a_trainconfig_field() -> None:
    import dataclasses

    from workers.config import TrainConfig

    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    assert set(TRAIN_KEYS) | {"source"} == fields
    defaults = TrainConfig()
    for key, spec in TRAIN_KEYS.items():
        assert getattr(defaults, key) == spec.default, key


def test_grid_configs_build_trainconfigs() -> None:
    from workers.config import TrainConfig

    for run in parse_grid(GRID, "g.yaml").runs:
        assert TrainConfig.from_dict(run.config).clip == run.clip


def _bad(replace: str, by: str) -> str:
    assert replace in GRID
    return GRID.replace(replace, by)


BAD_CASES = {
    "unknown train key": (_bad("  horizon: 64\n", "  horizon: 64\n  horizn: 64\n"), "train.horizn"),
    "unknown top key": (GRID + "sched: 1\n", "sched"),
    "unknown evaluate key": (_bad("  episodes: 3\n", "  episodes: 3\n  episode: 3\n"), "evaluate.episode"),
    "wrong type": (_bad("horizon: 64", "horizon: lots"), "train.horizon"),
    "wrong type in axis": (_bad("clip: [0.01, 0.2]", "clip: [0.01, high]"), "train.clip[1]"),
    "zero budget": (_bad("total_timesteps: 1000", "total_timesteps: 0"), "train.total_timesteps"),
    "negative budget": (_bad("total_timesteps: 1000", "total_timesteps: -5"), "train.total_timesteps"),
    "empty axis": (_bad("seed: [0, 1, 2]", "seed: []"), "train.seed"),
    "unknown algorithm": (_bad("algorithm: ppo", "algorithm: trpo"), "train.algorithm"),
    "clip out of range": (_bad("clip: [0.01, 0.2]", "clip: 1.5"), "train.clip"),
    "unknown target parameter": (
        _bad("torso_mass: [1, 2, 3]", "torso_weight: [1, 2, 3]"),
        "evaluate.targets[1]",
    ),
    "bad target value": (_bad("torso_mass: [1, 2, 3]", "torso_mass: [1, -2, 3]"), "evaluate.targets[1]"),
    "unknown target env": (_bad("    - hopper\n", "    - walker\n"), "evaluate.targets[0]"),
    "name with slash": (_bad("name: g", "name: a/b"), "name"),
    "name with dots": (_bad("name: g", "name: .."), "name"),
    "target name with dots": (_bad("    - hopper\n", "    - ../hopper\n"), "evaluate.targets[0]"),
    "malformed yaml": ("name: g\ntrain: [unclosed\n", "malformed YAML"),
    "not a mapping": ("- just\n- a list\n", "mapping"),
    "missing name": (_bad("name: g\n", ""), "name"),
    "empty targets": (
        GRID[: GRID.index("  targets:")] + "  targets: []\n",
        "evaluate.targets",
    ),
    "group names a target not evaluated": (
        _bad('"hopper?torso_mass=2.0"]', '"hopper?torso_mass=7"]'),
        "evaluate.groups.light",
    ),
    "batch larger than horizon": (_bad("batch_size: 32", "batch_size: 128"), "train.batch_size"),
    "bool where a number goes": (_bad("num_envs: 2", "num_envs: true"), "train.num_envs"),
    "unknown target set": (_bad("    - hopper\n", "    - {set: nope}\n"), "evaluate.targets[0].set"),
    "bad source": (_bad("source: hopper", "source: hopper?torso_mass=0"), "source"),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_grids_are_one_clear_error_naming_file_and_key(case: str, tmp_path: Path) -> None:
    text, key = BAD_CASES[case]
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(SpecError) as info:
        load_grid(path, available_algorithms=("ppo",))
    message = str(info.value)
    assert message.startswith(str(path))
    assert key in message
    assert "\n" not in message


def test_missing_file_is_a_spec_error(tmp_path: Path) -> None:
    with pytest.raises(SpecError, match="no such file"):
        load_grid(tmp_path / "nope.yaml")


def test_algorithm_not_yet_available_is_refused() -> None:
    text = GRID.replace("algorithm: ppo", "algorithm: [ppo, rarl]")
    with pytest.raises(SpecError, match="not available"):
        parse_grid(text, "g.yaml", available_algorithms=("ppo",))


def test_quickstart_config_is_valid() -> None:
    grid = load_grid(Path(__file__).parent.parent / "configs" / "quickstart.yaml")
    assert len(grid.runs) == 2 and len(grid.evaluate.targets) == 3


def test_yaml_scientific_notation_without_dot_is_a_number() -> None:
    grid = parse_grid(
        textwrap.dedent(GRID).replace("  num_envs: 2\n", "  num_envs: 2\n  lr: 3e-4\n"), "g.yaml"
    )
    assert grid.runs[0].config["lr"] == pytest.approx(3e-4)


def test_every_algorithm_submit_accepts_is_one_the_workers_build() -> None:
    from orchestrator.commands.experiments import _available_algorithms
    from workers.config import ALGORITHMS, RARL_ALGORITHMS, TrainConfig
    from workers.train import make_algorithm

    available = _available_algorithms()
    assert set(available) <= set(ALGORITHMS) and "ppo" in available
    for algorithm in available:
        built = make_algorithm(TrainConfig(algorithm=algorithm, num_envs=1, horizon=8, batch_size=8))
        try:
            assert built.roles[0] == "protagonist", algorithm
            assert ("adversary" in built.roles) == (algorithm in RARL_ALGORITHMS), algorithm
        finally:
            built.close()
    text = GRID.replace("algorithm: ppo", f"algorithm: [{', '.join(available)}]")
    assert {r.algorithm for r in parse_grid(text, "g.yaml", available_algorithms=available).runs} == set(
        available
    )


VARIANTS = (
    GRID.replace("  clip: [0.01, 0.2]\n", "  clip: 0.2\n")
    + """
variants:
  - {algorithm: ppo}
  - {algorithm: ppo, clip: [0.01, 0.025]}
  - {algorithm: ppo, clip: 0.01, lr_schedule: linear}
"""
)


def test_variants_are_a_union_of_sub_grids_over_the_shared_keys() -> None:
    grid = parse_grid(VARIANTS, "v.yaml")
    combos = sorted((r.clip, r.config["lr_schedule"], r.seed) for r in grid.runs)
    expected = sorted(
        [(c, "constant", s) for c in (0.2, 0.01, 0.025) for s in (0, 1, 2)]
        + [(0.01, "linear", s) for s in (0, 1, 2)]
    )
    assert combos == expected
    assert all(r.config["num_envs"] == 2 for r in grid.runs)


def test_variants_that_overlap_give_each_run_once() -> None:
    text = VARIANTS + "  - {algorithm: ppo, clip: 0.2}\n"
    assert len(parse_grid(text, "v.yaml").runs) == len(parse_grid(VARIANTS, "v.yaml").runs)


@pytest.mark.parametrize(
    ("tail", "key"),
    [
        ("variants: []\n", "variants"),
        ("variants: {algorithm: ppo}\n", "variants"),
        ("variants:\n  - clip\n", "variants[0]"),
        ("variants:\n  - {clip: [0.1, -1]}\n", "variants[0].clip[1]"),
        ("variants:\n  - {algorithm: ppo}\n  - {clipp: 0.1}\n", "variants[1].clipp"),
        ("variants:\n  - {seed: []}\n", "variants[0].seed"),
    ],
)
def test_bad_variants_name_the_variant_and_key(tail: str, key: str) -> None:
    with pytest.raises(SpecError) as info:
        parse_grid(GRID + tail, "v.yaml")
    assert f"v.yaml: {key}:" in str(info.value)


# --- configuration labels -----------------------------------------------------------------------------


def test_runs_differing_only_by_seed_share_one_label() -> None:
    from orchestrator.grid.labels import configuration_labels

    runs = parse_grid(GRID, "g.yaml").runs
    labels = dict(
        zip(((r.clip, r.seed) for r in runs), configuration_labels([r.config for r in runs]), strict=True)
    )
    assert {labels[(0.01, s)] for s in (0, 1, 2)} == {"ppo clip=0.01"}
    assert {labels[(0.2, s)] for s in (0, 1, 2)} == {"ppo clip=0.2"}
    assert not any("#" in label for label in labels.values())


def test_colliding_configurations_are_numbered_to_the_last_and_seeds_share_the_number() -> None:
    from orchestrator.grid.labels import configuration_labels

    # chi applies only to the PS-Curriculum: without it these configurations differ in no labelled key
    configs = [
        {"algorithm": "rarl", "curriculum": "none", "chi": c, "seed": s}
        for s in (0, 1)
        for c in (0.3, 0.5, 0.7)
    ]
    assert configuration_labels(configs) == ["rarl #1", "rarl #2", "rarl #3"] * 2


def test_labels_are_linear_in_the_runs() -> None:
    from orchestrator.grid.labels import configuration_labels

    configs = [{"algorithm": "ppo", "clip": 0.1 + i % 10 / 100, "seed": i} for i in range(20_000)]
    labels = configuration_labels(configs)  # quadratic (labels.count per label) took minutes here
    assert len(set(labels)) == 10 and labels[0] == labels[10]


def test_the_source_may_be_written_as_targets_are() -> None:
    as_mapping = parse_grid(GRID.replace("source: hopper", "source: {env: hopper, torso_mass: 6}"), "g.yaml")
    as_name = parse_grid(GRID.replace("source: hopper", "source: hopper?torso_mass=6"), "g.yaml")
    assert as_mapping.source == as_name.source == "hopper?torso_mass=6"
    assert [r.key for r in as_mapping.runs] == [r.key for r in as_name.runs]


@pytest.mark.parametrize(
    ("source", "message", "hint"),
    [
        ("{env: hopper, torso_mass: [5, 6]}", "is one env, but the mapping gives 2", "several targets"),
        ("[hopper]", "must be an env name", "parameters go in the name"),
    ],
)
def test_a_source_that_is_not_one_env_is_refused_with_a_hint(source: str, message: str, hint: str) -> None:
    with pytest.raises(SpecError, match=message) as raised:
        parse_grid(GRID.replace("source: hopper", f"source: {source}"), "g.yaml")
    assert raised.value.key == "source" and hint in (raised.value.hint or "")


def test_a_budget_is_the_protocol_or_a_request_whose_key_reads_back() -> None:
    protocol = EvaluateSpec(episodes=3, steps_per_seed=7, deterministic=False).protocol
    assert protocol == Budget(3, 7, False, PROTOCOL) and protocol.key == ""
    request = Budget(8, 1000, False, "validation")
    assert request.key == "e8-s1000-sto"
    assert Budget.from_key(request.key, "validation") == request
    assert Budget.from_key(Budget(2, 5, True, "heldout").key, "heldout") == Budget(2, 5, True, "heldout")
    for not_a_request in ("", None, "e8-s1000", "e8-sx-det", "e8-s1000-det-extra"):
        assert Budget.from_key(not_a_request, "validation") is None
