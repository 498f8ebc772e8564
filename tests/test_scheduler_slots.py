"""Slot planning: how many training and evaluation jobs the scheduler starts, from CPUs and what runs.

Work-conserving: idle CPUs go to training when no evaluation waits, evaluation gets CPUs back as
snapshots queue, and an idle actor of the warm pool is reused before a new one starts and retired as
soon as a job waits for its CPUs.
"""

from __future__ import annotations

import pytest

from orchestrator.scheduler.slots import SlotLimits, SlotPlan, plan_slots, slot_limits


def test_by_default_training_may_take_every_cpu() -> None:
    assert slot_limits(8, 1) == SlotLimits(8, 1, max_training=8, max_evaluating=8)
    assert slot_limits(8, 2).max_training == 4  # 4 slots of 2 CPUs
    assert slot_limits(8, 3).max_training == 2
    assert slot_limits(1, 1).max_training == 1
    assert slot_limits(2, 4).max_training == 1  # never none
    assert slot_limits(0.5, 1).slots == 1
    assert slot_limits(8, 1, max_training_jobs=2, max_eval_jobs=3) == SlotLimits(8, 1, 2, 3)


# cpus, train_cpus, training, evaluating, idle actors, pending runs, batches waiting
# -> (train, evaluate, retire)
SITUATIONS = [
    # nothing to evaluate: training takes every CPU
    (2, 1, 0, 0, 0, 5, 0, (2, 0, 0)),
    (8, 1, 0, 0, 0, 20, 0, (8, 0, 0)),
    (8, 2, 0, 0, 0, 20, 0, (4, 0, 0)),
    (8, 1, 3, 0, 0, 20, 0, (5, 0, 0)),
    (8, 1, 0, 0, 0, 3, 0, (3, 0, 0)),  # no more runs than are pending
    # snapshots waiting: evaluation has a CPU per batch, training the rest
    (8, 1, 0, 0, 0, 20, 3, (5, 3, 0)),
    (8, 2, 0, 0, 0, 20, 3, (2, 3, 0)),  # 2 x 2 CPUs train, 3 evaluate, one CPU free
    (8, 1, 0, 0, 0, 3, 10, (1, 8, 0)),  # one run trains all the same; one batch queued past the CPUs
    (2, 1, 0, 0, 0, 5, 1, (1, 1, 0)),
    (2, 1, 0, 1, 0, 5, 0, (1, 0, 0)),  # a batch running counts as one waiting
    # training already holds the CPUs: it keeps them; evaluation waits for the next to free, one queued
    (2, 1, 2, 0, 0, 5, 3, (0, 1, 0)),
    (2, 1, 2, 1, 0, 5, 3, (0, 0, 0)),
    (8, 1, 8, 0, 0, 5, 1, (0, 1, 0)),
    (8, 1, 7, 2, 0, 5, 10, (0, 0, 0)),  # all busy (8 CPUs + the extra job)
    # as snapshots queue, freed CPUs go to evaluation, not the next run
    (4, 1, 2, 0, 0, 5, 3, (0, 3, 0)),  # two free CPUs evaluate, one batch queued
    (4, 1, 2, 0, 0, 5, 1, (1, 1, 0)),
    # an actor bigger than the machine still starts when none runs, and only one
    (2, 4, 0, 0, 0, 5, 0, (1, 0, 0)),
    (2, 4, 1, 0, 0, 5, 2, (0, 0, 0)),
    (8, 1, 0, 8, 0, 5, 0, (1, 0, 0)),  # evaluation filling the CPUs does not stop the first actor
    (8, 1, 1, 8, 0, 5, 0, (0, 0, 0)),
    # the warm pool: an idle actor takes the next run first, needing no free CPU
    (2, 1, 1, 0, 1, 5, 0, (1, 0, 0)),
    (2, 1, 0, 0, 2, 5, 0, (2, 0, 0)),
    (4, 2, 0, 0, 1, 5, 0, (2, 0, 0)),  # one on the idle actor, one new
    # ... and is retired when an evaluation would wait for its CPUs
    (2, 1, 1, 0, 1, 0, 1, (0, 1, 1)),
    (2, 1, 0, 0, 2, 0, 3, (0, 2, 2)),  # both go: two batches run (max_evaluating: the CPUs)
    (4, 1, 1, 0, 2, 0, 2, (0, 2, 1)),  # one free CPU: one retired is enough
    (4, 1, 1, 0, 2, 0, 1, (0, 1, 0)),  # a free CPU for it: both stay
    (2, 1, 1, 1, 1, 0, 0, (0, 0, 1)),  # a batch submitted earlier waits on its CPU: retired
    (2, 1, 1, 0, 1, 0, 0, (0, 0, 0)),  # nothing waits: it stays, warm
    (4, 2, 1, 0, 1, 0, 2, (0, 2, 1)),  # a 2-CPU actor gives back two
    (2, 1, 1, 1, 1, 5, 0, (0, 0, 1)),  # a run waits too, but the CPU is evaluation's
]


@pytest.mark.parametrize(
    ("cpus", "train_cpus", "training", "evaluating", "idle", "pending", "batches", "expected"), SITUATIONS
)
def test_plan(
    cpus: int,
    train_cpus: int,
    training: int,
    evaluating: int,
    idle: int,
    pending: int,
    batches: int,
    expected: tuple[int, int, int],
) -> None:
    limits = slot_limits(cpus, train_cpus)
    plan = plan_slots(
        limits,
        training=training,
        evaluating=evaluating,
        pending_runs=pending,
        eval_batches=batches,
        idle_trainers=idle,
    )
    assert (plan.train, plan.evaluate, plan.retire) == expected


@pytest.mark.parametrize("cpus", [1, 2, 3, 8])
@pytest.mark.parametrize("train_cpus", [1, 2])
def test_no_cpu_idles_while_work_waits_and_no_job_waits_behind_an_idle_actor(
    cpus: int, train_cpus: int
) -> None:
    """Every situation: after the plan, a CPU is free only when nothing that could use it waits, and
    an idle actor is kept only while no job waits for a CPU."""
    limits = slot_limits(cpus, train_cpus)
    for training in range(0, cpus // train_cpus + 1):
        for evaluating in range(0, cpus + 1):
            for idle in range(0, cpus // train_cpus - training + 1):
                for pending in (0, 1, 5):
                    for batches in (0, 1, 5):
                        plan = plan_slots(
                            limits,
                            training=training,
                            evaluating=evaluating,
                            pending_runs=pending,
                            eval_batches=batches,
                            idle_trainers=idle,
                        )
                        reused = min(plan.train, idle)
                        kept_idle = idle - reused - plan.retire
                        assert kept_idle >= 0
                        busy = (training + plan.train + kept_idle) * train_cpus + evaluating + plan.evaluate
                        free = cpus - busy
                        if free >= 1:  # a free CPU: nothing evaluation could run waits
                            assert plan.evaluate == batches, (training, evaluating, idle, pending, batches)
                            if free >= train_cpus and evaluating + batches == 0:
                                assert plan.train == pending or training + plan.train == limits.max_training
                        if kept_idle:
                            assert busy <= cpus, "a job waits behind an idle actor"
                        if training == 0 and pending:
                            assert plan.train >= 1, "a run always progresses"


def test_eval_jobs_are_capped_by_max_evaluating() -> None:
    limits = slot_limits(16, 1, max_training_jobs=1, max_eval_jobs=2)
    plan = plan_slots(limits, training=1, evaluating=1, pending_runs=0, eval_batches=9)
    assert plan == SlotPlan(train=0, evaluate=1, retire=0)


def test_max_training_caps_training_on_an_idle_machine() -> None:
    limits = slot_limits(8, 1, max_training_jobs=2)
    assert plan_slots(limits, training=0, evaluating=0, pending_runs=9, eval_batches=0).train == 2
