"""Slot planning: how many training and evaluation jobs the scheduler starts, from CPUs and what runs.

Work-conserving: idle CPUs go to training when no evaluation waits, evaluation gets CPUs back as
snapshots queue, and an idle actor of the warm pool is reused before a new one starts: for the next
run, else lent to a waiting evaluation (an actor of more CPUs than an evaluation uses is retired for
it instead).
"""

from __future__ import annotations

import itertools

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
# -> (train, lend, evaluate, retire)
SITUATIONS = [
    # nothing to evaluate: training takes every CPU
    (2, 1, 0, 0, 0, 5, 0, (2, 0, 0, 0)),
    (8, 1, 0, 0, 0, 20, 0, (8, 0, 0, 0)),
    (8, 2, 0, 0, 0, 20, 0, (4, 0, 0, 0)),
    (8, 1, 3, 0, 0, 20, 0, (5, 0, 0, 0)),
    (8, 1, 0, 0, 0, 3, 0, (3, 0, 0, 0)),  # no more runs than are pending
    # snapshots waiting: evaluation has a CPU per batch, training the rest
    (8, 1, 0, 0, 0, 20, 3, (5, 0, 3, 0)),
    (8, 2, 0, 0, 0, 20, 3, (2, 0, 3, 0)),  # 2 x 2 CPUs train, 3 evaluate, one CPU free
    (8, 1, 0, 0, 0, 3, 10, (1, 0, 7, 0)),  # one run trains all the same; nothing queued behind it
    (2, 1, 0, 0, 0, 5, 1, (1, 0, 1, 0)),
    (2, 1, 0, 1, 0, 5, 0, (1, 0, 0, 0)),  # a batch running counts as one waiting
    # training already holds the CPUs: it keeps them; evaluation waits for the next to free, none
    # queued on Ray behind an actor (the actor's CPU would never free for it)
    (2, 1, 2, 0, 0, 5, 3, (0, 0, 0, 0)),
    (2, 1, 2, 1, 0, 5, 3, (0, 0, 0, 0)),
    (8, 1, 8, 0, 0, 5, 1, (0, 0, 0, 0)),
    (8, 1, 7, 2, 0, 5, 10, (0, 0, 0, 0)),  # all busy (8 CPUs + a job queued before the actors)
    # as snapshots queue, freed CPUs go to evaluation, not the next run
    (4, 1, 2, 0, 0, 5, 3, (0, 0, 2, 0)),
    (4, 1, 2, 0, 0, 5, 1, (1, 0, 1, 0)),
    # an actor bigger than the machine still starts when none runs, and only one
    (2, 4, 0, 0, 0, 5, 0, (1, 0, 0, 0)),
    (2, 4, 1, 0, 0, 5, 2, (0, 0, 0, 0)),
    (8, 1, 0, 8, 0, 5, 0, (1, 0, 0, 0)),  # evaluation filling the CPUs does not stop the first actor
    (8, 1, 1, 8, 0, 5, 0, (0, 0, 0, 0)),
    # the warm pool: an idle actor takes the next run first, needing no free CPU
    (2, 1, 1, 0, 1, 5, 0, (1, 0, 0, 0)),
    (2, 1, 0, 0, 2, 5, 0, (2, 0, 0, 0)),
    (4, 2, 0, 0, 1, 5, 0, (2, 0, 0, 0)),  # one on the idle actor, one new
    # ... and is lent to an evaluation waiting for a CPU (not retired: its process is warm)
    (2, 1, 1, 0, 1, 0, 1, (0, 1, 0, 0)),
    (2, 1, 0, 0, 2, 0, 3, (0, 2, 0, 0)),  # both evaluate; the third batch waits for one of them
    (4, 1, 1, 0, 2, 0, 2, (0, 2, 0, 0)),
    (4, 1, 1, 0, 2, 0, 3, (0, 2, 1, 0)),  # the free CPU takes the third
    (4, 1, 1, 0, 2, 0, 1, (0, 1, 0, 0)),  # the other stays warm
    (2, 1, 1, 1, 0, 5, 3, (0, 0, 0, 0)),  # with a batch already evaluating, the run keeps its actor
    (2, 1, 1, 0, 1, 5, 1, (0, 1, 0, 0)),  # a run waits too, but the CPU is evaluation's
    (2, 1, 1, 1, 1, 0, 0, (0, 0, 0, 1)),  # a batch submitted earlier waits on its CPU: retired
    (2, 1, 1, 0, 1, 0, 0, (0, 0, 0, 0)),  # nothing waits: it stays, warm
    # an actor of more CPUs than an evaluation uses is retired instead, its CPUs given back
    (4, 2, 1, 0, 1, 0, 2, (0, 0, 2, 1)),
    (2, 1, 1, 1, 1, 5, 0, (0, 0, 0, 1)),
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
    expected: tuple[int, int, int, int],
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
    assert (plan.train, plan.lend, plan.evaluate, plan.retire) == expected


@pytest.mark.parametrize("cpus", [1, 2, 3, 8])
@pytest.mark.parametrize("train_cpus", [1, 2])
def test_no_cpu_idles_while_work_waits_and_no_job_waits_behind_an_actor(cpus: int, train_cpus: int) -> None:
    """Every situation: after the plan, a CPU is free only when nothing that could use it waits, an
    idle actor is kept only while no job waits for it, and no job is queued where an actor holds the
    CPU it would wait for."""
    limits = slot_limits(cpus, train_cpus)
    actors_fit = cpus // train_cpus
    for training in range(0, actors_fit + 1):
        for evaluating in range(0, cpus + 1):
            for idle in range(0, actors_fit - training + 1):
                lendable = min(evaluating, actors_fit - training - idle) if limits.lend_idle else 0
                for lent, pending, batches in itertools.product(range(lendable + 1), (0, 1, 5), (0, 1, 5)):
                    plan = plan_slots(
                        limits,
                        training=training,
                        evaluating=evaluating,
                        pending_runs=pending,
                        eval_batches=batches,
                        idle_trainers=idle,
                        lent=lent,
                    )
                    situation = (training, evaluating, lent, idle, pending, batches, plan)
                    reused = min(plan.train, idle)
                    kept_idle = idle - reused - plan.retire - plan.lend
                    assert kept_idle >= 0, situation
                    placed = plan.lend + plan.evaluate
                    busy = (training + plan.train + kept_idle) * train_cpus + evaluating + placed
                    free = cpus - busy
                    if free >= 1:  # a free CPU: nothing evaluation could run waits
                        assert placed == batches, situation
                        if free >= train_cpus and evaluating + batches == 0:
                            assert plan.train == pending or training + plan.train == limits.max_training
                    if kept_idle:
                        assert busy <= cpus, f"a job waits behind an idle actor: {situation}"
                        if limits.lend_idle:
                            assert placed == min(batches, cpus - evaluating), situation
                    actors = training + plan.train + kept_idle + lent + plan.lend
                    if actors and plan.evaluate:
                        assert busy <= cpus, f"a job queued behind an actor: {situation}"
                    if training == 0 and pending:
                        assert plan.train >= 1, "a run always progresses"


def test_an_evaluation_is_queued_past_the_cpus_only_where_no_actor_holds_them() -> None:
    limits = slot_limits(2, 1, max_eval_jobs=3)
    # two tasks running: a third waits on Ray for the first to end, so the CPU never waits on a round trip
    assert plan_slots(limits, training=0, evaluating=2, pending_runs=0, eval_batches=3).evaluate == 1
    # two lent actors evaluating: a task queued on Ray would wait for a CPU they keep
    assert plan_slots(limits, training=0, evaluating=2, pending_runs=0, eval_batches=3, lent=2).evaluate == 0
    assert plan_slots(limits, training=0, evaluating=2, pending_runs=0, eval_batches=3, lent=1).evaluate == 0


def test_an_actor_bigger_than_an_evaluation_is_not_lent() -> None:
    assert slot_limits(4, 1).lend_idle and not slot_limits(4, 2).lend_idle
    plan = plan_slots(
        slot_limits(4, 2), training=0, evaluating=0, pending_runs=0, eval_batches=1, idle_trainers=2
    )
    assert (plan.lend, plan.evaluate, plan.retire) == (0, 1, 1)  # one actor's two CPUs go back for it
    plan = plan_slots(
        slot_limits(4, 2), training=1, evaluating=0, pending_runs=0, eval_batches=2, idle_trainers=1
    )
    assert (plan.lend, plan.evaluate, plan.retire) == (0, 2, 1)


def test_eval_jobs_are_capped_by_max_evaluating() -> None:
    limits = slot_limits(16, 1, max_training_jobs=1, max_eval_jobs=2)
    plan = plan_slots(limits, training=1, evaluating=1, pending_runs=0, eval_batches=9)
    assert plan == SlotPlan(train=0, evaluate=1, retire=0)


def test_max_training_caps_training_on_an_idle_machine() -> None:
    limits = slot_limits(8, 1, max_training_jobs=2)
    assert plan_slots(limits, training=0, evaluating=0, pending_runs=9, eval_batches=0).train == 2
