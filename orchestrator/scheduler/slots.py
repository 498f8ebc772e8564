"""Slot planning: how many jobs to start, from the CPUs and what is running. Pure functions.

Planning is work-conserving: no CPU is kept idle while there is work for it. Evaluation has the CPUs
it asks for (one per evaluation batch waiting or running); training takes every other CPU, so a
machine with nothing to evaluate trains on all of its CPUs, and as snapshots queue, the CPUs that
training jobs free when their runs end go to evaluation instead of the next run. A training job is
never stopped for evaluation (its actor holds its CPUs for the whole run), and one always runs while
runs are pending, so training never starves.

Trainer actors that finished a run wait, still holding their CPUs, for the next job (the backend's
warm pool): a pending run takes one of them before a new actor is started, and a waiting evaluation
batch is lent one (it runs in the actor's process, whose imports are done) before it gets a CPU of its
own. An actor of more CPUs than an evaluation uses is not lent: it is retired (its CPUs given back) as
soon as an evaluation would otherwise wait for them. No job is queued past the free CPUs where an
actor holds the CPU it would wait for; with `max_eval_jobs` above the CPUs and no actor, evaluation
may have one job queued past them, so that no CPU waits on a round trip.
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

    @property
    def lend_idle(self) -> bool:
        """Whether an idle actor may run an evaluation batch: its CPUs are as many as one uses."""
        return self.train_cpus == 1


@dataclass(frozen=True)
class SlotPlan:
    train: int
    """training jobs to start now (on idle actors first)"""
    evaluate: int
    """evaluation batches to submit now on CPUs of their own (after the training jobs above started)"""
    retire: int = 0
    """idle actors to stop now, so that the evaluations above get their CPUs"""
    lend: int = 0
    """evaluation batches to run now on idle actors (besides `evaluate`)"""


def slot_limits(
    cpus: float,
    train_cpus: int,
    *,
    max_training_jobs: int | None = None,
    max_eval_jobs: int | None = None,
) -> SlotLimits:
    """The machine's slots; by default as many training jobs as their CPUs fit, and as many
    evaluation jobs as there are CPUs (what runs at a time is `plan_slots`' to decide)."""
    slots = max(1, int(cpus))
    return SlotLimits(
        slots=slots,
        train_cpus=train_cpus,
        max_training=max_training_jobs or max(1, slots // train_cpus),
        max_evaluating=max_eval_jobs or slots,
    )


def plan_slots(
    limits: SlotLimits,
    *,
    training: int,
    evaluating: int,
    pending_runs: int,
    eval_batches: int,
    idle_trainers: int = 0,
    lent: int = 0,
) -> SlotPlan:
    """What to start with `training` runs training, `evaluating` batches submitted (`lent` of them on
    actors), `eval_batches` batches waiting and `idle_trainers` actors idle (each holding
    `train_cpus` CPUs).

    A training job may always start when none is running (even past the CPUs: the run must progress).
    """
    tc = limits.train_cpus
    eval_demand = min(evaluating + eval_batches, limits.max_evaluating)
    train_room = limits.slots - eval_demand
    """CPUs training may hold: those evaluation does not ask for"""
    busy = (training + idle_trainers) * tc + evaluating
    idle = idle_trainers
    train = 0
    while train < pending_runs and training + train < limits.max_training:
        running = training + train
        if running > 0 and (running + 1) * tc > train_room:
            break
        if idle > 0:  # a warm actor: its CPUs are held already
            idle -= 1
        elif busy + tc <= limits.slots or running == 0:
            busy += tc
        else:
            break
        train += 1
    wanted = max(0, min(eval_batches, limits.max_evaluating - evaluating))
    # a lent actor's CPU is counted once, as the evaluation's, as an idle actor's was
    lend = min(wanted, idle) if limits.lend_idle else 0
    idle -= lend
    wanted -= lend
    retire = 0
    # an idle actor's CPUs go back as soon as a job waits for them: an evaluation planned here, or
    # one submitted earlier (more jobs than CPUs)
    while idle > 0 and (wanted > limits.slots - busy or busy > limits.slots):
        idle -= 1
        retire += 1
        busy -= tc
    actors = training + train + idle + lent + lend
    # a job queued past the CPUs waits for the first to free; an actor's never frees for it
    room = limits.slots + (1 if actors == 0 else 0)
    evaluate = 0
    while evaluate < wanted and busy < room:
        evaluate += 1
        busy += 1
    return SlotPlan(train=train, evaluate=evaluate, retire=retire, lend=lend)
