"""Slot planning: how many jobs to start, from the CPUs and what is running. Pure functions.

Training fills its slots first (an actor holds its CPUs for the whole run); evaluation takes the rest,
with one extra job queued so that no CPU waits on a round trip.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class SlotLimits:
    slots: int
    """CPUs, as whole job slots"""
    train_cpus: int
    """CPUs one training job holds"""
    max_training: int
    max_evaluating: int


@dataclass(frozen=True)
class SlotPlan:
    train: int
    """training jobs to start now"""
    evaluate: int
    """evaluation batches to submit now (after the training jobs above have started)"""


def slot_limits(
    cpus: float,
    train_cpus: int,
    *,
    has_targets: bool,
    max_training_jobs: int | None = None,
    max_eval_jobs: int | None = None,
) -> SlotLimits:
    """By default one training slot is left to evaluation when there is anything to evaluate."""
    slots = max(1, int(cpus))
    train_slots = max(1, slots // train_cpus)
    default_train = max(1, train_slots - 1) if has_targets and train_slots > 1 else train_slots
    return SlotLimits(
        slots=slots,
        train_cpus=train_cpus,
        max_training=max_training_jobs or default_train,
        max_evaluating=max_eval_jobs or slots,
    )


def plan_slots(
    limits: SlotLimits, *, training: int, evaluating: int, pending_runs: int, eval_batches: int
) -> SlotPlan:
    """What to start with `training` actors and `evaluating` batches running.

    A training job may always start when none is running (even past the CPUs: the run must progress).
    """
    busy = training * limits.train_cpus + evaluating
    train = 0
    while (
        train < pending_runs
        and training + train < limits.max_training
        and (busy + limits.train_cpus <= limits.slots or training + train == 0)
    ):
        train += 1
        busy += limits.train_cpus
    evaluate = 0
    while (
        evaluate < eval_batches and evaluating + evaluate < limits.max_evaluating and busy < limits.slots + 1
    ):
        evaluate += 1
        busy += 1
    return SlotPlan(train=train, evaluate=evaluate)
