"""One Ray node against two on the same machine: the same tiny grid, the same CPUs in all.

    nice -n 10 python bench/scaling.py                 # 3 short Hopper runs + their evaluations, ~5 min
    nice -n 10 python bench/scaling.py --runs 4 --iterations 4 --cpus 2 --repeat 2
    nice -n 10 python bench/scaling.py --baseline      # each setup also as before the warm pool

Each setup is a fresh cluster of `ray start` nodes on this machine (`tests/services.ray_cluster`: own
temp dirs and ports, stopped by their process groups): one node with `--cpus` CPUs, then two nodes
with half of them each. The grid is submitted to a fresh SQLite database and the real scheduler runs it
on the cluster (`RayBackend`, real training and evaluation jobs) until every run and evaluation is done.

Figures per setup:

- **makespan**: `Scheduler.run` from start to end (Ray connection made before).
- **busy core-s**: the jobs' time on the workers, from Ray's task timeline (`ray.timeline`: every
  actor call, an actor's constructor and every task; a worker process's start-up, its imports before
  the constructor, is not in it).
- **idle fraction**: 1 - busy / (CPUs x makespan).
- **ideal**: the makespan no schedule can beat with this work on these CPUs: the larger of busy / CPUs
  and the longest run's own chain (its iterations one after another, then its last evaluation), and
  the idle fraction at that makespan. An actor of the warm pool trains several runs: its calls are cut
  into runs at its constructor and at each `begin` (the next run's start).
- **ideal without imports**: the same with each actor's imports taken out of its work: a training
  actor imports its modules (torch, MuJoCo, the training code) in its constructor, whose time the
  timeline counts; `worker_import_s` is that import in a fresh interpreter here (median of 3,
  measured before the setups), taken once per actor out of the busy time and out of the longest chain.
  An evaluation task's imports are not in its span, so nothing is taken out of evaluation.
- **actors**: the training actor processes started; **runs per actor**: how many runs they trained.
- **idle**: where the makespan went: before the first job (workers starting, importing), after the
  last (the scheduler's end), and between them how long 0, 1, 2, ... jobs ran at once.

`--baseline` runs every setup a second time the way the scheduler ran before its warm pool and
work-conserving slots (`RayBackend(reuse_trainers=False)`: a fresh actor per run; and at most
CPUs - 1 training jobs, one CPU kept for evaluation), right after the first, so the two are measured
on the same machine minutes apart: `baseline_makespan_ratio` is the new makespan over the baseline's.

`makespan_ratio` is the two-node makespan over the one-node one (1.0: a second node costs nothing). On
a machine that other work loads, the figures move with it (the load averages are kept with them). The
last line printed is a JSON object with every figure.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from bench.common import machine, table

GRID = """
name: scaling
source: hopper
train:
  algorithm: ppo
  seed: {seeds}
  num_envs: 2
  horizon: 512
  batch_size: 64
  epochs: 2
  total_timesteps: {timesteps}
  snapshot_every: 1
evaluate:
  episodes: {episodes}
  steps_per_seed: {steps}
  batch: 4
  targets: [hopper, {{env: hopper, torso_mass: 6}}]
"""


class Quiet:
    def __getattr__(self, name: str) -> Any:
        return lambda *args, **kwargs: None


def job_spans(evaluations: int, timeout_s: float = 60.0) -> list[dict[str, Any]]:
    """Ray's events of the jobs (each actor call, an actor's constructor, each task: from deserialising
    its arguments to storing its result), once the
    workers have reported them: an evaluation's among them if there were `evaluations`, and no change
    for 3 s (workers send their events every second or so)."""
    import ray

    deadline = time.monotonic() + timeout_s
    spans: list[dict[str, Any]] = []
    stable_since = time.monotonic()
    while time.monotonic() < deadline:
        now = [ev for ev in ray.timeline() if ev.get("ph") == "X" and str(ev.get("cat")).startswith("task::")]
        if len(now) != len(spans):
            spans, stable_since = now, time.monotonic()
        seen_all = any(is_evaluation(ev) for ev in spans) or not evaluations
        if seen_all and time.monotonic() - stable_since > 3.0:
            break
        time.sleep(0.5)
    return spans


def is_evaluation(ev: dict[str, Any]) -> bool:
    """An evaluation's event: a task's ("task::evaluate") or one lent to a training actor
    ("task::TrainerHost.evaluate"; the actor's other calls are "task::TrainerHost.NAME")."""
    return str(ev.get("cat")) in ("task::evaluate", "task::TrainerHost.evaluate")


RUN_STARTS = ("__init__", "begin")
"""the actor calls that start a run on a training actor: its constructor, and each later run's `begin`"""


def run_chains(spans: list[dict[str, Any]]) -> list[float]:
    """Each run's chain: the seconds of its actor's calls from its start to the next run's start on
    the same actor (an actor of the warm pool trains several runs one after another)."""
    by_actor: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for ev in spans:
        if not is_evaluation(ev):
            by_actor[f"{ev.get('pid')}/{ev.get('tid')}"].append(ev)
    chains: list[float] = []
    for events in by_actor.values():
        for ev in sorted(events, key=lambda e: float(e["ts"])):
            if not chains or str(ev.get("cat")).rpartition(".")[2] in RUN_STARTS:
                chains.append(0.0)
            chains[-1] += ev["dur"] / 1e6
    return chains


def where_time_went(spans: list[dict[str, Any]], start_s: float, end_s: float) -> dict[str, Any]:
    """Where a setup's makespan (wall clock `start_s` to `end_s`) went: seconds before the first job
    ran (Ray's workers starting, importing) and after the last (the scheduler's end), and between
    them the seconds during which 0, 1, 2, ... jobs ran at once (`running_s`, indexed by that count)."""
    if not spans:
        return {"before_first_job_s": round(end_s - start_s, 2), "after_last_job_s": 0.0, "running_s": []}
    edges = []
    for ev in spans:
        begin = float(ev["ts"]) / 1e6
        edges += [(begin, 1), (begin + float(ev["dur"]) / 1e6, -1)]
    edges.sort()
    running_s: list[float] = []
    running, since = 0, edges[0][0]
    for at, change in edges:
        while len(running_s) <= running:
            running_s.append(0.0)
        running_s[running] += at - since
        running, since = running + change, at
    return {
        "before_first_job_s": round(max(0.0, edges[0][0] - start_s), 2),
        "after_last_job_s": round(max(0.0, end_s - edges[-1][0]), 2),
        "running_s": [round(x, 2) for x in running_s],
    }


def runs_per_actor(spans: list[dict[str, Any]]) -> list[int]:
    """How many runs each training actor started (its constructor's and its `begin`s); an actor is
    its worker (the event's `tid`) on its node (`pid`: Ray names the node there, not the process)."""
    counts: dict[str, int] = defaultdict(int)
    for ev in spans:
        if not is_evaluation(ev) and str(ev.get("cat")).rpartition(".")[2] in RUN_STARTS:
            counts[f"{ev.get('pid')}/{ev.get('tid')}"] += 1
    return sorted(counts.values(), reverse=True)


WORKER_IMPORTS = (
    "import time; t = time.perf_counter(); import workers.train, workers.evaluate; "
    "print(time.perf_counter() - t)"
)


def worker_import_s(repeat: int = 3) -> float:
    """Seconds a fresh interpreter takes to import what a training actor imports (median)."""
    root = str(Path(__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": root, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    times = [
        float(
            subprocess.run(
                [sys.executable, "-c", WORKER_IMPORTS], env=env, capture_output=True, text=True, check=True
            ).stdout
        )
        for _ in range(repeat)
    ]
    return statistics.median(times)


def run_setup(
    nodes: int,
    cpus: int,
    args: argparse.Namespace,
    work: Path,
    *,
    baseline: bool = False,
    import_s: float = 0.0,
) -> dict[str, Any]:
    import ray
    from services import ray_cluster
    from sqlalchemy import text

    from db.session import Database
    from orchestrator.experiments import record_grid
    from orchestrator.grid.spec import load_grid
    from orchestrator.scheduler import Scheduler
    from orchestrator.scheduler.backend import RayBackend
    from orchestrator.settings import Settings

    root = Path(tempfile.mkdtemp(prefix=f"orch-scale-{nodes}-", dir=work))
    load_before = [round(x, 2) for x in os.getloadavg()]
    with ray_cluster(nodes=nodes, cpus_per_node=cpus // nodes) as cluster:
        settings = Settings.resolve(
            db_url=f"sqlite:///{root / 'orch.db'}", store_url=f"file://{root / 'store'}", cwd=root
        )
        db = Database(settings.db_url)
        (root / "grid.yaml").write_text(
            GRID.format(
                seeds=list(range(args.runs)),
                timesteps=args.iterations * 1024,
                episodes=args.episodes,
                steps=args.steps_per_seed,
            )
        )
        record_grid(db, load_grid(root / "grid.yaml"))
        os.environ.setdefault("RAY_worker_niceness", "0")
        ray.init(
            address=cluster.address,
            include_dashboard=False,
            log_to_driver=False,
            logging_level=logging.WARNING,
            runtime_env={"env_vars": {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}},
        )
        try:
            backend = RayBackend(cluster.address, reuse_trainers=not baseline)
            # the baseline keeps a CPU for evaluation, as the default slots did before
            limit = max(1, cpus - 1) if baseline else None
            t0, wall_t0 = time.perf_counter(), time.time()
            status = Scheduler(
                db, settings, "scaling", display=Quiet(), backend=backend, max_training_jobs=limit
            ).run()
            makespan = time.perf_counter() - t0
            wall_end = time.time()
            with db.session() as s:
                nodes_used = s.execute(text("SELECT count(DISTINCT node) FROM evaluations")).scalar_one()
                run_nodes = s.execute(text("SELECT count(DISTINCT node) FROM runs")).scalar_one()
                evaluations = s.execute(text("SELECT count(*) FROM evaluations")).scalar_one()
            spans = job_spans(int(evaluations))
        finally:
            ray.shutdown()
        db.dispose()
    shutil.rmtree(root, ignore_errors=True)
    busy = sum(ev["dur"] for ev in spans) / 1e6
    by_kind: dict[str, float] = defaultdict(float)
    for ev in spans:
        by_kind["evaluate" if is_evaluation(ev) else "train"] += ev["dur"] / 1e6
    longest_eval = max((ev["dur"] / 1e6 for ev in spans if is_evaluation(ev)), default=0.0)
    chains = run_chains(spans)
    longest_chain = max(chains, default=0.0) + longest_eval
    ideal = max(busy / cpus, longest_chain)
    per_actor = runs_per_actor(spans)
    imports = import_s * len(per_actor)
    ideal_without_imports = max((busy - imports) / cpus, longest_chain - import_s)
    return {
        "nodes": nodes,
        "cpus": cpus,
        "baseline": baseline,
        "actors": len(per_actor),
        "runs_per_actor": per_actor,
        "run_chains": len(chains),
        "status": status,
        "makespan_s": round(makespan, 1),
        "busy_core_s": round(busy, 1),
        "busy_train_core_s": round(by_kind["train"], 1),
        "busy_evaluate_core_s": round(by_kind["evaluate"], 1),
        "idle_fraction": round(1 - busy / (cpus * makespan), 3),
        "ideal_makespan_s": round(ideal, 1),
        "ideal_idle_fraction": round(1 - busy / (cpus * ideal), 3) if ideal > 0 else float("nan"),
        "worker_import_s": round(import_s, 2),
        "ideal_without_imports_s": round(ideal_without_imports, 1),
        "vs_ideal": round(makespan / ideal, 2) if ideal > 0 else float("nan"),
        "vs_ideal_without_imports": round(makespan / ideal_without_imports, 2)
        if ideal_without_imports > 0
        else float("nan"),
        "evaluations": int(evaluations),
        "evaluation_nodes": int(nodes_used),
        "run_nodes": int(run_nodes),
        "job_spans": len(spans),
        "idle": where_time_went(spans, wall_t0, wall_end),
        "span_kinds": sorted({str(ev.get("cat")) for ev in spans}),
        "loadavg_before": load_before,
        "loadavg_after": [round(x, 2) for x in os.getloadavg()],
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cpus", type=int, default=2, help="CPUs in all: one node, or two nodes with half each")
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--iterations", type=int, default=3, help="per run, of 1024 steps")
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--steps-per-seed", type=int, default=300)
    p.add_argument("--repeat", type=int, default=1, help="one-node and two-node setups, alternating")
    p.add_argument(
        "--baseline",
        action="store_true",
        help="each setup again as before the warm pool: a fresh actor per run, a CPU kept for evaluation",
    )
    p.add_argument("--json", type=Path, help="also write the figures here")
    args = p.parse_args()
    if args.cpus % 2:
        raise SystemExit("--cpus must be even: the two nodes get half each")
    logging.basicConfig(level=logging.WARNING)
    result: dict[str, Any] = {"machine": machine(), "args": {k: str(v) for k, v in vars(args).items()}}
    work = Path(tempfile.mkdtemp(prefix="orch-scale-", dir="/tmp"))
    setups: list[dict[str, Any]] = []
    result["worker_import_s"] = import_s = worker_import_s()
    try:
        for _ in range(args.repeat):
            for nodes in (1, 2):
                for baseline in (False, True) if args.baseline else (False,):
                    setups.append(
                        run_setup(nodes, args.cpus, args, work, baseline=baseline, import_s=import_s)
                    )
                    print(json.dumps(setups[-1]), flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    result["setups"] = setups
    new = [s for s in setups if not s["baseline"]]
    one = [s["makespan_s"] for s in new if s["nodes"] == 1]
    two = [s["makespan_s"] for s in new if s["nodes"] == 2]
    result["makespan_ratio"] = round(sum(two) / sum(one), 3)
    old = [s["makespan_s"] for s in setups if s["baseline"]]
    if old:
        result["baseline_makespan_ratio"] = round(sum(s["makespan_s"] for s in new) / sum(old), 3)
    keys = [
        "nodes",
        "baseline",
        "makespan_s",
        "busy_core_s",
        "idle_fraction",
        "ideal_makespan_s",
        "ideal_idle_fraction",
        "ideal_without_imports_s",
        "actors",
    ]
    print(table([*keys, "eval nodes"], [[s[k] for k in keys] + [s["evaluation_nodes"]] for s in setups]))
    print(f"worker imports: {import_s:.2f} s")
    print("makespan / ideal:", [s["vs_ideal"] for s in new])
    print("makespan / ideal without imports:", [s["vs_ideal_without_imports"] for s in new])
    print(f"makespan ratio (two nodes / one): {result['makespan_ratio']}")
    if old:
        print(f"makespan ratio (warm pool, work-conserving / baseline): {result['baseline_makespan_ratio']}")
    if args.json:
        from bench.common import write_json

        write_json(args.json, result)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
