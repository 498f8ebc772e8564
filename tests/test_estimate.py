"""`orch submit --dry-run` prices a grid from this machine's measured rates: calibrated once per machine
and layout, cached, refreshed from recorded runs; a wall time from the slot plan, with its range.

The timing functions are stand-ins here (tests/conftest.py: fixed rates, a cache file per test) but
for one test of the real ones on a tiny layout."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import socket
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from conftest import STAND_IN_EVAL_STEPS_PER_S, STAND_IN_STARTUP_S, STAND_IN_TRAIN_STEPS_PER_S
from typer.testing import CliRunner

import orchestrator.grid.calibration as calibration
from db.models import Run, RunStatus, TrainMetric
from db.roles import Role
from db.session import Database
from orchestrator.cli import app
from orchestrator.experiments import record_grid
from orchestrator.grid.calibration import Cache, Layout, Rate, relative_spread
from orchestrator.grid.estimate import (
    MIN_SPREAD,
    RunCost,
    WallPlan,
    grid_estimate,
    list_makespan,
    wall_estimate,
)
from orchestrator.grid.spec import load_grid
from orchestrator.settings import Settings

ROOT = Path(__file__).resolve().parent.parent
GRID = """
name: {name}
source: hopper
train:
  algorithm: {algorithm}
  seed: [0, 1]
  num_envs: {num_envs}
  horizon: 64
  batch_size: 32
  epochs: 2
  total_timesteps: {steps}
  snapshot_every: 1
evaluate:
  episodes: 2
  steps_per_seed: 100
  targets: [hopper, {{env: hopper, torso_mass: 6}}]
"""


def write_grid(
    workdir: Path, name: str = "est", *, num_envs: int = 2, steps: int = 1280, algorithm: str = "ppo"
) -> Path:
    path = workdir / f"{name}.yaml"
    path.write_text(GRID.format(name=name, num_envs=num_envs, steps=steps, algorithm=algorithm))
    return path


class Counting:
    """Counts the calls of the calibration's timing functions (the stand-ins' figures)."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.train: list[Any] = []
        self.evaluate: list[str] = []
        self.startup = 0
        self.parallel: list[tuple[str, int]] = []

        def train(config: Any, train_cpus: int) -> tuple[list[float], float]:
            self.train.append((config["num_envs"], config["algorithm"], train_cpus))
            return [STAND_IN_TRAIN_STEPS_PER_S * 0.9, STAND_IN_TRAIN_STEPS_PER_S * 1.1], 0.5

        def evaluate(env: str, episodes: int, snapshots: int) -> tuple[list[float], float]:
            self.evaluate.append(env)
            return [STAND_IN_EVAL_STEPS_PER_S], 0.02

        def startup(ray_address: str | None = None) -> float:
            self.startup += 1
            return STAND_IN_STARTUP_S

        monkeypatch.setattr(calibration, "measure_training", train)
        monkeypatch.setattr(calibration, "measure_evaluation", evaluate)

        def parallel(env: str, processes: int, seconds: float = 0.0, rounds: int = 1) -> float:
            self.parallel.append((env, processes))
            return 0.75 * processes

        monkeypatch.setattr(calibration, "measure_startup", startup)
        monkeypatch.setattr(calibration, "measure_parallel", parallel)


# --- the estimate's arithmetic -------------------------------------------------------------------------


def test_the_wall_time_of_a_made_up_plan() -> None:
    # 4 CPUs; five 100 s runs, 400 CPU-seconds of evaluation, 5 s start-up
    plan = WallPlan(cpus=4, train_cpus=1, runs=(RunCost(100.0, 10.0),) * 5, eval_core_s=400.0, startup_s=5.0)
    wall = wall_estimate(plan)
    assert wall.work_s == pytest.approx((500 + 400) / 4)  # 225
    assert wall.training_s == pytest.approx(200.0)  # five runs on four slots: two rounds
    assert wall.chain_s == pytest.approx(110.0)
    assert (wall.bound, wall.seconds) == ("work", pytest.approx(5 + 225))
    assert wall.spread == MIN_SPREAD
    assert (wall.low_s, wall.high_s) == (pytest.approx(230 * 0.75), pytest.approx(230 * 1.25))


def test_one_long_run_is_the_floor() -> None:
    plan = WallPlan(cpus=4, train_cpus=1, runs=(RunCost(1000.0, 20.0), RunCost(10.0, 20.0)), eval_core_s=60.0)
    wall = wall_estimate(plan)
    assert (wall.bound, wall.seconds) == ("longest run", pytest.approx(1020.0))
    assert wall.work_s == pytest.approx((1010 + 60) / 4)


def test_training_jobs_of_several_cpus_share_the_slots_they_fit() -> None:
    # 2 CPUs a job on 4 CPUs: two at a time; six 100 s runs take three rounds, their CPU-seconds 1200
    plan = WallPlan(cpus=4, train_cpus=2, runs=(RunCost(100.0, 1.0),) * 6, eval_core_s=0.0, spread=0.4)
    wall = wall_estimate(plan)
    assert wall.training_slots == 2
    assert wall.training_s == pytest.approx(300.0) and wall.work_s == pytest.approx(300.0)
    assert wall.seconds == pytest.approx(300.0)
    assert (wall.spread, wall.low_s, wall.high_s) == (0.4, pytest.approx(180.0), pytest.approx(420.0))


def test_jobs_side_by_side_are_slowed_by_what_the_busy_cpus_give() -> None:
    # 2 CPUs that do 1.5 CPUs' work all busy: two 100 s runs side by side take 133 s each
    runs = (RunCost(100.0, 6.0),) * 2
    plan = WallPlan(cpus=2, train_cpus=1, runs=runs, eval_core_s=50.0, speedup=1.5)
    assert plan.slowdowns() == (pytest.approx(2 / 1.5), pytest.approx(2 / 1.5))
    wall = wall_estimate(plan)
    assert wall.work_s == pytest.approx((200 + 50) / 1.5)
    assert wall.training_s == pytest.approx(100 * 2 / 1.5)
    assert wall.chain_s == pytest.approx(106 * 2 / 1.5)
    assert (wall.bound, wall.slowdown) == ("work", pytest.approx(2 / 1.5))
    # the same plan on an ideal machine
    ideal = wall_estimate(dataclasses.replace(plan, speedup=None))
    assert (ideal.work_s, ideal.slowdown) == (pytest.approx(125.0), 1.0)


def test_a_job_alone_is_not_slowed() -> None:
    alone = WallPlan(cpus=2, train_cpus=1, runs=(RunCost(100.0, 0.0),), eval_core_s=0.0, speedup=1.5)
    assert not alone.side_by_side and alone.slowdowns() == (1.0, 1.0)
    assert wall_estimate(alone).seconds == pytest.approx(100.0)


def test_a_training_job_on_every_cpu_was_calibrated_as_busy_as_it_runs() -> None:
    # its calibration already stepped on both CPUs: only the one-CPU evaluations beside it slow down
    plan = WallPlan(
        cpus=2,
        train_cpus=2,
        runs=(RunCost(100.0, 4.0),) * 2,
        eval_core_s=30.0,
        speedup=1.5,
        train_speedup=1.5,
    )
    one_cpu, training = plan.slowdowns()
    assert (one_cpu, training) == (pytest.approx(2 / 1.5), 1.0)
    wall = wall_estimate(plan)
    assert wall.training_s == pytest.approx(200.0)  # one training slot: one after the other
    assert wall.work_s == pytest.approx((200 * 1.5 + 30) / 1.5)


def test_runs_take_the_first_free_slot_in_order() -> None:
    assert list_makespan([3.0, 1.0, 1.0, 1.0], 2) == 3.0
    assert list_makespan([1.0, 1.0, 3.0], 2) == 4.0  # the long one last: it waits for a slot
    assert list_makespan([], 2) == 0.0


def test_the_spread_of_measurements() -> None:
    assert relative_spread([10.0]) == 0.0
    assert relative_spread([9.0, 10.0, 11.0]) == pytest.approx(0.1)
    many = [100.0] * 18 + [10.0, 1000.0]  # deciles: the rare extremes do not count
    assert relative_spread(many) == 0.0


def test_the_estimate_of_a_grid_adds_its_runs_and_evaluations(workdir: Path) -> None:
    counts_grid = load_grid(write_grid(workdir))
    data = grid_estimate(counts_grid, Settings.resolve(), train_cpus=1)
    runs = counts_grid.runs
    train_s = sum(0.1 + r.total_timesteps / STAND_IN_TRAIN_STEPS_PER_S for r in runs)
    # per snapshot and target: the set-up, then 2 seeds x 100 steps
    eval_s = counts_grid.snapshots * 2 * (0.01 + 200 / STAND_IN_EVAL_STEPS_PER_S)
    assert data["train_core_hours"] == pytest.approx(train_s / 3600, abs=1e-6)  # printed to 6 places
    assert data["eval_core_hours"] == pytest.approx(eval_s / 3600, abs=1e-6)
    wall = data["wall_time"]
    assert wall["train_cpus"] == 1 and wall["cpus"] == calibration.usable_cpus()
    assert wall["seconds"] == pytest.approx(
        STAND_IN_STARTUP_S + max(wall["work_s"], wall["training_s"], wall["chain_s"]), abs=0.2
    )
    basis = data["estimate_basis"]
    (train,) = basis["train"]
    assert train["layout"] == {
        "source": "hopper",
        "num_envs": 2,
        "horizon": 64,
        "minibatch": 64,
        "epochs": 2,
        "family": "ppo",
        "train_cpus": 1,
    }
    assert (train["runs"], train["basis"]) == (2, "calibrated")
    assert [e["env"] for e in basis["evaluate"]] == ["hopper"]  # both targets are Hopper's


# --- calibration, cached and reused ----------------------------------------------------------------------


def test_each_layout_is_calibrated_once_per_machine_and_the_cache_reused(
    workdir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    counting = Counting(monkeypatch)
    settings = Settings.resolve()
    grid = load_grid(write_grid(workdir))
    first = grid_estimate(grid, settings)
    assert counting.train == [(2, "ppo", 1)] and counting.evaluate == ["hopper"] and counting.startup == 1
    cpus = calibration.usable_cpus()
    assert counting.parallel == ([("hopper", cpus)] if cpus > 1 else [])
    if cpus > 1:
        assert first["estimate_basis"]["parallel_speedup"] == pytest.approx(0.75 * cpus)
        assert first["wall_time"]["slowdown"] == pytest.approx(1 / 0.75, abs=1e-3)
    cache = json.loads(Path(os.environ[calibration.CACHE_ENV]).read_text())
    (machine,) = cache["machines"]
    assert socket.gethostname() in machine and calibration.cpu_model() in machine
    (key,) = cache["machines"][machine]["train"]
    assert key == "hopper 2x64 minibatch 64 x2 ppo 1cpu"

    again = grid_estimate(grid, settings)  # warm: nothing is measured
    assert len(counting.train) == 1 and len(counting.evaluate) == 1 and counting.startup == 1
    assert len(counting.parallel) == (1 if cpus > 1 else 0)
    assert again["wall_time"] == first["wall_time"]

    grid_estimate(load_grid(write_grid(workdir, "wider", num_envs=4)), settings)  # a new layout
    grid_estimate(load_grid(write_grid(workdir, "rarl", algorithm="rarl", steps=2560)), settings)
    grid_estimate(grid, settings, train_cpus=2)  # another job size
    assert counting.train[1:] == [(4, "ppo", 1), (2, "rarl", 1), (2, "ppo", 2)]
    assert len(counting.evaluate) == 1, "the same evaluation protocol on the same env"

    monkeypatch.setattr(calibration, "machine", lambda: {"host": "other", "cpu": "X", "cores": 64})
    grid_estimate(grid, settings)  # another machine: its own figures
    assert len(counting.train) == 5 and counting.startup == 2
    assert len(json.loads(Path(os.environ[calibration.CACHE_ENV]).read_text())["machines"]) == 2


def test_a_broken_cache_file_is_measured_again(workdir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    counting = Counting(monkeypatch)
    Path(os.environ[calibration.CACHE_ENV]).write_text("{not json")
    grid_estimate(load_grid(write_grid(workdir)), Settings.resolve())
    assert len(counting.train) == 1
    assert (
        json.loads(Path(os.environ[calibration.CACHE_ENV]).read_text())["version"]
        == calibration.CACHE_VERSION
    )


def test_the_cache_is_under_the_users_cache_dir_unless_moved(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv(calibration.CACHE_ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert calibration.cache_path() == tmp_path / "xdg" / "orch" / "calibration.json"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert calibration.cache_path() == Path.home() / ".cache" / "orch" / "calibration.json"
    monkeypatch.setenv(calibration.CACHE_ENV, str(tmp_path / "mine.json"))
    assert calibration.cache_path() == tmp_path / "mine.json"


# --- refreshed from recorded runs ----------------------------------------------------------------------


def record_finished(db: Database, experiment: str, rates: dict[int, list[float]], node: str) -> None:
    """Mark the experiment's runs finished on `node`, with iterations 1.. at the given steps/s."""
    with db.session() as s:
        runs = s.query(Run).filter(Run.experiment.has(name=experiment)).order_by(Run.id).all()
        for run, (seed, values) in zip(runs, sorted(rates.items()), strict=False):
            run.status, run.node = RunStatus.FINISHED, node
            for i, value in enumerate(values, start=1):
                s.add(
                    TrainMetric(
                        run_id=run.id, iteration=i, phase=Role.PROTAGONIST, timesteps=i, steps_per_s=value
                    )
                )
            assert run.seed == seed


def test_recorded_runs_of_the_layout_refresh_the_rate(workdir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    counting = Counting(monkeypatch)
    settings = Settings.resolve()
    db = Database(settings.db_url)
    done = load_grid(write_grid(workdir, "done"))
    record_grid(db, done)
    # iteration 1 is not counted (a run's first touches); per run the median, then their median
    record_finished(
        db, "done", {0: [1.0, 900.0, 1000.0, 1100.0], 1: [1.0, 1200.0, 1300.0, 1400.0]}, socket.gethostname()
    )
    other = load_grid(write_grid(workdir, "elsewhere"))  # the same layout, on another host
    record_grid(db, other)
    record_finished(db, "elsewhere", {0: [5.0, 5.0], 1: [5.0, 5.0]}, "somewhere-else/abc")
    db.dispose()

    grid = load_grid(write_grid(workdir, "new"))  # the layout of "done"
    data = grid_estimate(grid, settings)
    (train,) = data["estimate_basis"]["train"]
    assert train["basis"] == "recorded" and train["steps_per_s"] == round((1000 + 1300) / 2)
    assert "2 finished runs (6 iterations)" in train["detail"]
    assert counting.train == [], "nothing to calibrate"
    cached = Cache.here().train_rate(Layout.of_config(grid.runs[0].config, 1))
    assert cached is not None and (cached.basis, cached.steps_per_s) == ("recorded", 1150.0)

    # elsewhere (no database), the cached recorded rate still prices the layout
    monkeypatch.setenv("ORCH_DB_URL", f"sqlite:///{workdir / 'none' / 'orch.db'}")
    again = grid_estimate(grid, Settings.resolve())
    assert again["estimate_basis"]["train"][0]["basis"] == "recorded"
    assert counting.train == []

    # the layout nobody ran on this host is calibrated
    grid_estimate(load_grid(write_grid(workdir, "four", num_envs=4)), settings)
    assert counting.train == [(4, "ppo", 1)]


def test_unfinished_runs_are_not_recorded_rates(workdir: Path) -> None:
    settings = Settings.resolve()
    db = Database(settings.db_url)
    record_grid(db, load_grid(write_grid(workdir, "running")))
    record_finished(db, "running", {0: [1.0, 900.0], 1: [1.0, 900.0]}, socket.gethostname())
    with db.session() as s:
        for run in s.query(Run).all():
            run.status = RunStatus.RUNNING
    db.dispose()
    layout = Layout.of_config(load_grid(write_grid(workdir, "x")).runs[0].config, 1)
    assert calibration.recorded_rates(settings, [layout]) == {}


# --- what the dry run prints, and what it does not do ------------------------------------------------


def test_the_dry_run_prints_the_wall_time_and_its_range(workdir: Path) -> None:
    grid = write_grid(workdir)
    result = CliRunner().invoke(app, ["submit", str(grid), "--dry-run"], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    (line,) = [ln for ln in result.stdout.splitlines() if ln.startswith("wall time")]
    assert " to " in line and "on " in line and "CPUs, bound by" in line, line
    assert "training rate, hopper, 2 envs x 64 steps, minibatch 64, 2 epochs, ppo:" in result.stdout
    assert calibration.CACHE_ENV in result.stdout

    shown = json.loads(CliRunner().invoke(app, ["submit", str(grid), "--dry-run", "--json"]).stdout)
    wall = shown["wall_time"]
    assert wall["low_s"] < wall["seconds"] < wall["high_s"]
    assert wall["high_s"] / wall["seconds"] == pytest.approx(1 + wall["spread"], rel=0.02)
    assert wall["spread"] >= MIN_SPREAD
    assert shown["estimate_basis"]["train"][0]["basis"] == "calibrated"
    two = json.loads(
        CliRunner().invoke(app, ["submit", str(grid), "--dry-run", "--json", "--train-cpus", "2"]).stdout
    )
    assert two["wall_time"]["train_cpus"] == 2


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_a_dry_run_writes_nothing_to_an_existing_database(workdir: Path) -> None:
    settings = Settings.resolve()
    db = Database(settings.db_url)
    record_grid(db, load_grid(write_grid(workdir, "there")))
    record_finished(db, "there", {0: [1.0, 900.0], 1: [1.0, 900.0]}, socket.gethostname())
    db.dispose()
    path = workdir / "orch.db"
    before = _digest(path)
    for args in (["--dry-run"], ["--dry-run", "--json"]):
        result = CliRunner().invoke(app, ["submit", str(write_grid(workdir, "there")), *args])
        assert result.exit_code == 0, result.output
        result = CliRunner().invoke(app, ["submit", str(write_grid(workdir, "fresh", num_envs=4)), *args])
        assert result.exit_code == 0, result.output
    assert _digest(path) == before
    assert not (workdir / "orch-store").exists()


def test_a_warm_dry_run_measures_nothing_and_imports_no_torch(workdir: Path) -> None:
    grid = write_grid(workdir)
    warm = CliRunner().invoke(app, ["submit", str(grid), "--dry-run", "--json"])  # fills the cache
    assert warm.exit_code == 0, warm.output
    code = (
        "import json, sys, time; t = time.perf_counter()\n"
        "from orchestrator.grid.estimate import grid_estimate\n"
        "from orchestrator.settings import Settings\n"
        "from orchestrator.grid.spec import load_grid\n"
        "import orchestrator.grid.calibration as c\n"
        "def refuse(*a, **k): raise AssertionError('measured with a warm cache')\n"
        "c.measure_training = c.measure_evaluation = c.measure_startup = c.measure_parallel = refuse\n"
        f"grid_estimate(load_grid({str(grid)!r}), Settings.resolve())\n"
        "print(json.dumps({'s': time.perf_counter() - t, 'torch': 'torch' in sys.modules}))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=workdir, timeout=120
    ).stdout
    shown = json.loads(out.strip().splitlines()[-1])
    assert shown["torch"] is False
    assert shown["s"] < 10.0, shown


# --- the real measurements, on a tiny layout --------------------------------------------------------------


@pytest.mark.usefixtures("real_measurements")
def test_the_real_calibration_times_the_training_and_evaluation_jobs() -> None:
    config = {
        "algorithm": "ppo",
        "source": "hopper",
        "num_envs": 2,
        "horizon": 32,
        "batch_size": 32,
        "epochs": 1,
        "total_timesteps": 10_000,
        "snapshot_every": 10,
        "seed": 0,
    }
    rates, start_s = calibration.measure_training(config, train_cpus=1)
    assert 1 <= len(rates) <= calibration.MAX_TIMED_ITERATIONS and all(r > 0 for r in rates)
    assert start_s >= 0
    eval_rates, setup_s = calibration.measure_evaluation("hopper", episodes=2, snapshots=2)
    assert eval_rates[0] > 0 and setup_s >= 0
    assert calibration.measure_startup() > 0  # a near-empty experiment submitted and waited for
    speedup = calibration.measure_parallel("hopper", 2, seconds=0.2, rounds=1)
    assert 0 < speedup <= 2


def test_the_start_up_is_cached_apart_for_local_ray_and_a_cluster(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    asked: list[str | None] = []

    def startup(ray_address: str | None = None) -> float:
        asked.append(ray_address)
        return 9.0 if ray_address is None else 1.5

    monkeypatch.setattr(calibration, "measure_startup", startup)
    cache = Cache(tmp_path / "c.json", {"host": "h", "cpu": "c", "cores": 2})
    assert calibration.startup_seconds(cache) == 9.0
    assert calibration.startup_seconds(cache, "ray://head:10001") == 1.5
    assert calibration.startup_seconds(cache) == 9.0 and asked == [None, "ray://head:10001"]
    cache.save()
    again = Cache(tmp_path / "c.json", {"host": "h", "cpu": "c", "cores": 2})
    assert (again.startup_s("local ray"), again.startup_s("cluster")) == (9.0, 1.5)


def test_a_rate_round_trips_through_the_cache(tmp_path: Path) -> None:
    cache = Cache(tmp_path / "c.json", {"host": "h", "cpu": "c", "cores": 2})
    layout = Layout("hopper", 16, 2048, 1024, 10, "ppo", 1)
    rate = Rate(1234.5, 0.1, "calibrated", "here", "now", 3, 0.2)
    cache.put_train(layout, rate)
    cache.save()
    assert Cache(tmp_path / "c.json", {"host": "h", "cpu": "c", "cores": 2}).train_rate(layout) == rate
    assert Cache(tmp_path / "c.json", {"host": "h", "cpu": "c", "cores": 4}).train_rate(layout) is None
