"""The outputs shown in docs/queries.md: built from a small experiment, checked by tests/test_queries_doc.py.

The experiment is configs/quickstart.yaml recorded as `orch submit` records it (experiment, runs,
targets), with its training and evaluation rows (train_metrics, snapshots, evaluations, episodes)
written as the scheduler writes them and filled with returns from a fixed pseudo-random formula, so the
outputs do not change from machine to machine. Each ```sql block of the doc is run by `orch sql --csv`'s
code and the block after it must be the CSV it prints.

    python docs/queries_doc.py --write   # regenerate the outputs in docs/queries.md
    python docs/queries_doc.py           # exit 1 if the doc does not match
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import random
import re
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "queries.md"
GRID = ROOT / "configs" / "quickstart.yaml"
BLOCK = re.compile(r"```sql\n(?P<sql>.*?)```\n\n```\n(?P<out>.*?)```", re.DOTALL)


def build(db_url: str, name: str | None = None) -> None:
    """Record the quickstart experiment (under `name` if given) with deterministic training and evaluation
    rows."""
    from sqlalchemy import select

    from db.models import (
        Experiment,
        ExperimentStatus,
        ExperimentTarget,
        Role,
        Run,
        RunStatus,
        Snapshot,
        TargetEnv,
        TrainMetric,
    )
    from db.session import Database
    from orchestrator.experiments import record_grid
    from orchestrator.grid.spec import load_grid

    grid = load_grid(GRID)
    if name is not None:
        grid = dataclasses.replace(grid, name=name)
    db = Database(db_url)
    try:
        record_grid(db, grid)
        with db.session() as s:
            exp = s.scalar(select(Experiment).where(Experiment.name == grid.name))
            if exp is None:
                raise RuntimeError(f"{grid.name} was not recorded")
            targets = list(
                s.execute(
                    select(TargetEnv.id, TargetEnv.name)
                    .join(ExperimentTarget, ExperimentTarget.target_env_id == TargetEnv.id)
                    .where(ExperimentTarget.experiment_id == exp.id)
                    .order_by(TargetEnv.id)
                )
            )
            episodes = grid.evaluate.episodes
            for run in s.scalars(select(Run).where(Run.experiment_id == exp.id).order_by(Run.id)):
                per_iteration = run.total_timesteps // run.total_iterations
                for it in range(1, run.total_iterations + 1):
                    rng = random.Random(f"{run.key}/{it}")
                    steps = it * per_iteration
                    train_return = round(15 + it * rng.uniform(0, 20 * run.clip), 3)
                    s.add(
                        TrainMetric(
                            run_id=run.id,
                            iteration=it,
                            phase=Role.PROTAGONIST,
                            timesteps=steps,
                            train_return=train_return,
                            policy_loss=round(-rng.uniform(0, 0.01), 6),
                            value_loss=round(rng.uniform(50, 200) / it, 4),
                            entropy=round(4.2 - 0.01 * it, 4),
                            approx_kl=round(rng.uniform(0.5, 1.5) * run.clip / 40, 6),
                            clip_fraction=round(rng.uniform(0.05, 0.35), 4),
                            clip=run.clip,
                            lr=3e-4,
                            steps_per_s=round(rng.uniform(2500, 3500), 1),
                        )
                    )
                    sha = hashlib.sha256(f"{run.key}/{it}".encode()).hexdigest()
                    snap = Snapshot(
                        run_id=run.id,
                        role=Role.PROTAGONIST,
                        iteration=it,
                        timesteps=steps,
                        train_return=train_return,
                        uri=f"file:///orch-store/objects/{sha[:2]}/{sha}.safetensors",
                        sha256=sha,
                        bytes=40_000,
                    )
                    s.add(snap)
                    s.flush()
                    for target_id, target in targets:
                        _evaluate(s, snap.id, target_id, random.Random(f"{run.key}/{it}/{target}"), episodes)
                run.status = RunStatus.FINISHED
                run.iterations_done = run.total_iterations
                run.timesteps_done = run.total_timesteps
            exp.status = ExperimentStatus.FINISHED
    finally:
        db.dispose()


def _evaluate(s, snapshot_id: int, target_id: int, rng: random.Random, streams: int) -> None:  # type: ignore[no-untyped-def]
    """One evaluation of `streams` seeded streams of 1000 steps: Hopper falls after 50-200 steps."""
    from db.models import Episode, Evaluation

    level = rng.uniform(60, 300)
    rows = []
    for seed in range(streams):
        used, episode = 0, 0
        while True:
            length = max(20, int(rng.gauss(level / 2, 10)))
            if used + length > 1000:
                break
            rows.append((seed, episode, round(level + rng.gauss(0, level / 20), 3), length))
            used += length
            episode += 1
    returns = [r[2] for r in rows]
    mean = sum(returns) / len(returns)
    std = (sum((x - mean) ** 2 for x in returns) / len(returns)) ** 0.5
    evaluation = Evaluation(
        snapshot_id=snapshot_id,
        target_env_id=target_id,
        episodes=len(rows),
        mean_return=mean,
        std_return=std,
        mean_length=sum(r[3] for r in rows) / len(rows),
    )
    s.add(evaluation)
    s.flush()
    s.add_all(
        Episode(evaluation_id=evaluation.id, seed=seed, episode=ep, return_=ret, length=length, complete=True)
        for seed, ep, ret, length in rows
    )


def as_csv(db_url: str, query: str) -> str:
    """What `orch sql --csv` prints for `query`."""
    from db.readonly import run_readonly_query

    columns, rows = run_readonly_query(db_url, query)
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(columns)
    writer.writerows(rows)
    return out.getvalue()


def outputs(db_url: str, doc: str) -> list[tuple[str, str, str]]:
    """(query, output shown in the doc, output the query gives) for each query block of `doc`."""
    return [(m["sql"], m["out"], as_csv(db_url, m["sql"])) for m in BLOCK.finditer(doc)]


def regenerate(db_url: str, doc: str) -> str:
    return BLOCK.sub(lambda m: f"```sql\n{m['sql']}```\n\n```\n{as_csv(db_url, m['sql'])}```", doc)


def main(argv: list[str]) -> int:
    sys.path.insert(0, str(ROOT))
    with tempfile.TemporaryDirectory() as tmp:
        url = f"sqlite:///{Path(tmp) / 'orch.db'}"
        build(url)
        doc = DOC.read_text()
        if "--write" in argv:
            DOC.write_text(regenerate(url, doc))
            return 0
        stale = [q.splitlines()[0] for q, shown, got in outputs(url, doc) if shown != got]
    for first_line in stale:
        print(f"stale output after: {first_line}", file=sys.stderr)
    return 1 if stale else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
