"""The dispatch bench swaps the scheduler's jobs for trivial stand-ins; they must keep taking what the
real jobs take, or the bench fails at its first run (as it did when training runs gained a start)."""

from __future__ import annotations

import inspect
from collections.abc import Callable

from bench.dispatch_rate import TrivialTrainer, trivial_evaluate
from workers.evaluate import evaluate
from workers.train import Trainer

POSITIONAL = (inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)


def _positional(fn: Callable[..., object]) -> list[str]:
    return [p.name for p in inspect.signature(fn).parameters.values() if p.kind in POSITIONAL]


def test_the_trivial_trainer_takes_what_a_training_job_takes() -> None:
    assert _positional(TrivialTrainer.__init__) == _positional(Trainer.__init__)


def test_the_trivial_evaluation_takes_what_an_evaluation_job_takes() -> None:
    assert len(_positional(trivial_evaluate)) == len(_positional(evaluate))


def test_the_trivial_trainer_answers_what_the_scheduler_asks_an_actor() -> None:
    for method in ("run_iterations", "node"):
        assert callable(getattr(TrivialTrainer, method, None)), method
