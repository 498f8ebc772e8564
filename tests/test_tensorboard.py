"""TensorBoard event files: the scheduler writes every run's training metrics and evaluation returns
under `<log dir>/tb/<experiment>/<run>/` as it records them, read back here by TensorBoard's own loader;
a run trained again hides its old steps, and a failure to write never stops training."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import text
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from db.session import Database
from orchestrator.experiments import record_grid
from orchestrator.grid.spec import load_grid
from orchestrator.scheduler import Scheduler
from orchestrator.scheduler import tensorboard as tb
from orchestrator.scheduler.hooks import EvaluationRecord, IterationRecord
from orchestrator.scheduler.inprocess import InProcessBackend
from orchestrator.scheduler.registry import standard_hooks
from orchestrator.settings import Settings

GRID = """
name: tb-exp
source: hopper
train:
  algorithm: ppo
  clip: [0.1, 0.2]
  seed: 0
  num_envs: 2
  horizon: 64
  batch_size: 32
  epochs: 1
  total_timesteps: 256
  snapshot_every: 1
evaluate:
  episodes: 1
  steps_per_seed: 10
  targets: [hopper, {env: hopper, torso_mass: 6}]
"""
ITERATIONS = 2
TARGETS = ("hopper", "hopper?torso_mass=6")


class Quiet:
    def __getattr__(self, name: str) -> Any:
        return lambda *args, **kwargs: None


@pytest.fixture
def setup(workdir: Path) -> tuple[Database, Settings]:
    settings = Settings.resolve()
    db = Database(settings.db_url)
    (workdir / "grid.yaml").write_text(GRID)
    record_grid(db, load_grid(workdir / "grid.yaml"))
    yield db, settings
    db.dispose()


def scalars(folder: Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar series of a run folder and its `env_steps/` subfolder as TensorBoard shows them:
    (step, value) by tag."""
    series = {}
    for run in (folder, folder / "env_steps"):
        acc = EventAccumulator(str(run), size_guidance={"scalars": 0})
        acc.Reload()
        for tag in acc.Tags()["scalars"]:
            assert tag not in series
            series[tag] = [(e.step, e.value) for e in acc.Scalars(tag)]
    return series


def rows(db: Database, sql: str) -> list[Any]:
    with db.session() as s:
        return list(s.execute(text(sql)).all())


def run_folders(settings: Settings, experiment: str = "tb-exp") -> dict[int, Path]:
    """The experiment's run folders by run id."""
    root = settings.log_dir / "tb" / experiment
    return {int(p.name.rpartition(tb.RUN_SUFFIX)[2]): p for p in sorted(root.iterdir())}


def approx(values: list[tuple[int, float | None]]) -> list[tuple[int, Any]]:
    """What TensorBoard should show of recorded values: steps exactly, values as the event files'
    32-bit floats hold them, none where the value was not finite (recorded as NULL)."""
    return [(step, pytest.approx(value, rel=1e-6, abs=1e-6)) for step, value in values if value is not None]


def test_a_tiny_experiment_s_metrics_and_returns_are_read_back_by_tensorboard(
    setup: tuple[Database, Settings],
) -> None:
    db, settings = setup
    assert (
        Scheduler(db, settings, "tb-exp", display=Quiet(), backend=InProcessBackend(cpus=2)).run()
        == "finished"
    )

    folders = run_folders(settings)
    clips = dict(rows(db, "SELECT id, clip FROM runs"))
    assert {run_id: p.name for run_id, p in folders.items()} == {
        run_id: f"ppo_clip={clips[run_id]:g}_seed=0__run{run_id}" for run_id in clips
    }
    for run_id, folder in folders.items():
        series = scalars(folder)
        metrics = rows(
            db,
            "SELECT iteration, timesteps, train_return, policy_loss, value_loss, entropy, approx_kl, "
            f"steps_per_s, extra_json FROM train_metrics WHERE run_id = {run_id} ORDER BY iteration",
        )
        assert [m.iteration for m in metrics] == list(range(1, ITERATIONS + 1))
        for column in ("policy_loss", "value_loss", "entropy", "approx_kl", "steps_per_s"):
            assert series[f"train/{column}"] == approx([(m.iteration, getattr(m, column)) for m in metrics])
        extra = [(m.iteration, json.loads(m.extra_json)) for m in metrics]
        assert series["train/explained_variance"] == approx([(i, e["explained_variance"]) for i, e in extra])
        assert series["train/timesteps"] == [(m.iteration, float(m.timesteps)) for m in metrics]
        assert all(m.train_return is not None for m in metrics)  # every iteration ended episodes
        assert series["train/train_return"] == approx([(m.iteration, m.train_return) for m in metrics])
        assert series["env_steps/train/train_return"] == approx(
            [(m.timesteps, m.train_return) for m in metrics]
        )
        for target in TARGETS:
            evaluated = rows(
                db,
                "SELECT iteration, timesteps, mean_return FROM buffer_results "
                f"WHERE run_id = {run_id} AND target = '{target}' ORDER BY iteration",
            )
            assert [e.iteration for e in evaluated] == list(range(1, ITERATIONS + 1))
            assert series[f"eval/{target}"] == approx([(e.iteration, e.mean_return) for e in evaluated])
            assert series[f"env_steps/eval/{target}"] == approx(
                [(e.timesteps, e.mean_return) for e in evaluated]
            )
        assert not any(tag.startswith("adversary/") for tag in series)


def test_an_unwritable_folder_is_logged_once_and_training_goes_on(
    setup: tuple[Database, Settings], caplog: pytest.LogCaptureFixture
) -> None:
    db, settings = setup
    settings.log_dir.mkdir(parents=True, exist_ok=True)
    (settings.log_dir / "tb").write_text("a file where the folder would go\n")  # unwritable, even as root
    with caplog.at_level(logging.WARNING, logger="orch.scheduler"):
        status = Scheduler(db, settings, "tb-exp", display=Quiet(), backend=InProcessBackend(cpus=2)).run()
    assert status == "finished"
    assert rows(db, "SELECT count(*) FROM train_metrics") == [(2 * ITERATIONS,)]
    evaluations = rows(db, "SELECT count(*) FROM evaluations WHERE status = 'ok'")
    assert evaluations == [(2 * ITERATIONS * len(TARGETS),)]
    warnings = [r.getMessage() for r in caplog.records if "TensorBoard" in r.getMessage()]
    assert len(warnings) == 1, warnings
    assert str(settings.log_dir / "tb" / "tb-exp") in warnings[0]


def test_orch_tensorboard_0_turns_them_off(workdir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    on = Settings.resolve()
    assert on.tensorboard_dir == on.log_dir / "tb"
    assert [type(h) for h in standard_hooks(on, "x")] == [tb.TensorBoardHook]
    monkeypatch.setenv("ORCH_TENSORBOARD", "0")
    off = Settings.resolve()
    assert off.tensorboard_dir is None
    assert standard_hooks(off, "x") == []


# --- the hook alone, with records as the scheduler hands them ------------------------------------


class Control:
    """The part of the scheduler's control the hook uses."""

    experiment = "x"

    def __init__(self, labels: dict[int, str]) -> None:
        self.labels = labels

    def run_label(self, run_id: int) -> str:
        return self.labels[run_id]


def iteration(run_id: int, i: int, value: float, phase: str = "protagonist") -> IterationRecord:
    metrics = {"train_return": value, "approx_kl": None}
    return IterationRecord(run_id, i, phase, timesteps=64 * i, metrics=metrics)


def evaluation(run_id: int, i: int, value: float | None, purpose: str = "protocol") -> EvaluationRecord:
    return EvaluationRecord(
        evaluation_id=i,
        snapshot_id=i,
        run_id=run_id,
        iteration=i,
        target="hopper?torso_mass=6",
        purpose=purpose,
        episodes=1,
        steps_per_seed=10,
        deterministic=True,
        mean_return=value,
        request_id=None if purpose == "protocol" else 1,
        timesteps=64 * i,
    )


def test_a_run_trained_again_shows_only_its_new_steps(tmp_path: Path) -> None:
    hook, ctl = tb.TensorBoardHook(tmp_path / "x"), Control({7: "ppo seed=0"})
    hook.on_iterations(ctl, [iteration(7, i, 10.0 * i) for i in (1, 2, 3)])
    hook.on_evaluation(ctl, evaluation(7, 1, 5.0))
    hook.on_evaluation(ctl, evaluation(7, 3, 6.0))
    hook.on_tick(ctl)
    hook.on_iterations(ctl, [iteration(7, i, -1.0 * i) for i in (2, 3, 4)])  # a retry from iteration 1
    hook.on_stop(ctl)
    series = scalars(tmp_path / "x" / "ppo_seed=0__run7")
    assert series["train/train_return"] == [(1, 10.0), (2, -2.0), (3, -3.0), (4, -4.0)]
    assert series["eval/hopper?torso_mass=6"] == [(1, 5.0)]  # iteration 3's snapshot was trained again
    assert series["env_steps/train/train_return"] == [(64, 10.0), (128, -2.0), (192, -3.0), (256, -4.0)]
    assert series["env_steps/eval/hopper?torso_mass=6"] == [(64, 5.0)]
    assert "train/approx_kl" not in series  # not finite: not plotted

    # a later scheduler (`orch resume`) writes into the same folder, though the run's label has changed
    again, ctl = tb.TensorBoardHook(tmp_path / "x"), Control({7: "ppo clip=0.2 seed=0"})
    again.on_evaluation(ctl, evaluation(7, 4, 7.0))
    again.on_iterations(ctl, [iteration(7, 5, 50.0)])
    again.on_stop(ctl)
    assert [p.name for p in (tmp_path / "x").iterdir()] == ["ppo_seed=0__run7"]
    series = scalars(tmp_path / "x" / "ppo_seed=0__run7")
    assert series["train/train_return"] == [(1, 10.0), (2, -2.0), (3, -3.0), (4, -4.0), (5, 50.0)]
    assert series["eval/hopper?torso_mass=6"] == [(1, 5.0), (4, 7.0)]
    assert series["env_steps/eval/hopper?torso_mass=6"] == [(64, 5.0), (256, 7.0)]


def test_phases_and_purposes_have_their_own_tags(tmp_path: Path) -> None:
    hook, ctl = tb.TensorBoardHook(tmp_path), Control({1: "rarl seed=0"})
    for i in (1, 2):
        hook.on_iterations(ctl, [iteration(1, i, 1.0 * i), iteration(1, i, -1.0 * i, phase="adversary")])
    hook.on_evaluation(ctl, evaluation(1, 2, 3.0, purpose="validation"))
    hook.on_evaluation(ctl, evaluation(1, 2, None))  # a failed or non-finite evaluation
    hook.on_stop(ctl)
    series = scalars(tmp_path / "rarl_seed=0__run1")
    assert series["train/train_return"] == [(1, 1.0), (2, 2.0)]  # the adversary's phase restarts nothing
    assert series["adversary/train_return"] == [(1, -1.0), (2, -2.0)]
    assert series["env_steps/adversary/train_return"] == [(64, -1.0), (128, -2.0)]
    assert series["validation/hopper?torso_mass=6"] == [(2, 3.0)]
    assert "eval/hopper?torso_mass=6" not in series


def test_more_runs_than_open_files(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(tb, "MAX_OPEN_RUNS", 2)
    hook, ctl = tb.TensorBoardHook(tmp_path), Control({r: f"ppo seed={r}" for r in (1, 2, 3)})
    for i in (1, 2, 3):
        for run_id in (1, 2, 3):
            hook.on_iterations(ctl, [iteration(run_id, i, 100.0 * run_id + i)])
        hook.on_tick(ctl)
        assert len(hook._files) <= 2
    hook.on_stop(ctl)
    for run_id in (1, 2, 3):
        folder = tmp_path / f"ppo_seed={run_id}__run{run_id}"
        assert len(list(folder.glob("events.*"))) == 3  # reopened after each close: a file each time
        assert scalars(folder)["train/train_return"] == [(i, 100.0 * run_id + i) for i in (1, 2, 3)]


def test_a_failing_write_is_logged_once_and_then_nothing_is_written(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    hook, ctl = tb.TensorBoardHook(tmp_path), Control({1: "ppo seed=0"})
    hook.on_iterations(ctl, [iteration(1, 1, 1.0)])

    def full(*args: object) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(tb.EventFile, "scalars", full)
    with caplog.at_level(logging.WARNING, logger="orch.scheduler"):
        for i in (2, 3):
            hook.on_iterations(ctl, [iteration(1, i, 1.0)])
            hook.on_evaluation(ctl, evaluation(1, i, 1.0))
            hook.on_tick(ctl)
        hook.on_stop(ctl)
    assert len(caplog.records) == 1 and "No space left on device" in caplog.records[0].getMessage()
    assert hook.failed is not None and not hook._files


@pytest.mark.parametrize(
    ("label", "name"),
    [
        ("ppo clip=0.1 seed=0", "ppo_clip=0.1_seed=0__run3"),
        ("rarl chi=0.3 curriculum=ps seed=2 #2", "rarl_chi=0.3_curriculum=ps_seed=2_2__run3"),
        ("ppo from=a@best:hopper?torso_mass=6 seed=0", "ppo_from=a_best_hopper_torso_mass=6_seed=0__run3"),
        ("../..", "run__run3"),
        ("x" * 300, "x" * tb.MAX_LABEL_CHARS + "__run3"),
    ],
)
def test_run_folder_names_are_safe(label: str, name: str) -> None:
    assert tb.run_folder_name(label, 3) == name


# --- the event file's bytes -------------------------------------------------------------------------


def test_crc32c_is_castagnoli_s() -> None:
    from orchestrator.scheduler.event_file import crc32c

    assert crc32c(b"123456789") == 0xE3069283  # the check value of CRC-32C
    assert crc32c(b"") == 0


def test_the_events_are_the_bytes_tensorboardx_writes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from tensorboardX.event_file_writer import EventsWriter
    from tensorboardX.proto.event_pb2 import Event, SessionLog
    from tensorboardX.proto.summary_pb2 import Summary

    from orchestrator.scheduler import event_file as ef

    monkeypatch.setattr(ef.time, "time", lambda: 1_700_000_000.25)
    ours = ef.EventFile(tmp_path / "ours")
    ours.scalars(3, {"train/train_return": 12.5, "eval/hopper": -1e30})
    ours.restart_at(2)
    ours.scalars(2**40, {"x": 0.0})
    ours.scalars(0, {"y": 1.0})
    ours.close()

    (tmp_path / "theirs").mkdir()
    theirs = EventsWriter(str(tmp_path / "theirs" / "events"))
    summary = Summary(
        value=[
            Summary.Value(tag="train/train_return", simple_value=12.5),
            Summary.Value(tag="eval/hopper", simple_value=-1e30),
        ]
    )
    theirs.write_event(Event(wall_time=1_700_000_000.25, step=3, summary=summary))
    theirs.write_event(
        Event(wall_time=1_700_000_000.25, step=2, session_log=SessionLog(status=SessionLog.START))
    )
    only_x = Summary(value=[Summary.Value(tag="x", simple_value=0.0)])
    theirs.write_event(Event(wall_time=1_700_000_000.25, step=2**40, summary=only_x))
    only_y = Summary(value=[Summary.Value(tag="y", simple_value=1.0)])
    theirs.write_event(Event(wall_time=1_700_000_000.25, step=0, summary=only_y))
    theirs.close()
    (their_file,) = (tmp_path / "theirs").iterdir()
    assert ours.path.read_bytes() == their_file.read_bytes()
    assert ours.path.name.startswith("events.out.tfevents.1700000000.")
