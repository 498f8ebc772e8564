"""`orch report`'s views: the x-axis (iteration, env steps, wall time), integer ticks, the number
format, several experiments on one page, the thesis's Tables 5.3 and 5.5, and added sections."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import update
from test_report import HEAVY, HOPPER, LOW_G, build_experiment
from typer.testing import CliRunner

from db.models import Experiment, TrainMetric
from db.results import experiment_results
from db.session import Database
from orchestrator.cli import app
from orchestrator.errors import BadInputError
from orchestrator.report import (
    DEFAULT_SECTIONS,
    Section,
    TableOptions,
    add_section,
    build_report,
    combine,
    prepare,
)
from orchestrator.report.figures import target_figure, train_figure, x_axis
from orchestrator.report.numbers import fmt, fmt_pm
from orchestrator.report.thesis import best_iterations, chosen_iterations


def _results(database: Database, name: str = "synthetic"):  # type: ignore[no-untyped-def]
    with database.session() as s:
        return experiment_results(s, name)


def _line(fig, label: str):  # type: ignore[no-untyped-def]
    return next(t for t in fig.data if t.name == label)


@pytest.fixture
def results_db(db: Database) -> Database:
    build_experiment(db)
    return db


# ------------------------------------------------------------------------------------ x-axis


def test_buffer_plot_over_env_steps_uses_the_snapshots_timesteps(results_db: Database) -> None:
    data = prepare(_results(results_db), x="steps")
    fig = target_figure(data, HOPPER)
    assert list(_line(fig, "ppo clip=0.01").x) == [1000, 2000, 3000, 4000]  # iteration × 100 steps
    assert fig.layout.xaxis.title.text == "env steps"
    assert fig.layout.xaxis.tickformat == "~s"


def test_curves_over_wall_time_add_up_each_iteration_s_steps_over_its_speed(results_db: Database) -> None:
    with results_db.session() as s:  # 100 steps an iteration at 50 steps/s: 2 s an iteration
        s.execute(update(TrainMetric).values(steps_per_s=50.0))
    data = prepare(_results(results_db), x="time")
    assert data.x_unit() == ("s", 1.0)
    fig = target_figure(data, HOPPER)
    assert list(_line(fig, "ppo clip=0.2").x) == pytest.approx([20, 40, 60, 80])
    assert fig.layout.xaxis.title.text == "training wall time (s)"
    train = train_figure(data)
    assert train is not None
    assert list(_line(train, "ppo clip=0.2").x)[:3] == pytest.approx([2, 4, 6])


def test_wall_time_is_unknown_without_speeds(results_db: Database) -> None:
    data = prepare(_results(results_db), x="time")  # the synthetic rows record no steps/s
    assert len(_line(target_figure(data, HOPPER), "ppo clip=0.01").x) == 0


def test_iteration_axes_get_integer_ticks(results_db: Database) -> None:
    data = prepare(_results(results_db))
    fig = target_figure(data, HOPPER)
    assert fig.layout.xaxis.tickformat == ",d"
    assert fig.layout.xaxis.dtick is None  # 10..40: Plotly's own ticks are whole
    short = x_axis(data, [np.array([1.0, 2.0, 3.0, 4.0, 5.0])])
    assert (short["tickformat"], short["dtick"], short["tick0"]) == (",d", 1, 0)


def test_unknown_x_axis_is_exit_2(results_db: Database) -> None:
    result = CliRunner().invoke(app, ["report", "synthetic", "--x", "epochs", "--db", results_db.url])
    assert result.exit_code == 2 and "unknown --x" in result.stderr


def test_cli_report_over_env_steps(results_db: Database, tmp_path: Path) -> None:
    out = tmp_path / "r.html"
    args = ["report", "synthetic", "--x", "steps", "-o", str(out), "--db", results_db.url]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "Return on each target over env steps" in out.read_text()


# ------------------------------------------------------------------------------------ numbers


@pytest.mark.parametrize(
    ("value", "text"),
    [
        (3132.4, "3132"),
        (12345.6, "12,346"),
        (0.012345, "0.01235"),
        (444.44, "444.4"),
        (-0.0, "0"),
        (None, "—"),
        (float("nan"), "—"),
        (float("inf"), "—"),
    ],
)
def test_one_number_format(value: float | None, text: str) -> None:
    assert fmt(value) == text


def test_tables_and_hovers_use_it(results_db: Database) -> None:
    assert fmt_pm(2903.04, 11.7404) == "2903 ± 12"  # the mean to its std's second significant digit
    assert fmt_pm(239.0, 0.5939) == "239.0 ± 0.6"  # never mixed: not "239 ± 0.5939"
    data = prepare(_results(results_db))
    hover = _line(target_figure(data, HOPPER), "ppo clip=0.01").customdata[2]
    assert hover == "iteration 30: 290 ± 41 (episodes) ± 40 (seeds, n=2)"  # one decimal place for all


# ------------------------------------------------------------------------------------ several experiments


def test_several_experiments_label_configurations_by_experiment(db: Database) -> None:
    build_experiment(db, name="a")
    build_experiment(db, name="b", targets=(HOPPER, HEAVY))
    one = prepare(_results(db, "a"))
    data = prepare(combine([_results(db, "a"), _results(db, "b")]))
    assert [c.label for c in data.configs] == [
        "a: ppo clip=0.01",
        "a: ppo clip=0.2",
        "b: ppo clip=0.01",
        "b: ppo clip=0.2",
    ]
    assert data.results.name == "a + b"
    assert data.targets == [HOPPER, HEAVY, LOW_G]
    # a's curves are what a alone gives; b has none on the target it does not evaluate
    a01 = data.configs[0]
    assert data.curve(a01, HOPPER).mean.tolist() == one.curve(one.configs[0], HOPPER).mean.tolist()
    assert data.curve(data.configs[2], LOW_G) is None
    assert data.results.evaluations_expected == 48 + 32


def test_cli_report_over_two_experiments(db: Database, tmp_path: Path) -> None:
    build_experiment(db, name="a")
    build_experiment(db, name="b")
    out = tmp_path / "r.html"
    result = CliRunner().invoke(app, ["report", "a", "b", "-o", str(out), "--db", db.url])
    assert result.exit_code == 0, result.output
    page = out.read_text()
    assert "b: ppo clip=0.2" in page and "<h1>a + b</h1>" in page


def test_experiments_of_different_sources_are_refused(db: Database) -> None:
    build_experiment(db, name="a")
    build_experiment(db, name="b")
    with db.session() as s:
        s.execute(update(Experiment).where(Experiment.name == "b").values(source="humanoid"))
    result = CliRunner().invoke(app, ["report", "a", "b", "--db", db.url])
    assert result.exit_code == 2 and "different source envs" in result.stderr


# ------------------------------------------------------------------------------------ thesis tables


def test_table_5_3_chosen_iterations_on_every_target(results_db: Database) -> None:
    data = prepare(_results(results_db))
    table = chosen_iterations(data, config="ppo clip=0.01", iterations=[30, 20])
    assert table.iterations == (20, 30) and table.validation is None
    at20, at30 = table.cells[HOPPER]
    assert (at20.mean, at20.std, at20.seeds) == (300, 10, 2)
    assert at30.mean == 290 and at30.std == pytest.approx((10**2 + 40**2) ** 0.5)
    assert [c.mean for c in table.cells[HEAVY]] == [250, 240]
    assert [c.mean for c in table.cells[LOW_G]] == [100, 110]


def test_table_5_3_best_on_a_validation_target(results_db: Database) -> None:
    data = prepare(_results(results_db))
    # on low gravity clip 0.2's first snapshot is best (400 − 55), above clip 0.01's (400 − 100)
    table = chosen_iterations(data, validation=LOW_G)
    assert table.config.label == "ppo clip=0.2" and table.iterations == (10,)
    assert [c.mean for c in table.cells[HOPPER]] == [55]
    heavy = chosen_iterations(data, validation=HEAVY)
    assert heavy.config.label == "ppo clip=0.01" and heavy.iterations == (20,)
    both = chosen_iterations(data, config="ppo clip=0.01", iterations=[40], validation=HOPPER)
    assert both.iterations == (20, 40)


def test_table_5_3_bad_choices(results_db: Database) -> None:
    data = prepare(_results(results_db))
    with pytest.raises(BadInputError, match="no configuration labelled"):
        chosen_iterations(data, config="ppo clip=0.5", iterations=[10])
    with pytest.raises(BadInputError, match="no evaluated snapshot at iteration 25"):
        chosen_iterations(data, config="ppo clip=0.01", iterations=[25])
    with pytest.raises(BadInputError, match="not an evaluated target"):
        chosen_iterations(data, validation="hopper?torso_mass=9")
    result = CliRunner().invoke(
        app,
        ["report", "synthetic", "--config", "ppo clip=0.01", "--iterations", "25", "--db", results_db.url],
    )
    assert result.exit_code == 2 and "iteration 25" in result.stderr


def test_table_5_5_best_iterations_per_configuration(results_db: Database) -> None:
    data = prepare(_results(results_db))
    table = best_iterations(data, HOPPER, top=2)
    by_label = {cfg.label: [(c.iteration, c.mean) for c in cells] for cfg, cells in table.rows}
    assert by_label == {"ppo clip=0.01": [(20, 300), (30, 290)], "ppo clip=0.2": [(40, 205), (30, 155)]}


def test_the_page_shows_both_thesis_tables(results_db: Database) -> None:
    options = TableOptions(config="ppo clip=0.2", iterations=(10, 40), best_on=HEAVY, top=1)
    page = build_report(_results(results_db), reps=200, table_options=options)
    assert "<th>iteration 10</th><th>iteration 40</th>" in page
    assert "Best iterations on hopper?torso_mass=6" in page and "href='#best-on'" in page
    # by default the chosen-iterations table picks on the source, the thesis's validation idea
    default = build_report(_results(results_db), reps=200)
    assert "the best iteration on <b>hopper</b>" in default and "id='best-on'" not in default


# ------------------------------------------------------------------------------------ sections


def test_a_section_is_added_by_one_call(results_db: Database) -> None:
    extra = Section(
        "tuning", "tuning", lambda page: f"<h2 id='tuning'>Tuning</h2><p>{len(page.data.configs)}</p>"
    )
    sections = add_section(DEFAULT_SECTIONS, extra)
    assert [s.anchor for s in sections][-2:] == ["tuning", "methods"]
    page = build_report(_results(results_db), reps=200, sections=sections)
    assert "<h2 id='tuning'>Tuning</h2><p>2</p>" in page
    assert page.index("href='#tuning'") < page.index("href='#methods'")
    assert page.index("id='tuning'") < page.index("id='methods'")
