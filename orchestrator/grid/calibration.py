"""This machine's measured rates for `orch submit --dry-run`: a short calibration, cached per machine
and per layout, refreshed from the runs the database has recorded.

A run's training rate depends on its layout (`Layout`: env, envs, horizon, minibatch, epochs, the
algorithm family and the CPUs a training job has) and on the machine. The rate of a layout comes, in
this order, from:

1. the median steps/s of this machine's finished runs of that layout in the database (their
   iterations after the first), which then replaces the cached figure;
2. the cache, a small JSON file per user (`cache_path`: `ORCH_CALIBRATION_CACHE`, else
   `$XDG_CACHE_HOME/orch/calibration.json`, else `~/.cache/orch/calibration.json`), keyed by machine
   (host name, CPU model, cores) and layout;
3. a calibration: the real training job (`workers.train.Trainer`) of that layout, one iteration
   untimed, then iterations timed for about `CALIBRATION_S` (at least one).

The evaluation rate of an env is calibrated the same way: the real evaluation job on a random
policy's snapshot, cached per machine and env. Two more figures are measured once per machine and
cached: the start-up a command pays before its first job and after its last (`measure_startup`:
local Ray's start and stop and a worker's imports, or a worker's imports where the jobs run on a
cluster) and how much more work the CPUs do all busy than one alone (`measure_parallel`: one-CPU
training jobs side by side; few machines give N times one CPU's work on N CPUs, and two vCPUs that
share a core give ~1.3). With the cache warm a dry run
measures nothing and imports no torch. The database is only read.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import os
import platform
import socket
import statistics
import tempfile
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from orchestrator.settings import Settings

CACHE_ENV = "ORCH_CALIBRATION_CACHE"
"""environment variable: the calibration cache's file"""
CACHE_VERSION = 5
"""2: the start-up includes Ray's start and stop; 3: the parallel speed-up of training jobs; 4: the
start-up of a scheduler whose process imports no torch (figures of 3 are seconds too long); 5:
trainers that no longer import torch._dynamo (figures of 4 are ~3 s too long a worker)"""
CALIBRATION_S = 1.0
"""how long a layout's timed iterations take at least (one iteration if it takes longer)"""
MAX_TIMED_ITERATIONS = 3
EVAL_CALIBRATION_S = 0.5
"""how long the timed evaluation call takes, about"""
RECORDED_RUNS = 2000
"""finished runs looked at, the most recent first"""
PARALLEL_S = 1.5
"""how long each job trains in the parallel calibration, alone and then all together"""
PARALLEL_ROUNDS = 3


@dataclass(frozen=True)
class Layout:
    """What a training job's steps/s depends on, beyond the machine."""

    source: str
    num_envs: int
    horizon: int
    minibatch: int
    epochs: int
    family: str
    """"ppo" or "rarl" (the RARL family: rarl, sc-rarl, acc-rarl)"""
    train_cpus: int

    @classmethod
    def of_config(cls, config: Mapping[str, Any], train_cpus: int) -> Layout:
        """The layout of a run's resolved config (as `runs.config_json` and a grid's runs hold it)."""
        from workers.config import RARL_ALGORITHMS, minibatch_of, with_added_defaults

        c = with_added_defaults(config)
        return cls(
            source=str(c["source"]),
            num_envs=int(c["num_envs"]),
            horizon=int(c["horizon"]),
            minibatch=minibatch_of(c),
            epochs=int(c["epochs"]),
            family="rarl" if c["algorithm"] in RARL_ALGORITHMS else "ppo",
            train_cpus=train_cpus,
        )

    @property
    def key(self) -> str:
        """The cache's key: 'hopper 16x2048 minibatch 1024 x10 ppo 1cpu'."""
        return (
            f"{self.source} {self.num_envs}x{self.horizon} minibatch {self.minibatch} x{self.epochs} "
            f"{self.family} {self.train_cpus}cpu"
        )

    def same_run_layout(self, other: Layout) -> bool:
        """The same layout but for `train_cpus` (a recorded run's is not recorded)."""
        return dataclasses.replace(self, train_cpus=other.train_cpus) == other


@dataclass(frozen=True)
class Rate:
    """A measured rate in env steps/s, and what it rests on."""

    steps_per_s: float
    spread: float
    """relative half-width of the measurements: (high - low) / (2 median); 0 from one measurement"""
    basis: str
    """'recorded' (finished runs), 'calibrated' (measured here) or 'assumed' (a test's stand-in)"""
    detail: str
    """the basis in words"""
    measured_at: str
    samples: int
    start_s: float = 0.0
    """seconds of set-up: a training run's start in a warm worker (its envs, networks), an
    evaluation's per snapshot (loading it, its streams); 0 where not measured"""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Rate:
        fields = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in fields})


def relative_spread(samples: Sequence[float]) -> float:
    """How far the samples spread around their median, as a fraction: (high - low) / (2 median),
    high and low the 90th and 10th percentiles (the extremes for fewer than 10 samples), so a rare
    outlier among many samples does not widen it."""
    if len(samples) < 2:
        return 0.0
    ordered = sorted(samples)
    median = statistics.median(ordered)
    if len(ordered) >= 10:
        deciles = statistics.quantiles(ordered, n=10, method="inclusive")
        low, high = deciles[0], deciles[-1]
    else:
        low, high = ordered[0], ordered[-1]
    return (high - low) / (2 * median) if median > 0 else 0.0


def rate_from(samples: Sequence[float], basis: str, detail: str, start_s: float = 0.0) -> Rate:
    """A `Rate` at the median of `samples` (steps/s), measured now."""
    return Rate(
        steps_per_s=float(statistics.median(samples)),
        spread=relative_spread(samples),
        basis=basis,
        detail=detail,
        measured_at=now(),
        samples=len(samples),
        start_s=start_s,
    )


def now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")


# --- the machine and the cache ------------------------------------------------------------------------


def usable_cpus() -> int:
    """CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine() -> dict[str, Any]:
    """What the cache keys rates by: host name, CPU model, cores."""
    return {"host": socket.gethostname(), "cpu": cpu_model(), "cores": os.cpu_count() or 1}


def machine_key(m: Mapping[str, Any]) -> str:
    return f"{m['host']} | {m['cpu']} | {m['cores']} cores"


def cache_path() -> Path:
    """The calibration cache's file: `ORCH_CALIBRATION_CACHE`, else under the user's cache dir."""
    given = os.environ.get(CACHE_ENV)
    if given:
        return Path(given).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "orch" / "calibration.json"


class Cache:
    """This machine's cached rates: training per layout key, evaluation per env. `save` writes the
    file whole (a failure to write is ignored: the cache is a convenience, never the record)."""

    def __init__(self, path: Path, machine_info: Mapping[str, Any]) -> None:
        self.path = path
        self.machine = dict(machine_info)
        self.key = machine_key(machine_info)
        self._all = self._read()
        mine = self._all["machines"].setdefault(self.key, {})
        mine["machine"] = self.machine
        self.train: dict[str, Any] = mine.setdefault("train", {})
        self.evaluate: dict[str, Any] = mine.setdefault("evaluate", {})
        self._mine = mine
        self.changed = False

    @classmethod
    def here(cls) -> Cache:
        return cls(cache_path(), machine())

    def _read(self) -> dict[str, Any]:
        try:
            data = json.loads(self.path.read_text())
        except (OSError, ValueError):
            return {"version": CACHE_VERSION, "machines": {}}
        if not isinstance(data, dict) or data.get("version") != CACHE_VERSION:
            return {"version": CACHE_VERSION, "machines": {}}
        if not isinstance(data.get("machines"), dict):
            data["machines"] = {}
        return data

    def train_rate(self, layout: Layout) -> Rate | None:
        return _rate(self.train.get(layout.key))

    def eval_rate(self, env: str) -> Rate | None:
        return _rate(self.evaluate.get(env))

    def startup_s(self, where: str) -> float | None:
        """The start-up measured for `where` ('local ray' or 'cluster')."""
        entry = self._mine.get("startup", {}).get(where)
        seconds = entry.get("seconds") if isinstance(entry, dict) else None
        return float(seconds) if isinstance(seconds, int | float) and seconds >= 0 else None

    def put_startup(self, where: str, seconds: float) -> None:
        self._mine.setdefault("startup", {})[where] = {"seconds": seconds, "measured_at": now()}
        self.changed = True

    def speedup(self, env: str, processes: int) -> float | None:
        """How many times one job's work `processes` one-CPU training jobs of `env` side by side do."""
        value = self._mine.get("parallel", {}).get(env, {}).get(str(processes))
        return float(value) if isinstance(value, int | float) and 0 < value <= processes else None

    def put_speedup(self, env: str, processes: int, speedup: float) -> None:
        self._mine.setdefault("parallel", {}).setdefault(env, {})[str(processes)] = speedup
        self.changed = True

    def put_train(self, layout: Layout, rate: Rate) -> None:
        self.train[layout.key] = rate.to_dict()
        self.changed = True

    def put_eval(self, env: str, rate: Rate) -> None:
        self.evaluate[env] = rate.to_dict()
        self.changed = True

    def save(self) -> None:
        if not self.changed:
            return
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            tmp = self.path.with_name(f"{self.path.name}.{os.getpid()}.tmp")
            tmp.write_text(json.dumps(self._all, indent=1, sort_keys=True) + "\n")
            tmp.replace(self.path)
            self.changed = False
        except OSError:
            pass


def _rate(entry: Any) -> Rate | None:
    """A cached entry as a Rate; None for a missing or malformed one (measured again)."""
    if not isinstance(entry, dict):
        return None
    try:
        rate = Rate.from_dict(entry)
        return rate if float(rate.steps_per_s) > 0 and math.isfinite(float(rate.steps_per_s)) else None
    except (TypeError, ValueError):
        return None


# --- measuring ----------------------------------------------------------------------------------------


@contextmanager
def _env_processes(count: int) -> Iterator[None]:
    """The training job's env processes, as a job with `count` CPUs has them (`--train-cpus`)."""
    saved = os.environ.get("ORCH_ENV_THREADS")
    os.environ["ORCH_ENV_THREADS"] = str(count)
    try:
        yield
    finally:
        if saved is None:
            os.environ.pop("ORCH_ENV_THREADS", None)
        else:
            os.environ["ORCH_ENV_THREADS"] = saved


def calibration_config(config: Mapping[str, Any], iterations: int) -> dict[str, Any]:
    """A run's config cut to `iterations` iterations from scratch, no snapshot before the last."""
    from workers.config import counted_timesteps_of, with_added_defaults

    c = {k: v for k, v in with_added_defaults(config).items() if k != "init_from"}
    c["total_timesteps"] = iterations * counted_timesteps_of(c)
    c["snapshot_every"] = iterations
    return c


def measure_training(config: Mapping[str, Any], train_cpus: int) -> tuple[list[float], float]:
    """(steps/s of each timed iteration, seconds a run takes to start in a warm worker) of the real
    training job of `config`'s layout: one iteration untimed, then timed ones for `CALIBRATION_S` or
    one at least; then the job built once more, timed (its envs, their processes, the networks), as
    a worker of the pool builds each next run."""
    from workers.config import TrainConfig
    from workers.train import Trainer

    train_config = TrainConfig.from_dict(calibration_config(config, 1 + MAX_TIMED_ITERATIONS))
    steps = train_config.iteration_timesteps
    rates: list[float] = []
    with tempfile.TemporaryDirectory(prefix="orch-calibration-") as tmp, _env_processes(train_cpus):
        store = f"file://{tmp}"
        with Trainer(train_config, store) as trainer:
            trainer.run_iterations(1)  # first touches of buffers and kernels: not timed
            timed_from = time.perf_counter()
            while not trainer.done and (not rates or time.perf_counter() - timed_from < CALIBRATION_S):
                t0 = time.perf_counter()
                trainer.run_iterations(1)
                rates.append(steps / (time.perf_counter() - t0))
        started = time.perf_counter()
        Trainer(train_config, store).close()
        start_s = time.perf_counter() - started
    return rates, start_s


def measure_evaluation(env: str, episodes: int, snapshots: int) -> tuple[list[float], float]:
    """(env steps/s, seconds of set-up per snapshot) of the real evaluation job on `env`: a batch of
    `snapshots` snapshots of a random policy (which falls early, so resets more often than a trained
    one), `episodes` seeds each. After an untimed call, a short and a long call are timed: the rate is
    the long one's extra steps over its extra time, the set-up what the short one took beyond its
    steps."""
    import torch

    from db.store import SnapshotStore
    from workers.algos.networks import GaussianPolicy
    from workers.algos.normalizer import RunningMeanStd
    from workers.envs import make
    from workers.evaluate import evaluate
    from workers.jobs import SnapshotToEvaluate
    from workers.snapshot import policy_state, write_snapshot

    probe = make(env)
    obs_dim = int(probe.observation_space.shape[0])  # type: ignore[index]
    act_dim = int(probe.action_space.shape[0])  # type: ignore[index]
    probe.close()
    seeds, count = eval_streams(episodes, snapshots)
    with tempfile.TemporaryDirectory(prefix="orch-calibration-") as tmp:
        url = f"file://{tmp}"
        store = SnapshotStore(url)
        batch = []
        for i in range(count):
            policy = GaussianPolicy(obs_dim, act_dim, generator=torch.Generator().manual_seed(i))
            uri = write_snapshot(store, *policy_state(policy, RunningMeanStd(obs_dim))).uri
            batch.append(SnapshotToEvaluate(i + 1, uri))

        def timed(steps: int) -> float:
            t0 = time.perf_counter()
            evaluate(url, batch, env, seeds, steps)
            return time.perf_counter() - t0

        timed(16)  # imports, the model's compilation: not timed
        short = 64
        short_s = timed(short)
        long = short + max(64, int(short / short_s * EVAL_CALIBRATION_S))  # about that much longer
        long_s = timed(long)
    streams = seeds * count
    rate = streams * (long - short) / max(long_s - short_s, 1e-9)
    return [rate], max(0.0, short_s - streams * short / rate) / count


def eval_streams(episodes: int, snapshots: int) -> tuple[int, int]:
    """(seeds, snapshots) the evaluation calibration runs: the protocol's, at most 256 streams."""
    seeds = max(1, min(episodes, 256))
    return seeds, max(1, min(snapshots, 256 // seeds))


STARTUP_GRID = """
name: startup
source: {env}
train: {{algorithm: ppo, seed: [0, 1], num_envs: 1, horizon: 16, batch_size: 16, epochs: 1,
        total_timesteps: 16, snapshot_every: 1}}
evaluate: {{episodes: 1, steps_per_seed: 16, targets: [{env}]}}
"""
"""a near-empty experiment: what `orch submit --wait` takes for it is what any grid pays besides its jobs"""

CONNECT_PROBE = """
import ray
from orchestrator.scheduler.backend import RayBackend
backend = RayBackend({address!r})
backend.start()

@ray.remote(num_cpus=1)
def imports() -> None:
    import workers.evaluate, workers.train

ray.get(imports.remote())
backend.shutdown()
"""
"""a scheduler's start on a cluster without its database: the connection, one worker's imports"""


def measure_startup(ray_address: str | None = None, env: str = "hopper") -> float:
    """Seconds a command pays besides its jobs. On local Ray: `orch submit --wait` of a near-empty
    experiment (`STARTUP_GRID`: two runs of one 16-step iteration, two 16-step evaluations) in a new
    process, a throw-away directory, database and store: the command's start, Ray's start and stop,
    the workers' starts and imports of the jobs (the pool's start side by side), the scheduler's
    bookkeeping. With `ray_address`: a new process that connects to the cluster and has one worker
    import the jobs."""
    import subprocess
    import sys

    env_vars = {**os.environ, "RAY_ENABLE_UV_RUN_RUNTIME_ENV": "0"}
    with tempfile.TemporaryDirectory(prefix="orch-calibration-") as tmp:
        if ray_address is None:
            grid = Path(tmp) / "startup.yaml"
            grid.write_text(STARTUP_GRID.format(env=env))
            env_vars |= {"ORCH_DB_URL": f"sqlite:///{tmp}/orch.db", "ORCH_STORE_URL": f"file://{tmp}/store"}
            env_vars.pop("RAY_ADDRESS", None)
            command = ["-m", "orchestrator.cli", "submit", str(grid), "--wait"]
        else:
            command = ["-c", CONNECT_PROBE.format(address=ray_address)]
        started = time.perf_counter()
        subprocess.run(
            [sys.executable, *command], check=True, capture_output=True, timeout=300, cwd=tmp, env=env_vars
        )
        return time.perf_counter() - started


def startup_seconds(cache: Cache, ray_address: str | None = None) -> float:
    """A command's start-up in seconds (`measure_startup`), cached per machine for local Ray and for a
    cluster."""
    where = "local ray" if ray_address is None else "cluster"
    seconds = cache.startup_s(where)
    if seconds is None:
        seconds = measure_startup(ray_address)
        cache.put_startup(where, seconds)
    return seconds


PARALLEL_LAYOUT = {"algorithm": "ppo", "num_envs": 4, "horizon": 512, "batch_size": 64, "epochs": 10}
"""the small training job the parallel calibration runs side by side (the quickstart's layout): env
stepping, the policy's forward and the update's matrix products in a training job's proportions"""


def _train_for(env: str, seconds: float, ready: Any, go: Any, out: Any) -> None:
    """A parallel calibration's process: a one-CPU training job of `env` (`PARALLEL_LAYOUT`), one
    iteration untimed, then from `go` on iterations for `seconds` (one at least); its steps/s on `out`."""
    os.environ["ORCH_ENV_THREADS"] = "1"
    from workers.config import TrainConfig
    from workers.train import Trainer

    config = TrainConfig.from_dict(calibration_config({**PARALLEL_LAYOUT, "source": env, "seed": 0}, 1000))
    tmp = tempfile.TemporaryDirectory(prefix="orch-calibration-")
    with tmp, Trainer(config, f"file://{tmp.name}") as job:
        job.run_iterations(1)
        ready.put(True)
        go.wait()
        started = time.perf_counter()
        iterations = 0
        while iterations == 0 or time.perf_counter() - started < seconds:
            job.run_iterations(1)
            iterations += 1
        out.put(iterations * config.iteration_timesteps / (time.perf_counter() - started))


def measure_parallel(
    env: str, processes: int, seconds: float = PARALLEL_S, rounds: int = PARALLEL_ROUNDS
) -> float:
    """How many times one job's work `processes` one-CPU training jobs of `env` side by side do
    (`processes` on an ideal machine; less where the CPUs share a core's units or its caches): the
    same small job (`PARALLEL_LAYOUT`) alone, then `processes` at once, each timed for `seconds`,
    `rounds` times."""
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")  # the dry run's process may hold torch's threads

    def together(count: int) -> float:
        ready, out, go = ctx.Queue(), ctx.Queue(), ctx.Event()
        procs = [ctx.Process(target=_train_for, args=(env, seconds, ready, go, out)) for _ in range(count)]
        for p in procs:
            p.start()
        try:
            for _ in procs:
                ready.get(timeout=300)
            go.set()
            return sum(out.get(timeout=300 + 4 * seconds) for _ in procs)
        finally:
            for p in procs:
                p.join(timeout=30)
                if p.is_alive():
                    p.kill()

    # the VM's speed swings within seconds: alone and side by side alternate, and the medians count
    ones, alls = [], []
    for _ in range(rounds):
        ones.append(together(1))
        alls.append(together(processes))
    one = statistics.median(ones)
    return min(float(processes), statistics.median(alls) / one) if one > 0 else float(processes)


def parallel_speedup(cache: Cache, env: str, processes: int) -> float:
    """`measure_parallel`'s speed-up of `processes` busy CPUs on `env`, cached per machine (1 for one)."""
    if processes <= 1:
        return 1.0
    speedup = cache.speedup(env, processes)
    if speedup is None:
        speedup = measure_parallel(env, processes)
        cache.put_speedup(env, processes, speedup)
    return speedup


# --- recorded runs ------------------------------------------------------------------------------------


def recorded_rates(settings: Settings, layouts: Iterable[Layout]) -> dict[Layout, Rate]:
    """Per layout, the median steps/s of this host's finished runs of it in the database (iterations
    after each run's first); nothing where the database is absent or has none. Reads only."""
    wanted = list(layouts)
    if not wanted or not settings.database_exists():
        return {}
    from sqlalchemy import select

    from db.models import Run, RunStatus, TrainMetric
    from db.session import Database

    host = socket.gethostname()
    db = Database(settings.db_url, create=False)
    try:
        with db.session() as s:
            runs = s.execute(
                select(Run.id, Run.config_json, Run.node)
                .where(Run.status == RunStatus.FINISHED, Run.node.is_not(None))
                .order_by(Run.id.desc())
                .limit(RECORDED_RUNS)
            ).all()
            by_layout: dict[Layout, list[int]] = {}
            for run_id, config_json, node in runs:
                if str(node).split("/", 1)[0] != host:
                    continue
                layout = _run_layout(config_json, wanted)
                if layout is not None:
                    by_layout.setdefault(layout, []).append(run_id)
            out: dict[Layout, Rate] = {}
            for layout, run_ids in by_layout.items():
                per_run: dict[int, list[float]] = {}
                for run_id, rate in s.execute(
                    select(TrainMetric.run_id, TrainMetric.steps_per_s).where(
                        TrainMetric.run_id.in_(run_ids[:200]),
                        TrainMetric.iteration > 1,
                        TrainMetric.steps_per_s.is_not(None),
                    )
                ):
                    if rate and rate > 0:
                        per_run.setdefault(run_id, []).append(float(rate))
                medians = [statistics.median(v) for v in per_run.values() if v]
                if medians:
                    samples = sum(len(v) for v in per_run.values())
                    out[layout] = rate_from(
                        medians,
                        "recorded",
                        f"median of {len(medians)} finished run{'s' if len(medians) != 1 else ''} "
                        f"({samples:,} iterations) on {host}",
                    )
            return out
    except Exception:  # an old or foreign database: the estimate goes on without it
        return {}
    finally:
        db.dispose()


def _run_layout(config_json: str, wanted: Sequence[Layout]) -> Layout | None:
    """The one of `wanted` a recorded run's config has (its train CPUs are not recorded)."""
    try:
        layout = Layout.of_config(json.loads(config_json), train_cpus=0)
    except (ValueError, KeyError, TypeError):
        return None
    return next((w for w in wanted if w.same_run_layout(layout)), None)


# --- the rates a grid needs ---------------------------------------------------------------------------


def training_rates(
    configs: Mapping[Layout, Mapping[str, Any]], settings: Settings, cache: Cache
) -> dict[Layout, Rate]:
    """The training rate of each layout (`configs`: a run's config of each), refreshed from recorded
    runs, else cached, else calibrated now; the cache keeps what was found."""
    recorded = recorded_rates(settings, configs)
    out: dict[Layout, Rate] = {}
    for layout, config in configs.items():
        rate = recorded.get(layout)
        cached = cache.train_rate(layout)
        if rate is not None:
            rate = dataclasses.replace(rate, start_s=cached.start_s if cached else 0.0)
            cache.put_train(layout, rate)
        elif cached is not None:
            rate = cached
        else:
            samples, start_s = measure_training(config, layout.train_cpus)
            timed = f"{len(samples)} timed iteration{'s' if len(samples) != 1 else ''}"
            rate = rate_from(samples, "calibrated", f"{timed} of the training job here", start_s)
            cache.put_train(layout, rate)
        out[layout] = rate
    return out


def eval_key(env: str, episodes: int, snapshots: int) -> str:
    """The cache's key of an evaluation rate: 'hopper 8x32' (snapshots x seeds of a job)."""
    seeds, count = eval_streams(episodes, snapshots)
    return f"{env} {count}x{seeds}"


def evaluation_rates(envs: Iterable[str], episodes: int, batch: int, cache: Cache) -> dict[str, Rate]:
    """The evaluation rate of each env for jobs of `batch` snapshots x `episodes` seeds, cached, else
    calibrated."""
    out: dict[str, Rate] = {}
    for env in envs:
        key = eval_key(env, episodes, batch)
        rate = cache.eval_rate(key)
        if rate is None:
            samples, setup_s = measure_evaluation(env, episodes, batch)
            rate = rate_from(
                samples,
                "calibrated",
                f"the evaluation job here ({key.split(' ', 1)[1]} snapshots x seeds), on random policies "
                "(which reset more often than trained ones)",
                setup_s,
            )
            cache.put_eval(key, rate)
        out[env] = rate
    return out
