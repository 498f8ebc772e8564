"""Optuna's own samplers and pruners chosen in a tune file: CMA-ES, successive halving and Hyperband
(besides TPE, random and the median pruner), read strictly, built as asked, and each one doing its job
in a study driven by the scripted scheduler of tests/test_tuning.py."""

from __future__ import annotations

import optuna
import pytest
import test_tuning
from test_tuning import TUNE, ScriptedScheduler

from db.session import Database
from orchestrator.errors import SpecError
from orchestrator.tune.spec import parse_tune
from orchestrator.tune.tuner import Tuner, make_pruner, make_sampler, open_study, record_tune

EIGHT_ITERATIONS = (
    TUNE.replace("parallel: 2", "parallel: 1")
    .replace("total_timesteps: 256", "total_timesteps: 512")  # 8 iterations of 64 steps
    .replace("pruner: {type: median, n_startup_trials: 2}", "pruner: PRUNER")
)
TWO_FLOATS = (
    TUNE.replace("parallel: 2", "parallel: 1")
    .replace("n_trials: 4", "n_trials: 6")
    .replace(
        "  entropy_coef: [0.0, 0.01, 0.5]",
        "  entropy_coef: {low: 0.0, high: 0.5}\n  lr: {low: 1.0e-4, high: 1.0e-3, log: true}",
    )
    .replace("sampler: {type: random, seed: 0}", "sampler: {type: cmaes, seed: 3, n_startup_trials: 2}")
    .replace("pruner: {type: median, n_startup_trials: 2}", "pruner: none")
)


def with_pruner(pruner: str) -> str:
    return EIGHT_ITERATIONS.replace("PRUNER", pruner)


def run_study(db: Database, text: str, enqueue: tuple[float, ...] = ()) -> Tuner:
    spec = parse_tune(text, "study.yaml")
    record_tune(db, spec)
    tuner = Tuner(db, "study", spec)
    for value in enqueue:
        tuner.study.enqueue_trial({"entropy_coef": value})
    ScriptedScheduler(db, "study", tuner).run(max_steps=200)
    return tuner


# --- reading ---------------------------------------------------------------------------------------


def test_every_option_is_read_and_the_defaults_are_optunas() -> None:
    sh = parse_tune(with_pruner("{type: successive_halving}"), "t.yaml")
    assert sh.pruner_options == {
        "type": "successive_halving",
        "min_resource": "auto",
        "reduction_factor": 4,
        "min_early_stopping_rate": 0,
    }
    hb = parse_tune(with_pruner("hyperband"), "t.yaml")
    # max_resource "auto" is the longest trial's iterations, known from the file
    assert hb.pruner_options == {
        "type": "hyperband",
        "min_resource": 1,
        "max_resource": 8,
        "reduction_factor": 3,
    }
    hb = parse_tune(
        with_pruner("{type: hyperband, min_resource: 2, max_resource: 6, reduction_factor: 2}"), "t"
    )
    assert (hb.pruner_min_resource, hb.pruner_max_resource, hb.pruner_reduction_factor) == (2, 6, 2)
    cma = parse_tune(TWO_FLOATS, "t.yaml")
    assert cma.sampler_options == {"type": "cmaes", "seed": 3, "n_startup_trials": 2}
    tpe = parse_tune(TUNE.replace("{type: random, seed: 0}", "{type: tpe, n_startup_trials: 3}"), "t.yaml")
    assert tpe.sampler_options == {"type": "tpe", "seed": 0, "n_startup_trials": 3}
    assert parse_tune(TUNE, "t.yaml").sampler_options == {"type": "random", "seed": 0}


@pytest.mark.parametrize(
    ("text", "key", "needle"),
    [
        (with_pruner("{type: hyperbnd}"), "pruner.type", "did you mean hyperband?"),
        (with_pruner("{type: hyperband, reduction_factor: 1}"), "pruner.reduction_factor", "must be >= 2"),
        (with_pruner("{type: hyperband, min_resource: 9}"), "pruner.min_resource", "longest trial"),
        (
            with_pruner("{type: hyperband, min_resource: 4, max_resource: 2}"),
            "pruner.min_resource",
            "more than",
        ),
        (with_pruner("{type: successive_halving, max_resource: 4}"), "pruner.max_resource", "unknown key"),
        (with_pruner("{type: successive_halving, min_resourse: 2}"), "pruner.min_resourse", "did you mean"),
        (with_pruner("{type: median, reduction_factor: 2}"), "pruner.reduction_factor", "unknown key"),
        (
            TUNE.replace("{type: random, seed: 0}", "{type: cmaes}"),
            "sampler.type",
            "two or more float or int",
        ),
        (
            TUNE.replace("{type: random, seed: 0}", "{type: random, n_startup_trials: 2}"),
            "sampler.n_startup",
            "",
        ),
        (TUNE.replace("{type: random, seed: 0}", "{type: cmaes_}"), "sampler.type", "did you mean cmaes?"),
    ],
)
def test_a_bad_sampler_or_pruner_names_the_file_and_the_key(text: str, key: str, needle: str) -> None:
    with pytest.raises(SpecError) as caught:
        parse_tune(text, "t.yaml")
    assert str(caught.value).startswith(f"t.yaml: {key}")
    assert needle in str(caught.value)


def test_the_study_gets_optunas_objects_with_the_files_options(db: Database) -> None:
    spec = parse_tune(with_pruner("{type: hyperband, min_resource: 2, reduction_factor: 2}"), "t.yaml")
    pruner = make_pruner(spec)
    assert isinstance(pruner, optuna.pruners.HyperbandPruner)
    assert (pruner._min_resource, pruner._max_resource, pruner._reduction_factor) == (2, 8, 2)
    spec = parse_tune(
        with_pruner("{type: successive_halving, min_resource: 1, min_early_stopping_rate: 1}"), "t"
    )
    pruner = make_pruner(spec)
    assert isinstance(pruner, optuna.pruners.SuccessiveHalvingPruner)
    assert (pruner._min_resource, pruner._reduction_factor, pruner._min_early_stopping_rate) == (1, 4, 1)
    cma = parse_tune(TWO_FLOATS, "t.yaml")
    sampler = make_sampler(cma, 0)
    assert isinstance(sampler, optuna.samplers.CmaEsSampler) and sampler._n_startup_trials == 2
    study = open_study(cma, db.url)
    assert isinstance(study.sampler, optuna.samplers.CmaEsSampler)
    assert isinstance(study.pruner, optuna.pruners.NopPruner)


# --- each one at work ------------------------------------------------------------------------------


def test_successive_halving_stops_a_trial_behind_the_others_at_its_first_rung(db: Database) -> None:
    """Returns: entropy 0.01 -> 150 x iteration, 0.0 -> 100 x, 0.5 -> 1 x. With a reduction factor of 2
    only the best half (here: the best) of the trials at a rung go on."""
    tuner = run_study(
        db, with_pruner("{type: successive_halving, min_resource: 1, reduction_factor: 2}"), (0.01, 0.5, 0.0)
    )
    trials = tuner.study.trials[:3]
    states = [t.state for t in trials]
    assert states == [optuna.trial.TrialState.COMPLETE] + [optuna.trial.TrialState.PRUNED] * 2
    assert sorted(trials[0].intermediate_values) == list(range(1, 9))
    assert trials[1].intermediate_values == {1: 1.0} and trials[2].intermediate_values == {1: 100.0}


def test_hyperband_prunes_within_its_bracket(db: Database) -> None:
    """A reduction factor of 8 over 1..8 iterations gives two brackets; study "study"'s first trials all
    fall in the first (Optuna assigns them by a CRC of the study's name and the trial's number)."""
    tuner = run_study(db, with_pruner("{type: hyperband, reduction_factor: 8}"), (0.01, 0.5, 0.0))
    trials = tuner.study.trials[:3]
    assert [t.state for t in trials] == [optuna.trial.TrialState.COMPLETE] + [
        optuna.trial.TrialState.PRUNED
    ] * 2
    assert trials[1].intermediate_values == {1: 1.0}
    assert all(t.state.is_finished() for t in tuner.study.trials)


def test_without_a_pruner_the_same_trials_all_complete(db: Database) -> None:
    tuner = run_study(db, with_pruner("none"), (0.01, 0.5, 0.0))
    assert all(t.state == optuna.trial.TrialState.COMPLETE for t in tuner.study.trials)


def test_cma_es_samples_the_search_space_and_goes_on_after_a_restart(
    db: Database, monkeypatch: pytest.MonkeyPatch
) -> None:
    def quality(config: dict, iteration: int) -> float:
        return -1000 * (config["entropy_coef"] - 0.1) ** 2 - 1e5 * (config["lr"] - 5e-4) ** 2 + iteration

    monkeypatch.setattr(test_tuning, "validation_return", quality)
    spec = parse_tune(TWO_FLOATS, "study.yaml")
    record_tune(db, spec)
    tuner = Tuner(db, "study", spec)
    sched = ScriptedScheduler(db, "study", tuner)
    tuner.on_start(sched)
    while len([t for t in tuner.study.trials if t.state.is_finished()]) < 4:
        sched.step()
    # the scheduler dies; a new one opens the study again
    again = Tuner(db, "study", parse_tune(TWO_FLOATS, "study.yaml"))
    assert isinstance(again.study.sampler, optuna.samplers.CmaEsSampler)
    ScriptedScheduler(db, "study", again).run(max_steps=200)
    trials = optuna.load_study(study_name="study", storage=db.url).trials
    assert len(trials) == 6 and all(t.state == optuna.trial.TrialState.COMPLETE for t in trials)
    for t in trials:
        assert 0.0 <= t.params["entropy_coef"] <= 0.5 and 1e-4 <= t.params["lr"] <= 1e-3
    # past its two random startup trials every trial is CMA-ES's, before the restart and after it
    assert all("cma:generation" in t.system_attrs for t in trials[2:])
    assert len({(t.params["entropy_coef"], t.params["lr"]) for t in trials}) == 6  # none drawn twice
