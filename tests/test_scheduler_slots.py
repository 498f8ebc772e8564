"""Slot planning: how many training and evaluation jobs the scheduler starts, from CPUs and what runs."""

from __future__ import annotations

import pytest

from orchestrator.scheduler.slots import SlotLimits, plan_slots, slot_limits


def test_one_cpu_is_left_to_evaluation_when_there_are_targets() -> None:
    assert slot_limits(8, 1, has_targets=True) == SlotLimits(8, 1, max_training=7, max_evaluating=8)
    assert slot_limits(8, 1, has_targets=False).max_training == 8
    assert slot_limits(8, 2, has_targets=True).max_training == 3  # 4 slots of 2 CPUs, one left
    assert slot_limits(1, 1, has_targets=True).max_training == 1  # never none
    assert slot_limits(0.5, 1, has_targets=True).slots == 1
    assert slot_limits(8, 1, has_targets=True, max_training_jobs=2, max_eval_jobs=3) == SlotLimits(8, 1, 2, 3)


@pytest.mark.parametrize(
    ("cpus", "train_cpus", "training", "evaluating", "pending", "batches", "expected"),
    [
        (8, 1, 0, 0, 20, 0, (7, 0)),  # training fills its slots first
        (8, 1, 0, 0, 3, 10, (3, 6)),  # evaluation takes the rest, one job past the CPUs
        (8, 1, 7, 2, 5, 10, (0, 0)),  # all busy (8 CPUs + the extra job)
        (8, 1, 7, 0, 5, 1, (0, 1)),  # no more batches than are queued
        (4, 2, 0, 0, 5, 3, (1, 3)),  # 2 CPUs per actor: one actor, then evaluation
        (2, 4, 0, 0, 5, 0, (1, 0)),  # an actor bigger than the machine still starts when none runs
        (2, 4, 1, 0, 5, 2, (0, 0)),  # ... but only one, and it leaves nothing to evaluation
        (8, 1, 0, 8, 5, 0, (1, 0)),  # evaluation filling the CPUs does not stop the first actor
        (8, 1, 1, 8, 5, 0, (0, 0)),
    ],
)
def test_plan(
    cpus: int,
    train_cpus: int,
    training: int,
    evaluating: int,
    pending: int,
    batches: int,
    expected: tuple[int, int],
) -> None:
    limits = slot_limits(cpus, train_cpus, has_targets=True)
    plan = plan_slots(
        limits, training=training, evaluating=evaluating, pending_runs=pending, eval_batches=batches
    )
    assert (plan.train, plan.evaluate) == expected


def test_eval_jobs_are_capped_by_max_evaluating() -> None:
    limits = slot_limits(16, 1, has_targets=True, max_training_jobs=1, max_eval_jobs=2)
    plan = plan_slots(limits, training=1, evaluating=1, pending_runs=0, eval_batches=9)
    assert plan.evaluate == 1
