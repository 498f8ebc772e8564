"""Training throughput against the physical limit and against Stable-Baselines3.

    python bench/train_throughput.py                  # the record: ~3-5 minutes on 2 cores
    python bench/train_throughput.py --env humanoid   # the same for Humanoid: ~10 minutes
    python bench/train_throughput.py --quick          # ~1 minute: checks the script, not for the record

Hopper (or Humanoid with `--env humanoid`), the thesis PPO config (16 envs, horizon 2048, batch 64
per env, 10 epochs, tanh 2x64, clip 0.2), all measured in one run on this machine:

  (a) limit      raw `mujoco.mj_step(nstep=frame_skip)` of the env's model with random controls, on
                 all cores (one process per core, the 16 envs split between them), and for Humanoid
                 the `mj_rnePostConstraint` its every step needs (its observation reads the contact
                 forces it computes); an env is reset where the task would terminate, so the states
                 are those of early training
  (b) sb3        Stable-Baselines3 PPO, same config, DummyVecEnv and SubprocVecEnv (the faster counts)
  (c) orch       `workers.train.Trainer` run directly, `--scheduler-runs` + 1 times
  (d) scheduler  the same job through `orch submit --wait` on a fresh local Ray, `--scheduler-runs`
                 times (default 2), each between two direct runs
  (e) compute    the compute-bound limit (`bench/compute_limit.py`): (a)'s stepping plus the matrix
                 products an iteration cannot skip (the rollout's policy means and critic values, the
                 update's forward and backward passes), each timed on its shapes on this machine right
                 after the direct runs; `fraction_of_compute_limit` compares (c) with it
  (f) replay     each rollout of (c) replayed open-loop right after its iteration: the same physics,
                 its clipped actions and seeded resets, raw `mj_step` (`bench/rollout_replay.py`),
                 a stepping limit of the job's own states instead of random controls from the
                 start; `fraction_of_compute_limit_replay` is (e) with it, `replay_exact` says the
                 replays ended in the rollouts' recorded states

Steps/s are env steps over whole iterations (rollout and update) after `--warmup` iterations, timed
over `--iterations`. For (d) the iteration boundaries are the moments the scheduler has written each
iteration's row (the bench polls the database read-only), so scheduler round trips count too.

A shared VM's speed drifts by ±10% within seconds, as much as the margins measured. So the limit is
measured in bursts of one rollout's worth of steps just before each timed iteration of (c) and after
the last (its processes wait, idle, in between), and `fraction_of_limit` compares (c) with the bursts
around them; `scheduler_overhead` compares the (d) runs with the (c) runs they alternate with.
The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import os
import sqlite3
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.burst_workers import BurstWorkers, env_shares
from bench.common import ROOT, machine, table, write_json

THESIS = dict(
    num_envs=16, horizon=2048, batch_size=64, epochs=10, clip=0.2, lr=3e-4, gamma=0.99, lam=0.95,
    tanh_kernel="torch",
)  # fmt: skip
TARGETS = {
    "ratio_vs_sb3": 3.0,
    "fraction_of_limit": 0.85,
    "fraction_of_compute_limit": 0.90,
    "fraction_of_compute_limit_replay": 0.90,
    "scheduler_overhead": 0.10,
}


def usable_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


# --- (a) the physical limit ----------------------------------------------------------------------


def _limit_worker(env_name: str, num_envs: int, seed: int, barrier: Any, commands: Any, results: Any) -> None:
    """Step `num_envs` physics states of `env_name` for as many steps as each command says, until None."""
    import mujoco
    import numpy as np

    from workers.envs import make

    env = make(env_name).unwrapped
    model, frame_skip = env.model, env.frame_skip
    low, high = env.action_space.low, env.action_space.high
    datas = [mujoco.MjData(model) for _ in range(num_envs)]
    ctrls, qposs = [d.ctrl for d in datas], [d.qpos for d in datas]
    rng = np.random.default_rng(seed)
    step, reset, forward = mujoco.mj_step, mujoco.mj_resetData, mujoco.mj_forward
    post_step = env_name == "humanoid"  # decided once: the loop below is what the limit measures
    rne = mujoco.mj_rnePostConstraint
    if env_name == "hopper":
        z_min = env._healthy_z_range[0]
        angle_min, angle_max = env._healthy_angle_range

        def healthy(q: Any) -> bool:
            return q[1] > z_min and angle_min < q[2] < angle_max
    else:  # humanoid
        z_min, z_max = env._healthy_z_range

        def healthy(q: Any) -> bool:
            return z_min < q[2] < z_max

    for d in datas:
        forward(model, d)
    while (steps := commands.get()) is not None:
        controls = rng.uniform(low, high, size=(steps, num_envs, model.nu))
        barrier.wait()
        started, cpu_started = time.perf_counter(), time.process_time()
        for t in range(steps):
            row = controls[t]
            for k in range(num_envs):
                d = datas[k]
                ctrls[k][:] = row[k]
                step(model, d, frame_skip)
                if post_step:
                    rne(model, d)
                if not healthy(qposs[k]):
                    reset(model, d)
                    forward(model, d)
        results.put((steps * num_envs, started, time.perf_counter(), time.process_time() - cpu_started))


class LimitWorkers(BurstWorkers):
    """Raw stepping of `num_envs` envs split over `processes` processes, in bursts on command
    (`bench.burst_workers`); `total()` sums every burst so far."""

    kind = "limit"

    def __init__(self, env_name: str, num_envs: int, processes: int) -> None:
        super().__init__()
        barrier = self._ctx.Barrier(processes)
        shares = env_shares(num_envs, processes)
        self._start(_limit_worker, [(env_name, len(share), i, barrier) for i, share in enumerate(shares)])
        try:
            self.burst(64, record=False)  # imports, model compilation, first steps: not measured
        except BaseException:
            self.close()
            raise

    def burst(self, steps_per_env: int, record: bool = True) -> dict[str, Any]:
        """Every process steps its envs `steps_per_env` times, all started together."""
        return self._burst([steps_per_env] * self.processes, record)[0]


# --- (c) orch directly, with a profile ---------------------------------------------------------------


@contextlib.contextmanager
def _timed(module: Any, name: str, totals: dict[str, float]) -> Iterator[None]:
    """Replace `module.name` by a wrapper adding its run time to `totals[name]`."""
    original = getattr(module, name)

    def wrapper(*args: Any, **kwargs: Any) -> Any:
        started = time.perf_counter()
        try:
            return original(*args, **kwargs)
        finally:
            totals[name] = totals.get(name, 0.0) + time.perf_counter() - started

    setattr(module, name, wrapper)
    try:
        yield
    finally:
        setattr(module, name, original)


def bench_config(env_name: str, iterations: int, **overrides: Any) -> Any:
    """The training benches' `TrainConfig`: THESIS on `env_name` for `iterations` iterations."""
    from workers.config import TrainConfig

    params = {**THESIS, **overrides}
    per_iteration = params["num_envs"] * params["horizon"]
    return TrainConfig(
        source=env_name, seed=0, total_timesteps=iterations * per_iteration, snapshot_every=10_000, **params
    )


def children_cpu(vec_env: Any) -> float:
    """CPU seconds the VecEnv's env processes have used so far (Linux /proc)."""
    total = 0.0
    ticks = os.sysconf("SC_CLK_TCK")
    for pid in vec_env.env_pids:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        total += (int(fields[11]) + int(fields[12])) / ticks  # utime, stime
    return total


def measure_orch(
    env_name: str,
    iterations: int,
    warmup: int,
    horizon: int,
    between: Callable[[], object] | None = None,
    replay: Any = None,
) -> dict[str, Any]:
    """The Trainer's timed iterations; `between()` runs before each and after the last, untimed;
    `replay` (`bench.rollout_replay.ReplayWorkers`, seeded as the job) replays each iteration's
    rollout right after it, recording the timed ones."""
    import workers.algos.ppo as ppo
    from bench.rollout_replay import recording
    from workers.train import Trainer

    config = bench_config(env_name, warmup + iterations, horizon=horizon)
    totals: dict[str, float] = {}
    rows: list[dict[str, float]] = []
    with (
        tempfile.TemporaryDirectory(prefix="orch-bench-") as tmp,
        Trainer(config, f"file://{tmp}") as trainer,
    ):
        vec_env = trainer.algorithm.vec_env
        rollouts: list[Any] = []
        instruments = contextlib.ExitStack()
        if replay is not None:
            replay.restart()
            instruments.enter_context(recording(vec_env, rollouts))

        # collect's own time and its env command's: what collect adds is copying the rollout out
        collect_totals: dict[str, float] = {}
        instruments.enter_context(_timed(vec_env, "collect", collect_totals))
        instruments.enter_context(_timed(vec_env._runner, "run", collect_totals))

        def replay_last(record: bool) -> None:
            if replay is not None:
                replay.replay(rollouts.pop(), record=record)

        for _ in range(warmup):
            trainer.run_iterations(1)
            replay_last(record=False)
        collect_totals.clear()
        processes: list[dict[str, float]] = [{} for _ in range(vec_env.processes)]
        wall = cpu = 0.0
        with contextlib.ExitStack() as stack:
            for name in ("ppo_update", "compute_gae", "make_ppo_batch"):
                stack.enter_context(_timed(ppo, name, totals))
            for _ in range(iterations):
                if between is not None:
                    between()
                started, cpu_started = time.perf_counter(), time.process_time()
                children_cpu_started = children_cpu(vec_env)
                (result,) = trainer.run_iterations(1)
                it_wall = time.perf_counter() - started
                wall += it_wall
                cpu += time.process_time() - cpu_started + children_cpu(vec_env) - children_cpu_started
                rows.append({**result.metrics, "wall_s": it_wall})
                for sums, part in zip(processes, vec_env.collect_profile(), strict=True):
                    for key, value in part.items():
                        sums[key] = sums.get(key, 0.0) + value / iterations
                replay_last(record=True)
            if between is not None:
                between()
        instruments.close()
        env_processes, fast = vec_env.processes, vec_env.fast
        policy = trainer.algorithm.policy
        network = {"obs_dim": policy.obs_dim, "act_dim": policy.act_dim, "hidden": list(policy.hidden)}
    steps = iterations * config.iteration_timesteps
    n = float(iterations)
    rollout = sum(r["rollout_s"] for r in rows) / n
    update_total = sum(r["update_s"] for r in rows) / n
    busiest = max(processes, key=lambda p: sum(p.values()))
    profile = {
        "iteration_s": wall / n,
        "rollout_s": rollout,
        "env_step_s": busiest["stepping_s"],
        "sampling_s": busiest["sampling_s"],
        "storing_s": busiest["storing_s"],
        "rollout_other_s": rollout - sum(busiest.values()),
        "waiting_s": collect_totals.get("run", 0.0) / n - sum(busiest.values()),
        "copies_s": (collect_totals.get("collect", 0.0) - collect_totals.get("run", 0.0)) / n,
        "after_collect_s": rollout - collect_totals.get("collect", 0.0) / n,
        "env_processes": processes,
        "update_s": update_total,
        "sgd_s": totals.get("ppo_update", 0.0) / n,
        "gae_s": totals.get("compute_gae", 0.0) / n,
        "batch_s": totals.get("make_ppo_batch", 0.0) / n,
        "other_update_s": update_total
        - sum(totals.get(k, 0.0) for k in ("ppo_update", "compute_gae", "make_ppo_batch")) / n,
        "outside_iterate_s": wall / n - rollout - update_total,
    }
    return {
        "steps_per_s": steps / wall,
        "steps": steps,
        "steps_per_iteration": config.iteration_timesteps,
        "wall_s": wall,
        "cpu_s": cpu,
        "processes": env_processes,
        "fast_path": fast,
        "network": network,
        "profile": profile,
    }


def measure_compute_floor(orch: dict[str, Any], horizon: int, minibatch: int) -> dict[str, Any]:
    """The matrix products one iteration of the measured job cannot skip (`bench.compute_limit`),
    each timed on this machine now: seconds per iteration by part, and their floating-point work."""
    from bench import compute_limit as cl

    net = orch["network"]
    products = cl.iteration_products(
        obs_dim=net["obs_dim"],
        act_dim=net["act_dim"],
        hidden=net["hidden"],
        num_envs=THESIS["num_envs"],
        horizon=horizon,
        minibatch=minibatch,
        epochs=THESIS["epochs"],
        processes=orch["processes"],
    )
    timed = cl.measure(products, threads=usable_cpus())
    parts = cl.floor_seconds(products, timed)
    return {
        "matmul_s": sum(parts.values()),
        "parts_s": parts,
        "gflop": cl.flops(products) / 1e9,
        "shapes": len(timed),
    }


# --- (b) Stable-Baselines3 ---------------------------------------------------------------------------


def measure_sb3(env_name: str, kind: str, iterations: int, warmup: int, horizon: int) -> dict[str, Any]:
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecNormalize

    from workers.envs import make

    torch.set_num_threads(1)  # as orch's Trainer; more threads only oversubscribe 2 cores
    n = THESIS["num_envs"]
    vec_cls = DummyVecEnv if kind == "dummy" else SubprocVecEnv
    venv = VecNormalize(
        vec_cls([functools.partial(make, env_name)] * n), norm_obs=True, norm_reward=False, clip_obs=5.0
    )
    model = PPO(
        "MlpPolicy",
        venv,
        learning_rate=THESIS["lr"],
        n_steps=horizon,
        batch_size=THESIS["batch_size"] * n,
        n_epochs=THESIS["epochs"],
        gamma=THESIS["gamma"],
        gae_lambda=THESIS["lam"],
        clip_range=THESIS["clip"],
        ent_coef=0.0,
        policy_kwargs=dict(net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=torch.nn.Tanh),
        device="cpu",
        seed=0,
        verbose=0,
    )
    marks: list[tuple[str, float]] = []
    cpu_marks: list[float] = []

    class Marks(BaseCallback):
        def _on_step(self) -> bool:
            return True

        def _on_rollout_start(self) -> None:
            marks.append(("start", time.perf_counter()))
            cpu_marks.append(time.process_time())

        def _on_rollout_end(self) -> None:
            marks.append(("end", time.perf_counter()))

    per_iteration = n * horizon
    model.learn(total_timesteps=(warmup + iterations) * per_iteration, callback=Marks())
    finished, cpu_finished = time.perf_counter(), time.process_time()
    venv.close()
    starts = [t for k, t in marks if k == "start"]
    ends = [t for k, t in marks if k == "end"]
    wall = finished - starts[warmup]
    rollout = sum(e - s for s, e in zip(starts[warmup:], ends[warmup:], strict=True)) / iterations
    steps = iterations * per_iteration
    return {
        "steps_per_s": steps / wall,
        "steps": steps,
        "wall_s": wall,
        # SubprocVecEnv steps in child processes, whose CPU time this process does not see
        "cpu_s": cpu_finished - cpu_marks[warmup] if kind == "dummy" else None,
        "profile": {
            "iteration_s": wall / iterations,
            "rollout_s": rollout,
            "update_s": wall / iterations - rollout,
        },
    }


# --- (d) through the scheduler -----------------------------------------------------------------------


GRID = """\
name: bench-throughput
source: {env}
train:
  algorithm: ppo
  seed: 0
  clip: {clip}
  lr: {lr}
  num_envs: {num_envs}
  horizon: {horizon}
  batch_size: {batch_size}
  epochs: {epochs}
  gamma: {gamma}
  lam: {lam}
  tanh_kernel: {tanh_kernel}
  total_timesteps: {total}
  snapshot_every: 10000
evaluate:
  episodes: 1
  steps_per_seed: 10
  targets: [{env}]
"""


def measure_scheduler(
    env_name: str, iterations: int, warmup: int, horizon: int, niceness: int | None, train_cpus: int
) -> dict[str, Any]:
    params = {**THESIS, "horizon": horizon}
    per_iteration = params["num_envs"] * horizon
    total = (warmup + iterations) * per_iteration
    with tempfile.TemporaryDirectory(prefix="orch-bench-sched-") as tmp:
        grid = Path(tmp) / "grid.yaml"
        grid.write_text(GRID.format(env=env_name, total=total, **params))
        db_path = Path(tmp) / "orch.db"
        env = {
            **os.environ,
            "ORCH_DB_URL": f"sqlite:///{db_path}",
            "ORCH_STORE_URL": f"file://{tmp}/store",
            "PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p),
        }
        env.pop("RAY_ADDRESS", None)
        if niceness is not None:  # Ray starts its workers at niceness 15 unless told otherwise
            env["RAY_worker_niceness"] = str(niceness)
        log = Path(tmp) / "submit.log"
        cmd = [
            sys.executable,
            "-c",
            "from orchestrator.cli import main; main()",
            "submit",
            str(grid),
            "--wait",
            "--train-cpus",  # the same threads as the direct run
            str(train_cpus),
        ]
        started = time.perf_counter()
        seen: dict[int, float] = {}
        with log.open("w") as out:
            proc = subprocess.Popen(cmd, env=env, stdout=out, stderr=subprocess.STDOUT, cwd=tmp)
            while proc.poll() is None:
                _poll_iterations(db_path, seen)
                # each poll opens the database: at 50 Hz that took ~3% of a core from the job measured
                time.sleep(0.1)
        _poll_iterations(db_path, seen)
        submit_wall = time.perf_counter() - started
        if proc.returncode != 0 or len(seen) < warmup + iterations:
            raise RuntimeError(f"orch submit failed (exit {proc.returncode}):\n{log.read_text()[-3000:]}")
        in_actor, in_actor_profile, run_wall = _run_rows(db_path, warmup, per_iteration)
    settled = _wait_for_ray_to_exit()
    wall = seen[warmup + iterations] - seen[warmup]
    steps = iterations * per_iteration
    return {
        "steps_per_s": steps / wall,
        "steps": steps,
        "wall_s": wall,
        "in_actor_steps_per_s": in_actor,
        "in_actor_profile": in_actor_profile,
        "run_wall_s": run_wall,
        "submit_wall_s": submit_wall,
        "ray_exit_wait_s": settled,
        "iteration_rows_s": {i: round(t - started, 3) for i, t in sorted(seen.items())},
    }


RAY_PROCESSES = ("raylet", "gcs_server", "default_worker.py", "ray::", "dashboard", "log_monitor")


def _wait_for_ray_to_exit(timeout: float = 90.0) -> float:
    """Wait until the local Ray that `orch submit` started has gone (its processes exit after the
    CLI does, and would otherwise eat into the limit measured next); returns the seconds waited."""
    started = time.perf_counter()
    while time.perf_counter() - started < timeout:
        if not any(name in cmdline for cmdline in _cmdlines() for name in RAY_PROCESSES):
            break
        time.sleep(0.5)
    time.sleep(1.0)
    return time.perf_counter() - started


def _cmdlines() -> list[str]:
    lines = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                lines.append((entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace"))
            except OSError:  # exited meanwhile
                pass
    return lines


def _poll_iterations(db_path: Path, seen: dict[int, float]) -> None:
    if not db_path.exists():
        return
    now = time.perf_counter()
    try:
        with contextlib.closing(sqlite3.connect(f"file:{db_path}?mode=ro", uri=True, timeout=0.1)) as db:
            for (iteration,) in db.execute("SELECT iteration FROM train_metrics"):
                seen.setdefault(int(iteration), now)
    except sqlite3.Error:  # not created yet, or busy: try again next poll
        pass


def _run_rows(db_path: Path, warmup: int, per_iteration: int) -> tuple[float, dict[str, float], float | None]:
    """(steps/s measured inside the actor over the timed iterations, the mean of its rollout_s and
    update_s there, the run's started→finished wall)."""
    from datetime import datetime

    with contextlib.closing(sqlite3.connect(f"file:{db_path}?mode=ro", uri=True)) as db:
        rows = db.execute(
            "SELECT steps_per_s, extra_json FROM train_metrics WHERE iteration > ?", (warmup,)
        ).fetchall()
        times = db.execute("SELECT started_at, finished_at FROM runs").fetchone()
    in_actor = len(rows) * per_iteration / sum(per_iteration / r for r, _ in rows)
    extras = [json.loads(e or "{}") for _, e in rows]
    profile = {k: sum(e.get(k, 0.0) for e in extras) / len(extras) for k in ("rollout_s", "update_s")}
    run_wall = None
    if times and times[0] and times[1]:
        run_wall = (datetime.fromisoformat(times[1]) - datetime.fromisoformat(times[0])).total_seconds()
    return in_actor, profile, run_wall


# --- memory ------------------------------------------------------------------------------------------


def _memory_child(env_name: str, horizon: int) -> None:
    import resource

    from workers.train import Trainer

    config = bench_config(env_name, 1, horizon=horizon)
    with tempfile.TemporaryDirectory(prefix="orch-bench-mem-") as tmp, Trainer(config, f"file://{tmp}") as t:
        started = time.perf_counter()
        t.run_iterations(1)
        wall = time.perf_counter() - started
        processes = t.algorithm.vec_env.processes
        children = [_peak_rss_mib(pid) for pid in t.algorithm.vec_env.env_pids]
    peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(
        json.dumps(
            {
                "env": env_name,
                "peak_rss_mib": peak_kib / 1024,
                "env_process_peak_rss_mib": children,
                "iteration_s": wall,
                "processes": processes,
            }
        )
    )


def _peak_rss_mib(pid: int) -> float:
    """VmHWM of a live process: its peak resident set (pages it shares with others count in full)."""
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def measure_memory(env_name: str, horizon: int) -> dict[str, Any]:
    """Peak RSS of the process running one iteration of a 16-env job, and of its env processes."""
    cmd = [
        sys.executable,
        str(Path(__file__).resolve()),
        "--memory-child",
        env_name,
        "--horizon",
        str(horizon),
        "--tanh-kernel",
        THESIS["tanh_kernel"],
    ]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, cwd=ROOT).stdout
    return json.loads(out.strip().splitlines()[-1])


# --- main --------------------------------------------------------------------------------------------


def _run(label: str, fn: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    print(f"[{time.strftime('%H:%M:%S')}] {label} ...", flush=True)
    result = fn()
    print(f"[{time.strftime('%H:%M:%S')}] {label}: {result['steps_per_s']:,.0f} steps/s", flush=True)
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--quick", action="store_true", help="horizon 512, 2 timed iterations, no SubprocVecEnv"
    )
    parser.add_argument("--env", choices=["hopper", "humanoid"], default="hopper", help="the env trained")
    parser.add_argument("--iterations", type=int, default=5, help="timed iterations per measurement")
    parser.add_argument("--warmup", type=int, default=1, help="untimed iterations before them")
    parser.add_argument("--horizon", type=int, default=THESIS["horizon"])
    parser.add_argument("--processes", type=int, default=usable_cpus(), help="processes of the limit")
    parser.add_argument("--skip", nargs="*", default=[], choices=["sb3", "subproc", "scheduler", "memory"])
    parser.add_argument(
        "--ray-worker-niceness",
        type=int,
        default=None,
        help="RAY_worker_niceness for (d); default: what `orch submit` sets (0)",
    )
    parser.add_argument(
        "--scheduler-runs",
        type=int,
        default=2,
        help="scheduler runs, each between two direct runs (direct runs: one more)",
    )
    parser.add_argument(
        "--tanh-kernel",
        choices=["torch", "numpy"],
        default="torch",
        help="orch's `tanh_kernel` (the direct and the scheduler's runs)",
    )
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    parser.add_argument("--memory-child", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    THESIS["tanh_kernel"] = args.tanh_kernel
    if args.memory_child:
        _memory_child(args.memory_child, args.horizon)
        return 0
    if args.quick:
        args.horizon, args.iterations = 512, 2
        args.skip = sorted({*args.skip, "subproc", "memory"})
    its, warm, horizon, env_name = args.iterations, args.warmup, args.horizon, args.env
    meta = {
        **machine(),
        "argv": sys.argv[1:],
        "quick": args.quick,
        "env": env_name,
        "config": {**THESIS, "horizon": horizon},
    }
    print(f"{meta['date']}  {meta['cpus']} CPUs ({meta['cpu']}), load {meta['loadavg_at_start']}", flush=True)

    results: dict[str, dict[str, Any]] = {}
    scheduler_runs = 0 if "scheduler" in args.skip else args.scheduler_runs
    from bench.rollout_replay import ReplayWorkers

    with (
        LimitWorkers(env_name, THESIS["num_envs"], args.processes) as limit,
        ReplayWorkers(env_name, THESIS["num_envs"], args.processes, seed=0) as replay,
    ):
        # Direct runs and scheduler runs alternate, direct first and last; the limit is measured in
        # bursts of one rollout's steps before each timed iteration of a direct run and after its last.
        def limit_burst() -> None:
            limit.burst(horizon)

        for k in range(1, scheduler_runs + 2):
            first, first_replay = len(limit.bursts), len(replay.bursts)
            results[f"orch_{k}"] = _run(
                f"orch direct ({k}), limit between iterations",
                lambda: measure_orch(env_name, its, warm, horizon, limit_burst, replay),
            )
            results[f"limit_{k}"] = limit.total(limit.bursts[first:])
            results[f"replay_{k}"] = replay.total(replay.bursts[first_replay:])
            if k <= scheduler_runs:
                results[f"scheduler_{k}"] = _run(
                    f"orch submit --wait ({k})",
                    lambda: measure_scheduler(
                        env_name,
                        its,
                        warm,
                        horizon,
                        args.ray_worker_niceness,
                        results["orch_1"]["processes"],
                    ),
                )
    print(f"[{time.strftime('%H:%M:%S')}] the compute floor: the iteration's matrix products ...", flush=True)
    floor = measure_compute_floor(results["orch_1"], horizon, THESIS["num_envs"] * THESIS["batch_size"])
    if "sb3" not in args.skip:
        results["sb3_dummy"] = _run(
            "sb3 DummyVecEnv", lambda: measure_sb3(env_name, "dummy", its, warm, horizon)
        )
        if "subproc" not in args.skip:
            results["sb3_subproc"] = _run(
                "sb3 SubprocVecEnv", lambda: measure_sb3(env_name, "subproc", its, warm, horizon)
            )
    memory = []
    if "memory" not in args.skip:
        for memory_env in ("hopper", "humanoid"):
            print(f"[{time.strftime('%H:%M:%S')}] memory of a 16-env {memory_env} job ...", flush=True)
            memory.append(measure_memory(memory_env, horizon))

    summary = _summary(results, memory, meta, floor)
    _print_report(results, memory, summary)
    if args.json is not None:
        write_json(args.json, {"meta": meta, "results": results, "memory": memory, "summary": summary})
    print(json.dumps(summary, sort_keys=True))
    return 0


def _summary(
    results: dict[str, dict[str, Any]],
    memory: list[dict[str, Any]],
    meta: dict[str, Any],
    floor: dict[str, Any],
) -> dict[str, Any]:
    limit = _combined(results, *_runs(results, "limit"))
    orch = _combined(results, *_runs(results, "orch"))
    sb3 = max((results[k]["steps_per_s"] for k in ("sb3_dummy", "sb3_subproc") if k in results), default=None)
    schedulers = _runs(results, "scheduler")
    via = _combined(results, *schedulers) if schedulers else None
    profile = results["orch_1"]["profile"]
    # Were the rollout at the limit, the time spent not stepping would still cap the fraction at this.
    rollout_at_limit = results["orch_1"]["steps_per_iteration"] / limit
    not_stepping = profile["iteration_s"] - profile["rollout_s"]
    from bench.compute_limit import compute_limit

    per_iteration = results["orch_1"]["steps_per_iteration"]
    compute = compute_limit(per_iteration, limit, floor["matmul_s"])
    replayed = _combined(results, *_runs(results, "replay"))
    compute_replay = compute_limit(per_iteration, replayed, floor["matmul_s"])
    summary = {
        "limit_steps_per_s": limit,
        "compute_limit_steps_per_s": compute,
        "fraction_of_compute_limit": orch / compute,
        "replay_limit_steps_per_s": replayed,
        "replay_exact": all(results[k]["exact"] for k in _runs(results, "replay")),
        "compute_limit_replay_steps_per_s": compute_replay,
        "fraction_of_compute_limit_replay": orch / compute_replay,
        "compute_floor_matmul_s": floor["matmul_s"],
        "compute_floor_parts_s": floor["parts_s"],
        "compute_floor_gflop": floor["gflop"],
        "sb3_steps_per_s": sb3,
        "orch_steps_per_s": orch,
        "orch_via_scheduler_steps_per_s": via,
        "ratio_vs_sb3": orch / sb3 if sb3 else None,
        "fraction_of_limit": orch / limit,
        "scheduler_overhead": 1.0 - via / orch if via else None,
        "fraction_bound_by_update": rollout_at_limit / (rollout_at_limit + not_stepping),
        "rollout_fraction_of_limit": rollout_at_limit / profile["rollout_s"],
        # per CPU-second: steadier than wall time on a busy machine (diagnostic, not the targets)
        "limit_steps_per_cpu_s": _per_cpu(results, *_runs(results, "limit")),
        "orch_steps_per_cpu_s": _per_cpu(results, *_runs(results, "orch")),
        "sb3_dummy_steps_per_cpu_s": _per_cpu(results, "sb3_dummy"),
        "quick": meta["quick"],
        "env": meta["env"],
        "date": meta["date"],
        "loadavg_at_start": meta["loadavg_at_start"],
    }
    for m in memory:
        summary[f"peak_rss_mib_{m['env']}"] = m["peak_rss_mib"]
    return summary


def _runs(results: dict[str, dict[str, Any]], kind: str) -> list[str]:
    """The keys of the runs of one kind ("orch_1", "orch_2", ...), in order."""
    return [k for k in results if k.rpartition("_")[0] == kind and k.rpartition("_")[2].isdigit()]


def _combined(results: dict[str, dict[str, Any]], *keys: str) -> float:
    """Steps/s over the measurements `keys` together: their steps over their timed seconds."""
    parts = [results[k] for k in keys]
    return sum(r["steps"] for r in parts) / sum(r["wall_s"] for r in parts)


def _per_cpu(results: dict[str, dict[str, Any]], *keys: str) -> float | None:
    parts = [results[k] for k in keys if k in results and results[k].get("cpu_s")]
    return sum(r["steps"] for r in parts) / sum(r["cpu_s"] for r in parts) if parts else None


def _print_report(
    results: dict[str, dict[str, Any]], memory: list[dict[str, Any]], summary: dict[str, Any]
) -> None:
    names = {
        "limit": "limit: raw mj_step, all cores, between direct run {}'s iterations",
        "replay": "limit: direct run {}'s rollouts replayed (raw mj_step), all cores",
        "orch": "orch Trainer, direct run {}",
        "scheduler": "orch submit --wait (local Ray), run {}",
        "sb3": "SB3 PPO, {}VecEnv",
    }

    def name(key: str) -> str:
        kind, _, suffix = key.rpartition("_")
        return names[kind].format(suffix.capitalize())

    limit = summary["limit_steps_per_s"]
    rows = [
        [
            name(k),
            r["steps_per_s"],
            r["steps_per_s"] / limit,
            r["wall_s"],
            r["steps"] / r["cpu_s"] if r.get("cpu_s") else "-",
        ]
        for k, r in results.items()
    ]
    print()
    print(table(["measurement", "env steps/s", "of limit", "timed s", "steps/CPU-s"], rows))
    p = results["orch_1"]["profile"]
    print()
    print("orch, direct run 1, one iteration (mean of the timed ones):")
    prof_rows = [
        ["rollout", p["rollout_s"]],
        ["  env stepping: physics and env logic (busiest env process)", p["env_step_s"]],
        ["  policy inference, in the env processes (busiest)", p["sampling_s"]],
        ["  rollout storage, in the env processes (busiest)", p["storing_s"]],
        ["  waiting for the other processes, copies, critic values", p["rollout_other_s"]],
        ["    waiting for the slowest env process, and the commands", p["waiting_s"]],
        ["    copying the rollout out of shared memory", p["copies_s"]],
        ["    critic values, noise, actor parameters", p["after_collect_s"]],
        ["after the rollout (no stepping)", p["update_s"]],
        ["  PPO epochs (ppo_update)", p["sgd_s"]],
        ["  GAE", p["gae_s"]],
        ["  flatten + normalise + log-probs (make_ppo_batch)", p["batch_s"]],
        ["  values, normaliser update", p["other_update_s"]],
        ["outside iterate (snapshot, Trainer)", p["outside_iterate_s"]],
        ["iteration", p["iteration_s"]],
    ]
    print(table(["part", "seconds"], [[a, f"{b:.3f}"] for a, b in prof_rows]))
    parts = ", ".join(f"{k} {v:.3f} s" for k, v in summary["compute_floor_parts_s"].items())
    print(
        f"compute-bound limit: {summary['compute_limit_steps_per_s']:,.0f} steps/s (stepping at the limit "
        f"plus {summary['compute_floor_matmul_s']:.3f} s of matrix products an iteration: {parts}; "
        f"{summary['compute_floor_gflop']:.1f} GFLOP); "
        f"orch at {summary['fraction_of_compute_limit']:.1%} of it"
    )
    print(
        f"on its own rollouts' physics (replayed{'' if summary['replay_exact'] else ', NOT exactly'}): "
        f"{summary['replay_limit_steps_per_s']:,.0f} steps/s, compute-bound limit "
        f"{summary['compute_limit_replay_steps_per_s']:,.0f}; orch at "
        f"{summary['fraction_of_compute_limit_replay']:.1%} of it"
    )
    print(
        f"rollout at {summary['rollout_fraction_of_limit']:.0%} of the limit; with the rollout at the limit, "
        f"the time without stepping caps the fraction at {summary['fraction_bound_by_update']:.0%}"
    )
    for m in memory:
        children = ", ".join(f"{c:.0f}" for c in m["env_process_peak_rss_mib"]) or "none"
        print(
            f"peak RSS, 16-env {m['env']} job: {m['peak_rss_mib']:.0f} MiB; its env processes: {children} MiB"
            f" ({m['processes']} processes)"
        )
    print()
    checks = [
        f"{key} {summary[key]:.3f} (target {'<=' if key == 'scheduler_overhead' else '>='} {target})"
        for key, target in TARGETS.items()
        if summary.get(key) is not None
    ]
    print("; ".join(checks))
    if summary["quick"]:
        print("--quick: a check of the script, not figures for BENCHMARKS.md")


if __name__ == "__main__":
    sys.exit(main())
