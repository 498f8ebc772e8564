"""`init_from:`: each reference form resolved on a hand-built database, every bad reference refused at
submit (exit 2, one line naming the key, nothing written), and a fine-tuned run that starts exactly
from its source snapshot, end to end through the in-process scheduler."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, ClassVar

import pytest
import torch
from sqlalchemy import func, select
from typer.testing import CliRunner

from db.models import Evaluation, Experiment, Role, Run, RunStatus, Snapshot, TargetEnv
from db.session import Database
from db.store import SnapshotStore
from orchestrator.cli import app
from orchestrator.experiments import check_inits, plan_delete, record_grid
from orchestrator.grid.spec import parse_grid
from orchestrator.scheduler import Scheduler
from orchestrator.scheduler.inprocess import InProcessBackend
from orchestrator.settings import Settings
from workers.algos.networks import Critic, GaussianPolicy
from workers.algos.normalizer import RunningMeanStd
from workers.snapshot import module_tensors, policy_state, write_snapshot

HOPPER_OBS, HOPPER_ACT = 11, 3

GRID = """
name: {name}
source: {source}
train:
  algorithm: ppo
  seed: {seeds}
  num_envs: 2
  horizon: 32
  batch_size: 32
  epochs: 1
  total_timesteps: 128
  snapshot_every: 1
init_from: {init}
evaluate:
  episodes: 1
  steps_per_seed: 10
"""


def snapshot_object(store: SnapshotStore, *, hidden: tuple[int, ...] = (64, 64), seed: int = 0) -> str:
    """A protagonist snapshot as training writes one (policy, normaliser, critic), for hopper's spaces."""
    g = torch.Generator().manual_seed(seed)
    policy = GaussianPolicy(HOPPER_OBS, HOPPER_ACT, hidden=hidden, generator=g)
    rms = RunningMeanStd(HOPPER_OBS)
    rms.update(torch.randn(50, HOPPER_OBS, generator=g, dtype=torch.float64).numpy())
    tensors, metadata = policy_state(policy, rms)
    tensors |= module_tensors(Critic(HOPPER_OBS, hidden=hidden, generator=g), "critic")
    metadata |= {"algorithm": "ppo", "role": "protagonist", "iteration": "1", "timesteps": "64"}
    return write_snapshot(store, tensors, metadata).uri


@pytest.fixture
def built(workdir: Path) -> tuple[Database, Settings, dict[str, Any]]:
    """Experiment `src` by hand: runs (clip 0.2, seeds 0 and 1), (clip 0.1, seed 0) and one with a
    32-wide network; protagonist snapshots at iterations 1-3; returns on hopper 10, 30, 20 (run 1),
    5, 7, 6 (run 2), none for run 3."""
    settings = Settings.resolve()
    db = Database(settings.db_url)
    store = SnapshotStore(settings.store_url)
    uri = snapshot_object(store)
    narrow = snapshot_object(store, hidden=(32, 32))
    ids: dict[str, Any] = {}
    with db.session() as s:
        exp = Experiment(name="src", spec_yaml="", source="hopper", evaluate_json="{}", provenance_json="{}")
        hopper = TargetEnv(name="hopper", base="hopper", params_json="{}")
        s.add_all([exp, hopper])
        s.flush()
        specs = [
            (0.2, 0, uri, [10, 30, 20]),
            (0.2, 1, uri, [5, 7, 6]),
            (0.1, 0, uri, None),
            (0.3, 0, narrow, None),
        ]
        for n, (clip, seed, obj, returns) in enumerate(specs, 1):
            config = {"algorithm": "ppo", "clip": clip, "seed": seed, "source": "hopper"}
            run = Run(
                experiment_id=exp.id, key=f"{n:016x}", algorithm="ppo", clip=clip, seed=seed,
                config_json=json.dumps(config), status=RunStatus.FINISHED, total_iterations=3,
                total_timesteps=192,
            )  # fmt: skip
            s.add(run)
            s.flush()
            ids[f"run{n}"] = run.id
            for it in (1, 2, 3):
                snap = Snapshot(
                    run_id=run.id, role=Role.PROTAGONIST, iteration=it, timesteps=64 * it, uri=obj,
                    sha256=obj.rsplit("/", 1)[1][:64], bytes=1,
                )  # fmt: skip
                s.add(snap)
                s.flush()
                ids[(n, it)] = snap.id
                if returns is not None:
                    s.add(
                        Evaluation(
                            snapshot_id=snap.id,
                            target_env_id=hopper.id,
                            episodes=1,
                            mean_return=returns[it - 1],
                        )
                    )
    yield db, settings, ids
    db.dispose()


def grid(init: str, *, name: str = "ft", seeds: str = "0", source: str = "hopper") -> str:
    return GRID.format(name=name, init=init, seeds=seeds, source=source)


def resolved(db: Database, settings: Settings, text: str) -> dict[int, int]:
    """seed -> starting snapshot id of each run of the grid"""
    spec = parse_grid(text)
    inits = check_inits(db, spec, settings.store_url)
    return {r.seed: inits[r.key].snapshot_id for r in spec.runs}


def test_each_reference_form_resolves_to_its_snapshot(
    built: tuple[Database, Settings, dict[str, Any]],
) -> None:
    db, settings, ids = built
    r1 = ids["run1"]
    assert resolved(db, settings, grid(f"{{experiment: src, run: {r1}, iteration: 2}}")) == {0: ids[(1, 2)]}
    assert resolved(db, settings, grid("{experiment: src, run: '0000000000000003'}")) == {0: ids[(3, 3)]}
    match = "{experiment: src, run: {clip: 0.2, seed: 0}, iteration: last}"
    assert resolved(db, settings, grid(match)) == {0: ids[(1, 3)]}
    best = "{experiment: src, run: {clip: 0.2}, iteration: {best_on: hopper}}"
    # one run per seed: seed 0 takes run 1's best (30 at 2), seed 1 run 2's (7 at 2)
    assert resolved(db, settings, grid(best, seeds="[0, 1]")) == {0: ids[(1, 2)], 1: ids[(2, 2)]}
    spec = parse_grid(grid(best))
    origin = check_inits(db, spec, settings.store_url)[spec.runs[0].key].origin
    assert origin.startswith(f"src run {r1} (") and "iteration 2 (best on hopper: 30.0)" in origin


BAD = [
    ("{experiment: nope, run: 1}", "init_from.experiment", "no experiment 'nope'"),
    ("{experiment: src, run: 99}", "init_from.run", "no run matching run 99"),
    ("{experiment: src, run: {clip: 0.5}}", "init_from.run", "no run matching {clip: 0.5}"),
    ("{experiment: src, run: {seed: 0}}", "init_from.run", "matches 3 runs"),
    (
        "{experiment: src, run: {clip: 0.2, seed: 0}, iteration: 7}",
        "init_from.iteration",
        "no snapshot at iteration 7",
    ),
    (
        "{experiment: src, run: {clip: 0.1}, iteration: {best_on: hopper}}",
        "init_from.iteration.best_on",
        "never evaluated on hopper",
    ),
    ("{experiment: src, run: {clip: 0.3}}", "init_from", "another network shape"),
    (
        "{experiment: src, run: {clip: 0.2, seed: 0}, fresh_optimizer: false}",
        "init_from",
        "no optimizer state",
    ),
    ("{experiment: src, run: {clip: 0.2, seed: 0}, role: adversary}", "init_from.role", "protagonist"),
    ("{experiment: src, run: {clip: 0.2, seed: 0}, iteration: first}", "init_from.iteration", "last"),
    ("{experiment: src, run: {lr_typo: 1}}", "init_from.run.lr_typo", "not a training key"),
    ("{experiment: src}", "init_from.run", "has 4 runs, not one"),  # no run: on a source of several
]


def _rows(db: Database) -> tuple[int, int]:
    with db.session() as s:
        return s.scalar(select(func.count()).select_from(Experiment)), s.scalar(
            select(func.count()).select_from(Run)
        )


@pytest.mark.parametrize(("init", "key", "why"), BAD, ids=[b[2] for b in BAD])
def test_a_bad_reference_exits_2_naming_the_key_and_writes_nothing(
    built: tuple[Database, Settings, dict[str, Any]], workdir: Path, init: str, key: str, why: str
) -> None:
    db, _, _ = built
    (workdir / "ft.yaml").write_text(grid(init))
    before = _rows(db)
    for extra in (["--dry-run"], []):
        result = CliRunner().invoke(app, ["submit", str(workdir / "ft.yaml"), *extra])
        assert result.exit_code == 2, result.output
        line = result.stderr.strip().splitlines()[0]
        assert f"ft.yaml: {key}: " in line and why in line, result.stderr
        assert "Traceback" not in result.output
    assert _rows(db) == before


def test_without_a_database_a_fine_tuning_grid_is_refused_and_none_is_created(workdir: Path) -> None:
    (workdir / "ft.yaml").write_text(grid("{experiment: src, run: 1}"))
    for extra in (["--dry-run"], []):
        result = CliRunner().invoke(app, ["submit", str(workdir / "ft.yaml"), *extra])
        assert result.exit_code == 2, result.output
        assert "init_from.experiment: no experiment 'src': there is no database yet" in result.stderr
        assert not (workdir / "orch.db").exists()


def test_spaces_that_differ_are_refused(
    built: tuple[Database, Settings, dict[str, Any]], workdir: Path
) -> None:
    db, _, _ = built
    (workdir / "ft.yaml").write_text(grid("{experiment: src, run: {clip: 0.2, seed: 0}}", source="humanoid"))
    before = _rows(db)
    result = CliRunner().invoke(app, ["submit", str(workdir / "ft.yaml")])
    assert result.exit_code == 2
    assert "init_from: " in result.stderr and "takes 11 observations" in result.stderr, result.stderr
    assert _rows(db) == before


SOURCE = """
name: src
source: hopper
train:
  algorithm: ppo
  seed: 0
  num_envs: 2
  horizon: 32
  batch_size: 32
  epochs: 1
  total_timesteps: 128
  snapshot_every: 1
evaluate:
  episodes: 1
  steps_per_seed: 10
  targets: [hopper]
"""

FINETUNE = """
name: ft
source: hopper?torso_mass=6
train:
  algorithm: ppo
  seed: 0
  num_envs: 2
  horizon: 32
  batch_size: 32
  epochs: 1
  total_timesteps: 64
  snapshot_every: 1
variants:
  - {init_from: {experiment: src, run: {seed: 0}, iteration: 1, fresh_optimizer: false}}
  - {}
evaluate:
  episodes: 1
  steps_per_seed: 10
"""


class Quiet:
    def __getattr__(self, name: str) -> Any:
        return lambda *args, **kwargs: None


class FirstPolicy:
    """The real Trainer, keeping the state its first iteration starts from."""

    started: ClassVar[list[dict[str, torch.Tensor]]] = []

    def __new__(cls, *args: Any) -> Any:
        from workers.train import Trainer

        trainer = Trainer(*args)
        cls.started.append(trainer.algorithm.state_tensors(Role.PROTAGONIST)[0])
        return trainer


def test_a_fine_tuned_run_starts_from_its_snapshot_end_to_end(workdir: Path) -> None:
    settings = Settings.resolve()
    db = Database(settings.db_url)
    try:
        record_grid(db, parse_grid(SOURCE))
        assert (
            Scheduler(db, settings, "src", display=Quiet(), backend=InProcessBackend(cpus=2)).run()
            == "finished"
        )
        record_grid(db, parse_grid(FINETUNE, "ft.yaml"), store_url=settings.store_url)
        with db.session() as s:
            source_snap = s.scalar(select(Snapshot).where(Snapshot.iteration == 1))
            runs = list(
                s.scalars(select(Run).join(Experiment).where(Experiment.name == "ft").order_by(Run.id))
            )
            tuned = next(r for r in runs if r.init_snapshot_id is not None)
            scratch = next(r for r in runs if r.init_snapshot_id is None)
            assert tuned.init_snapshot_id == source_snap.id and tuned.init_uri == source_snap.uri
            assert "src run 1 (ppo seed=0) protagonist iteration 1" in tuned.init_origin
            tuned_id, scratch_id = tuned.id, scratch.id
        FirstPolicy.started.clear()
        backend = InProcessBackend(cpus=1, trainer_factory=FirstPolicy)
        assert Scheduler(db, settings, "ft", display=Quiet(), backend=backend).run() == "finished"
        tensors, _ = SnapshotStore(settings.store_url).get_tensors(source_snap.uri)
        starts = FirstPolicy.started
        assert len(starts) == 2
        carried = [k for k in tensors if k.split(".")[0] in ("policy", "critic", "obs_rms", "optimizer")]
        assert any(k.startswith("optimizer.state.") for k in carried)
        matching = [
            all(k in start and torch.equal(start[k], tensors[k]) for k in carried) for start in starts
        ]
        assert sorted(matching) == [False, True], (
            "exactly one run (the fine-tuned one) starts from the snapshot"
        )
        with db.session() as s:
            assert s.get(Run, tuned_id).status == RunStatus.FINISHED
            assert s.get(Run, scratch_id).status == RunStatus.FINISHED
        status = CliRunner().invoke(app, ["status", "ft"])
        assert status.exit_code == 0, status.output
        assert f"snapshot {source_snap.id}" in status.stdout and "scratch" in status.stdout
        assert f"run {tuned_id} starts from snapshot {source_snap.id}: src run" in status.stdout
        report = CliRunner().invoke(
            app, ["report", "ft", "-o", str(workdir / "ft.html"), "--bootstrap-reps", "100"]
        )
        assert report.exit_code == 0, report.output
        page = (workdir / "ft.html").read_text()
        assert "Fine-tuned against from scratch" in page and "src@1+adam" in page
        assert "no from-scratch run" not in page
        kept = plan_delete(db, "src")  # the object the fine-tuned run starts from outlives its experiment
        assert source_snap.uri not in kept.objects and kept.shared >= 1
    finally:
        db.dispose()


def test_an_rarl_run_starts_its_protagonist_from_a_ppo_snapshot(tmp_path: Path) -> None:
    from workers.config import TrainConfig
    from workers.jobs import InitFrom
    from workers.train import Trainer

    store_url = f"file://{tmp_path / 'store'}"
    uri = snapshot_object(SnapshotStore(store_url))
    tensors, _ = SnapshotStore(store_url).get_tensors(uri)
    config = TrainConfig(
        algorithm="rarl", num_envs=1, horizon=16, batch_size=16, epochs=1, total_timesteps=32
    )
    with Trainer(config, store_url, init=InitFrom(uri)) as trainer:
        started, _ = trainer.algorithm.state_tensors(Role.PROTAGONIST)
        assert trainer.iteration == 0
        for k in tensors:
            assert torch.equal(started[k], tensors[k]), k
        trainer.run_iterations(1)  # and it trains from there
        assert trainer.iteration == 1
