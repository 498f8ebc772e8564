"""A study's wall time against the very same trials submitted as a grid, through local Ray.

    nice -n 10 python bench/tune_overhead.py      # 3 pairs of 4 trials: 2.5-4 min a pair on 2 busy cores
    nice -n 10 python bench/tune_overhead.py --pairs 5 --trials 6
    nice -n 10 python bench/tune_overhead.py --out bench/out/tune_overhead.json --timeline

A *study* (`orch tune`'s path: `record_tune`, then the scheduler with the study's tuner as its hook) with
no pruner and a seeded random sampler, `parallel` = the CPUs, is run to its end: every snapshot
evaluated on the validation target with the validation budget, then the chosen snapshots (and the best
trial's last and source-best) on the held-out target with the full protocol. The *grid* is the same
trials' configurations recorded as one grid (`orch submit`'s path: `record_grid`) with the validation
protocol as its evaluation protocol, run by the same scheduler; once every run has finished and every
snapshot is validated, a hook requests the very same held-out evaluations (same runs and iterations,
same budget) — what `orch select` would do after it, without a second scheduler start. So both sides
train the same runs, run the same validation evaluations and the same held-out evaluations; what
differs is the tuner (asking trials as slots free, Optuna's storage, reporting, telling).

Each pair runs both, in a fresh database and store each; the order alternates (study first, then grid
first) so that drift in the machine's load falls on both sides. One Ray instance (its own temp dir,
`--cpus` CPUs) serves every side, started before the clock; the wall time of a side is from building
its scheduler (and hooks) to the scheduler's return; an untimed one-run grid first starts Ray's
workers and does this process's imports, so that neither side pays for them. The ratio of a pair is
study / grid. The
order-corrected estimate is the geometric mean of the median ratio over study-first pairs and the median
over grid-first pairs (a drift within pairs inflates one and deflates the other). `--timeline` adds each
side's job timeline (training actors and evaluation batches: start and end, seconds from the side's
start). Every side reports its slot use (CPU-seconds of jobs in flight over wall × CPUs, and the
seconds with fewer jobs than CPUs in flight), the scheduler process's CPU seconds, and its dispatch
gaps: the seconds work waited on the scheduler (to the first actor, between an actor's end and the next
one's start, from the last validation to the held-out batch), which the machine's load moves far less
than the wall time, since the jobs themselves are not in it.

The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import machine, write_json

TRAIN = {
    "algorithm": "ppo",
    "seed": 0,
    "num_envs": 2,
    "horizon": 256,
    "batch_size": 64,
    "epochs": 4,
    "total_timesteps": 2048,  # 4 iterations of 2 x 256 steps
    "snapshot_every": 1,
}


def tune_yaml(name: str, trials: int, parallel: int, episodes: int, steps: int) -> str:
    train = json.dumps(TRAIN)
    return f"""
name: {name}
source: hopper
train: {train}
search:
  clip: {{type: float, low: 0.05, high: 0.3, log: true}}
  lr: {{type: float, low: 1.0e-4, high: 1.0e-3, log: true}}
validation: [{{env: hopper, torso_mass: 5}}]
targets: [{{env: hopper, torso_mass: 7}}]
objective: {{metric: best_snapshot, episodes: {episodes}, steps_per_seed: {steps}}}
evaluate: {{episodes: {2 * episodes}, steps_per_seed: {steps}}}
n_trials: {trials}
parallel: {parallel}
sampler: {{type: random, seed: 0}}
pruner: none
"""


class Quiet:
    """A display that shows nothing."""

    def run_started(self, run_id: int, label: str, done: int, total: int) -> None:
        pass

    def run_progress(self, run_id: int, done: int) -> None:
        pass

    def run_ended(self, run_id: int, status: str) -> None:
        pass

    def evaluations(self, done: int, total: int) -> None:
        pass

    def message(self, text: str) -> None:
        logging.getLogger("orch.bench").info("%s", text)


def timeline_backend(cpus: float) -> Any:
    """A RayBackend that notes when each job was handed to Ray and when its result was taken."""
    from orchestrator.scheduler.backend import RayBackend

    class TimelineBackend(RayBackend):
        def __init__(self) -> None:
            super().__init__(None)
            self.t0 = time.monotonic()
            self.events: list[tuple[float, str, str]] = []
            self._names: dict[int, str] = {}
            self._count = 0

        def _note(self, what: str, name: str) -> None:
            self.events.append((round(time.monotonic() - self.t0, 3), what, name))

        def start_trainer(self, config: Any, store_url: str, resume_uri: str | None, init: Any = None) -> Any:
            self._count += 1
            handle = super().start_trainer(config, store_url, resume_uri, init)
            self._names[id(handle)] = f"train{self._count}"
            self._note("start", self._names[id(handle)])
            return handle

        def _ended(self, trainer: Any) -> None:
            # a run ends once: released to the pool, or killed (an idle actor's later kill is no end)
            name = self._names.pop(id(trainer), None)
            if name is not None:
                self._note("end", name)

        def release(self, trainer: Any) -> None:
            self._ended(trainer)
            super().release(trainer)

        def kill(self, trainer: Any) -> None:
            super().kill(trainer)
            self._ended(trainer)

        def submit_evaluation(
            self, store_url: str, snapshots: Sequence[Any], target: str, *a: Any, **kw: Any
        ) -> Any:
            self._count += 1
            fut = super().submit_evaluation(store_url, snapshots, target, *a, **kw)
            self._names[id(fut)] = f"eval{self._count}:{len(snapshots)}@{target.split('=')[-1]}"
            self._note("start", self._names[id(fut)])
            return fut

        def result(self, future: Any, timeout: float | None = None) -> Any:
            value = super().result(future, timeout)
            name = self._names.pop(id(future), None)
            if name is not None:
                self._note("end", name)
            return value

    return TimelineBackend()


def slot_use(events: list[tuple[float, str, str]], wall: float, cpus: float) -> dict[str, Any]:
    """CPU-seconds in flight over wall x CPUs, and how long fewer jobs than CPUs were in flight."""
    level = 0
    last = 0.0
    busy = 0.0
    under = 0.0
    for t, what, _ in sorted(events, key=lambda e: (e[0], e[1] == "start")):
        busy += min(level, cpus) * (t - last)
        if level < cpus:
            under += t - last
        level += 1 if what == "start" else -1
        last = t
    busy += min(level, cpus) * (wall - last)
    if level < cpus:
        under += wall - last
    return {
        "slot_use": round(busy / (wall * cpus), 3),
        "seconds_under_cpus": round(under, 1),
        "dispatch_gaps_s": dispatch_gaps(events),
    }


def dispatch_gaps(events: list[tuple[float, str, str]]) -> float:
    """Seconds the scheduler took to hand out work that was waiting: from the side's start to its first
    training actor, from each actor's end to the next one's start (a run is always waiting: the grid's
    runs are all pending, the study keeps `parallel` trials asked), and from the last validation result
    to the held-out batch. What training and evaluation take themselves is not in it."""
    trains = [(t, what) for t, what, name in events if name.startswith("train")]
    starts = [t for t, what in trains if what == "start"]
    ends = [t for t, what in trains if what == "end"]
    gaps = starts[0] if starts else 0.0
    gaps += sum(max(0.0, s - e) for s, e in zip(starts[1:], ends, strict=False))
    evals = [(t, what, name) for t, what, name in events if name.startswith("eval")]
    heldout = [t for t, what, name in evals if what == "start" and t >= max(ends, default=0.0)]
    last_start = max(heldout, default=None)
    if last_start is not None:
        before = [t for t, what, _ in evals if what == "end" and t <= last_start]
        gaps += last_start - max(before, default=last_start)
    return round(gaps, 2)


class HeldOutAtEnd:
    """The grid's held-out step: once every run has ended and every snapshot is validated, request the
    held-out evaluations of the given (run key, iteration) snapshots; finished once they are in. Like
    the tuner, it notes results as they come and looks at the database once per pass of the loop."""

    def __init__(self, db: Any, experiment: str, runs: int, wanted: set[tuple[str, int]], spec: Any) -> None:
        self.db = db
        self.name = experiment
        self.runs = runs
        self.wanted = wanted
        self.spec = spec
        self.ended = 0
        self.due = False
        self.requested = False
        self.done = False

    def _state(self) -> tuple[bool, list[int], int]:
        """(every snapshot validated, the wanted snapshots' ids, their held-out results in)."""
        from sqlalchemy import text

        with self.db.session() as s:
            snaps = s.execute(
                text(
                    "SELECT s.id, r.key, s.iteration, "
                    "(SELECT count(*) FROM evaluations v WHERE v.snapshot_id = s.id "
                    "AND v.purpose = 'protocol'), "
                    "(SELECT count(*) FROM evaluations v WHERE v.snapshot_id = s.id "
                    "AND v.purpose = 'heldout') "
                    "FROM snapshots s JOIN runs r ON r.id = s.run_id "
                    "JOIN experiments e ON e.id = r.experiment_id WHERE e.name = :n"
                ),
                {"n": self.name},
            ).all()
        validated = all(v >= 1 for *_, v, _ in snaps)
        ids = [sid for sid, key, it, _, _ in snaps if (key, int(it)) in self.wanted]
        heldout = sum(h for sid, key, it, _, h in snaps if (key, int(it)) in self.wanted)
        return validated, ids, heldout

    def on_start(self, ctl: Any) -> None:
        pass

    def on_evaluation(self, ctl: Any, record: Any) -> None:
        self.due = True

    def on_run_ended(self, ctl: Any, run_id: int, status: str) -> None:
        self.ended += 1
        self.due = True

    def on_tick(self, ctl: Any) -> None:
        if not self.due or self.done or self.ended < self.runs:
            return
        self.due = False
        validated, ids, heldout = self._state()
        if not self.requested and validated:
            if not ids:
                self.done = True
                return
            e = self.spec.evaluate
            ctl.request_evaluations(
                ids,
                list(self.spec.targets),
                episodes=e.episodes,
                steps_per_seed=e.steps_per_seed,
                deterministic=e.deterministic,
                purpose="heldout",
            )
            self.requested = True
        elif self.requested and heldout >= len(ids) * len(self.spec.targets):
            self.done = True

    def finished(self) -> bool:
        return self.done


def run_side(
    kind: str,
    root: Path,
    name: str,
    spec: Any,
    trial_configs: list[dict[str, Any]] | None,
    wanted: set[tuple[str, int]] | None,
    cpus: float,
    timeline: bool,
) -> dict[str, Any]:
    """One side in a fresh database and store: its wall time, CPU time, and (study) what it trained."""
    from sqlalchemy import text

    from db.session import Database
    from orchestrator.scheduler import Scheduler
    from orchestrator.scheduler.registry import hooks_for
    from orchestrator.settings import Settings

    root.mkdir(parents=True)
    db_url = f"sqlite:///{root / 'orch.db'}"
    settings = Settings.resolve(db_url, f"file://{root / 'store'}", cwd=root)
    db = Database(db_url)
    if kind == "study":
        from orchestrator.tune.tuner import record_tune

        record_tune(db, spec)
    else:
        from orchestrator.experiments import record_grid
        from orchestrator.grid.additions import resolve_run
        from orchestrator.grid.spec import GridSpec
        from orchestrator.tune.tuner import validation_protocol

        assert trial_configs is not None
        runs = tuple(resolve_run(c, spec.source) for c in trial_configs)
        grid = GridSpec(
            path="<grid>",
            name=name,
            source=spec.source,
            spec_yaml=f"grid of {name}",
            runs=runs,
            evaluate=validation_protocol(spec),
        )
        record_grid(db, grid)
    backend = timeline_backend(cpus)
    cpu0 = time.process_time()
    started = time.monotonic()
    backend.t0 = started
    hooks = (
        hooks_for(db, name)
        if kind == "study"
        else [HeldOutAtEnd(db, name, len(trial_configs or ()), wanted or set(), spec)]
    )
    status = Scheduler(db, settings, name, display=Quiet(), backend=backend, hooks=hooks).run()
    wall = time.monotonic() - started
    cpu = time.process_time() - cpu0
    assert status == "finished", f"{kind}: {status}"
    with db.session() as s:
        counts = dict(s.execute(text("SELECT purpose, count(*) FROM evaluations GROUP BY purpose")).all())
        configs = [
            json.loads(c) for (c,) in s.execute(text("SELECT config_json FROM runs ORDER BY id")).all()
        ]
        heldout = {
            (k, int(i))
            for k, i in s.execute(
                text(
                    "SELECT DISTINCT r.key, s.iteration FROM evaluations v "
                    "JOIN snapshots s ON s.id = v.snapshot_id "
                    "JOIN runs r ON r.id = s.run_id WHERE v.purpose = 'heldout'"
                )
            ).all()
        }
    db.dispose()
    out: dict[str, Any] = {
        "wall_s": round(wall, 2),
        "loadavg_1m_at_end": round(os.getloadavg()[0], 2),
        "scheduler_cpu_s": round(cpu, 2),
        "evaluations": counts,
        **slot_use(backend.events, wall, cpus),
    }
    if timeline:
        out["timeline"] = backend.events
    return {"result": out, "configs": configs, "heldout": heldout}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--pairs", type=int, default=3)
    parser.add_argument("--trials", type=int, default=4)
    parser.add_argument("--cpus", type=int, default=os.cpu_count() or 2)
    parser.add_argument("--episodes", type=int, default=2, help="validation episodes (held-out: twice)")
    parser.add_argument("--steps", type=int, default=300, help="steps per seed of an evaluation")
    parser.add_argument("--timeline", action="store_true")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)

    import ray

    from orchestrator.tune.spec import parse_tune

    info = machine()
    tmp = Path(tempfile.mkdtemp(prefix="tune-overhead-"))
    os.environ.setdefault("RAY_worker_niceness", "0")
    ray.init(
        address="local",
        num_cpus=args.cpus,
        include_dashboard=False,
        log_to_driver=False,
        logging_level=logging.WARNING,
        _temp_dir=tempfile.mkdtemp(prefix="ray-", dir="/tmp"),
        runtime_env={"env_vars": {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}},
    )
    cpus = float(ray.cluster_resources().get("CPU", args.cpus))
    # Untimed: one run trained and validated through the grid's path, so that both sides find this
    # process's imports done and Ray's task workers started (the side run first would pay for them).
    warm_spec = parse_tune(tune_yaml("warm-up", 1, int(cpus), args.episodes, args.steps), "warm-up")
    run_side("grid", tmp / "warm-up", "warm-up", warm_spec, [dict(TRAIN)], set(), cpus, False)
    import orchestrator.tune.tuner  # noqa: F401  (the study's modules, imported by the grid's path too)

    pairs: list[dict[str, Any]] = []
    reference: tuple[list[dict[str, Any]], set[tuple[str, int]]] | None = None
    try:
        for p in range(args.pairs):
            order = ("study", "grid") if p % 2 == 0 else ("grid", "study")
            if reference is None and order[0] == "grid":
                order = ("study", "grid")
            pair: dict[str, Any] = {"order": "-".join(order)}
            for kind in order:
                name = f"overhead-{p}-{kind}"
                spec = parse_tune(tune_yaml(name, args.trials, int(cpus), args.episodes, args.steps), name)
                side = run_side(
                    kind,
                    tmp / name,
                    name,
                    spec,
                    reference[0] if reference else None,
                    reference[1] if reference else None,
                    cpus,
                    args.timeline,
                )
                if kind == "study":
                    configs = [{k: v for k, v in c.items() if k != "source"} for c in side["configs"]]
                    if reference is None:
                        reference = (configs, side["heldout"])
                    elif (configs, side["heldout"]) != reference:
                        side["result"]["note"] = "trained other configurations or held out other snapshots"
                pair[kind] = side["result"]
            pair["ratio"] = round(pair["study"]["wall_s"] / pair["grid"]["wall_s"], 4)
            pairs.append(pair)
            print(
                f"pair {p} ({pair['order']}): study {pair['study']['wall_s']:.1f} s, "
                f"grid {pair['grid']['wall_s']:.1f} s, ratio {pair['ratio']:.3f}",
                flush=True,
            )
            if args.out:  # so far, in case the bench is stopped
                write_json(args.out, {"pairs": pairs, "machine": info})
    finally:
        ray.shutdown()
    ratios = [x["ratio"] for x in pairs]
    first = [x["ratio"] for x in pairs if x["order"] == "study-grid"]
    second = [x["ratio"] for x in pairs if x["order"] == "grid-study"]
    corrected = (
        round((statistics.median(first) * statistics.median(second)) ** 0.5, 4) if first and second else None
    )
    info["loadavg_at_end"] = [round(x, 2) for x in os.getloadavg()]
    result = {
        "bench": "tune_overhead",
        "trials": args.trials,
        "parallel": int(cpus),
        "pairs": pairs,
        "ratio_median": round(statistics.median(ratios), 4),
        "ratio_order_corrected": corrected,
        "target": 1.10,
        "machine": info,
    }
    if args.out:
        write_json(args.out, result)
    summary = {k: v for k, v in result.items() if k != "pairs"}
    summary["pairs"] = [
        dict(order=x["order"], study_s=x["study"]["wall_s"], grid_s=x["grid"]["wall_s"], ratio=x["ratio"])
        for x in pairs
    ]
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
