"""What a new user ran into (issue 27's small things): a typo gets the nearest name, numbers read as
numbers, the report's words and figures say what they show."""

from __future__ import annotations

from pathlib import Path

import pytest
from test_tuning import TUNE, ScriptedScheduler
from typer.testing import CliRunner

from db.session import Database
from orchestrator.cli import app
from orchestrator.errors import BadInputError, SpecError
from orchestrator.grid.spec import parse_grid
from orchestrator.tune.spec import parse_tune
from orchestrator.tune.tuner import Tuner, record_tune
from workers.envs import EnvParamError, parse_target

GRID = """
name: typo
source: hopper
train: {algorithm: ppo, clip: 0.2, num_envs: 1, horizon: 64, batch_size: 32, total_timesteps: 64}
evaluate: {episodes: 1, steps_per_seed: 10, targets: [hopper]}
"""


@pytest.mark.parametrize(
    ("old", "new", "where", "nearest"),
    [
        ("clip: 0.2", "cilp: 0.2", "train.cilp", "clip"),
        ("evaluate:", "evaluat:", "evaluat", "evaluate"),
        ("episodes: 1", "episode: 1", "evaluate.episode", "episodes"),
        ("total_timesteps: 64", "total_timestep: 64", "train.total_timestep", "total_timesteps"),
    ],
)
def test_a_mistyped_grid_key_gets_the_nearest_one(old: str, new: str, where: str, nearest: str) -> None:
    with pytest.raises(SpecError) as caught:
        parse_grid(GRID.replace(old, new), "g.yaml")
    assert str(caught.value) == f"g.yaml: {where}: unknown key; did you mean {nearest}?"
    assert caught.value.hint is not None and caught.value.hint.startswith("known keys: ")


def test_a_key_nothing_is_near_gets_no_guess() -> None:
    with pytest.raises(SpecError) as caught:
        parse_grid(GRID.replace("clip: 0.2", "zzzz: 0.2"), "g.yaml")
    assert str(caught.value) == "g.yaml: train.zzzz: unknown key"


def test_typos_elsewhere_get_the_nearest_name_too(tmp_path: Path) -> None:
    with pytest.raises(SpecError, match=r"search\.entropy_cof: unknown key; did you mean entropy_coef\?"):
        parse_tune(TUNE.replace("entropy_coef: [", "entropy_cof: ["), "t.yaml")
    with pytest.raises(SpecError, match=r"objective\.episode: unknown key; did you mean episodes\?"):
        parse_tune(TUNE.replace("episodes: 2,", "episode: 2,"), "t.yaml")
    with pytest.raises(EnvParamError, match="did you mean torso_mass"):
        parse_target("hopper?torso_mas=6")
    with pytest.raises(SpecError, match=r"init_from\.iteraton: unknown key; did you mean iteration\?"):
        parse_grid(GRID + "init_from: {experiment: x, iteraton: last}\n", "g.yaml")
    from workers.envs.sets import TargetSetError, read_target_set

    path = tmp_path / "heavy.yaml"
    path.write_text("name: heavy\ntarget: [hopper]\n")
    with pytest.raises(TargetSetError, match="did you mean targets"):
        read_target_set(path)
    from orchestrator.grid.additions import resolve_run

    with pytest.raises(BadInputError, match="unknown training key 'lrr'; did you mean lr"):
        resolve_run({"lrr": 0.1}, "hopper")


def test_envs_shows_defaults_as_a_person_reads_them() -> None:
    out = CliRunner().invoke(app, ["envs"]).stdout
    assert "3.6652 kg" in out and "3.66519" not in out
    assert "1000 steps" in out and "13 N" in out


# --- the report ----------------------------------------------------------------------------------


@pytest.fixture
def study_db(db: Database) -> Database:
    """A finished study of four trials, three configurations (one of them poor), none pruned."""
    spec = parse_tune(TUNE.replace("pruner: {type: median, n_startup_trials: 2}", "pruner: none"), "s.yaml")
    record_tune(db, spec)
    tuner = Tuner(db, "study", spec)
    for value in (0.0, 0.01, 0.5, 0.01):
        tuner.study.enqueue_trial({"entropy_coef": value})
    ScriptedScheduler(db, "study", tuner).run()
    return db


def test_the_report_counts_in_words_and_marks_importances_from_few_trials(
    study_db: Database, tmp_path: Path
) -> None:
    page_path = tmp_path / "r.html"
    result = CliRunner().invoke(app, ["report", "study", "-o", str(page_path), "--db", study_db.url])
    assert result.exit_code == 0, result.output
    page = page_path.read_text()
    assert "1 target ·" in page and "1 targets" not in page  # the study's one validation target
    assert "3 configurations × 1 seed (3 runs)" in page
    assert "Parameter importances (PED-ANOVA)" in page
    assert "from 4 complete trials: rough with fewer than 10" in page


def test_each_trial_has_its_colour_and_its_state_its_line(study_db: Database) -> None:
    from orchestrator.tune.report import study_data, trials_figure

    data = study_data(study_db, "study")
    assert data is not None
    lines = [trace.line for trace in trials_figure(data).data]
    assert len({line.color for line in lines}) == 4  # four complete trials, four colours
    assert {line.dash for line in lines} == {"solid"}


def test_the_correlation_is_a_subtitle_clear_of_plotlys_toolbar(study_db: Database) -> None:
    from orchestrator.tune.report import study_data, validation_vs_target_figure

    data = study_data(study_db, "study")
    assert data is not None
    fig = validation_vs_target_figure(data)
    assert fig is not None
    title = fig.layout.title
    # the toolbar sits in the figure's top right corner: the title starts at the left, ρ on its own line
    assert title.xanchor == "left" and title.x < 0.1 and "ρ" not in title.text
    assert title.subtitle.text.startswith("Spearman ρ = ") and fig.layout.margin.t >= 80
