"""Evaluation throughput against raw MuJoCo stepping on all cores (the targets are in BENCHMARKS.md).

    python bench/eval_throughput.py              # 20 Hopper snapshots x 32 seeds x 2048 steps (~4 min)
    python bench/eval_throughput.py --quick      # 256 steps per seed: about a minute
    python bench/eval_throughput.py --target "hopper?torso_mass=6" --procs 2

The limit: raw MuJoCo stepping of the very same physics, one process per core. Each process first
runs its share's evaluation once, untimed, recording every stream's clipped actions and episode
starts; the limit replays that record open-loop: `mj_step(model, data, frame_skip)` per env step, and
`mj_resetData` + set qpos/qvel + `mj_forward` per episode start, nothing else (`replay_exact` checks
it ends in the recorded states). Physics cost depends on the states visited (contacts), so this is the
limit of this workload; stepping on random controls is also reported (`random_controls_steps_per_s`).
The replay runs just before and just after the evaluation; the limit is their mean. `*_cpu_*`
figures divide steps by the processes' CPU time instead, which other load on the machine disturbs less.

The evaluation: what the scheduler does with one target's queue, one job per core. The snapshots are
dealt out round-robin, one share per process, and each process calls `workers.evaluate.evaluate` on its
share, from loading the snapshots to summarising the episodes. The time is from handing out the shares
to the last result; every env step counts (S x E x steps_per_seed), policy inference included. The
worker processes are started (and their imports done) before the clock starts, as Ray's are.

The snapshots are random policies (with a random normaliser) whose output layer is scaled up by a
factor drawn per snapshot: mean episode lengths from ~10 to ~150 steps, so many resets.

The compute-bound limit (`bench.compute_limit.evaluation_products`): each process's replay plus the
matrix products of its policies' forward passes (every stream, every step) at the fastest rate this
machine reaches on those shapes on one thread, NumPy's or torch's, either layout, timed after the
evaluation. `fraction_of_compute_limit` compares the evaluation with it (`_cpu`: per CPU second).
The evaluation ends when its slower job does, and the shares' physics differ (their snapshots'
episodes do), so `fraction_of_split_compute_limit` compares it with the time the slower share takes
at the limit (`process_floor_s`), beside each job's own (`process_eval_s`).

The last line printed is a JSON object: limit_steps_per_s, eval_steps_per_s, fraction_of_limit,
fraction_of_compute_limit, ...
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import multiprocessing
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import machine

OBS_DIM, ACT_DIM, HIDDEN = 11, 3, (64, 64)
"""the snapshots' policies: Hopper's"""


def write_snapshots(store_url: str, count: int, seed: int = 0) -> list[tuple[int, str]]:
    """`count` random Hopper policies in the store: (snapshot_id, uri)."""
    import torch

    from db.store import SnapshotStore
    from workers.algos.networks import GaussianPolicy
    from workers.algos.normalizer import RunningMeanStd
    from workers.snapshot import policy_state, write_snapshot

    store = SnapshotStore(store_url)
    rng = np.random.default_rng(seed)
    out = []
    for i in range(count):
        policy = GaussianPolicy(OBS_DIM, ACT_DIM, HIDDEN, generator=torch.Generator().manual_seed(seed + i))
        with torch.no_grad():
            policy.mean_net[-1].weight.mul_(float(10 ** rng.uniform(0.0, 2.0)))
        rms = RunningMeanStd(OBS_DIM)
        rms.update(rng.normal(scale=0.5, size=(64, OBS_DIM)))
        out.append((i + 1, write_snapshot(store, *policy_state(policy, rms)).uri))
    return out


def random_stepping(target: str, seconds: float, seed: int) -> tuple[int, float, float]:
    """(env steps, wall s, cpu s) of raw `mj_step` on uniformly random controls, in this process."""
    import mujoco

    from workers.envs import make

    hopper = make(target).unwrapped
    model, frame_skip = hopper.model, hopper.frame_skip
    datas = [mujoco.MjData(model) for _ in range(32)]
    for data in datas:
        mujoco.mj_forward(model, data)
    controls = np.random.default_rng(seed).uniform(-1.0, 1.0, size=(4096, model.nu))
    lengths = [0] * len(datas)
    steps, start, cpu = 0, time.perf_counter(), time.process_time()
    deadline = start + seconds
    while time.perf_counter() < deadline:
        for _ in range(16):
            for j, data in enumerate(datas):
                data.ctrl[:] = controls[(steps + j) % 4096]
                mujoco.mj_step(model, data, frame_skip)
                lengths[j] += 1
                qpos = data.qpos
                if not (qpos[1] > 0.7 and -0.2 < qpos[2] < 0.2) or lengths[j] >= 1000:
                    mujoco.mj_resetData(model, data)
                    mujoco.mj_forward(model, data)
                    lengths[j] = 0
            steps += len(datas)
    return steps, time.perf_counter() - start, time.process_time() - cpu


@dataclass
class Trace:
    """What the physics of an evaluation did: every stream's controls and episode starts."""

    controls: np.ndarray
    """[steps, N, nu] the clipped actions"""
    starts: dict[int, tuple[np.ndarray, np.ndarray]]
    """step index (-1 before the first) -> (streams [k], their qpos then qvel [k, nq + nv]) of the
    episodes started after it"""
    final_state: np.ndarray
    """[N, nq + nv] at the end, to check the replay"""


TRACE: dict[str, Trace] = {}
"""the trace of the share this worker process recorded"""


def record_share(store_url: str, share: list[tuple[int, str]], target: str, seeds: int, steps: int) -> None:
    """Run the share's evaluation once, recording its physics into TRACE (not timed)."""
    from db.store import SnapshotStore
    from workers.evaluate import FastStreams, StackedPolicies, make_streams, run_streams
    from workers.snapshot import load_policy

    class RecordingStreams(FastStreams):
        def start(self, t: int, streams: np.ndarray) -> None:
            if not len(streams):
                return
            # one array per step: thousands of tiny per-episode arrays fragmented the heap (GBs)
            states = np.empty((len(streams), self.batch.model.nq + self.batch.model.nv))
            for row, j in zip(states, streams, strict=True):
                data = self.batch.datas[j]
                row[: len(data.qpos)] = data.qpos
                row[len(data.qpos) :] = data.qvel
            self.starts[t] = (streams, states)

        def reset(self, seeds: Sequence[int]) -> None:
            super().reset(seeds)
            self.t, self.starts = -1, {}
            self.controls = np.zeros((steps, self.num, self.batch.model.nu))
            self.start(-1, np.arange(self.num))

        def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            self.t += 1
            self.controls[self.t] = actions
            rewards, ended = super().step(actions)
            self.start(self.t, np.flatnonzero(ended))
            return rewards, ended

    store = SnapshotStore(store_url)
    stacked = StackedPolicies.stack([load_policy(store, uri) for _, uri in share])
    probe = make_streams(target, 1)
    if not isinstance(probe, FastStreams) or probe.batch.spec.kind != "hopper":
        raise SystemExit(f"{target}: the bench replays Hopper physics only")
    streams = RecordingStreams(probe._env, probe.batch.spec, len(share) * seeds)
    run_streams(streams, stacked, seeds, steps)
    final = np.array([np.concatenate([d.qpos, d.qvel]) for d in streams.batch.datas])
    TRACE["share"] = Trace(streams.controls, streams.starts, final)


def replay_share(target: str) -> tuple[int, float, float, bool]:
    """(env steps, wall s, cpu s, exact) of raw `mj_step` replaying TRACE open-loop.

    exact: the replay ended in the recorded states (it stepped the very same physics).
    """
    import mujoco

    from workers.envs import make

    trace = TRACE["share"]
    hopper = make(target).unwrapped
    model, frame_skip = hopper.model, hopper.frame_skip
    steps, num = trace.controls.shape[:2]
    datas = [mujoco.MjData(model) for _ in range(num)]
    start, cpu = time.perf_counter(), time.process_time()
    for t in range(-1, steps):
        if t >= 0:
            controls = trace.controls[t]
            for j, data in enumerate(datas):
                data.ctrl[:] = controls[j]
                mujoco.mj_step(model, data, frame_skip)
        streams, states = trace.starts.get(t, ((), ()))
        for j, state in zip(streams, states, strict=True):
            data = datas[j]
            mujoco.mj_resetData(model, data)
            data.qpos[:] = state[: model.nq]
            data.qvel[:] = state[model.nq :]
            mujoco.mj_forward(model, data)
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    final = np.array([np.concatenate([d.qpos, d.qvel]) for d in datas])
    return steps * num, wall, cpu, bool(np.array_equal(final, trace.final_state))


def evaluate_share(
    store_url: str, share: list[tuple[int, str]], target: str, seeds: int, steps: int
) -> tuple[int, float, float]:
    """(env steps, wall s, cpu s) of one `evaluate` call."""
    from workers.evaluate import evaluate
    from workers.jobs import SnapshotToEvaluate

    start, cpu = time.perf_counter(), time.process_time()
    evaluate(store_url, [SnapshotToEvaluate(i, u) for i, u in share], target, seeds, steps)
    return len(share) * seeds * steps, time.perf_counter() - start, time.process_time() - cpu


def forward_floor_seconds(streams: int, steps: int) -> float:
    """Seconds of the matrix products that `streams` Hopper policy streams need over `steps` steps, each
    shape at the faster of NumPy and torch on one thread (`bench.compute_limit`)."""
    from bench import compute_limit as cl

    def products(library: str) -> list[cl.Product]:
        return cl.evaluation_products(
            obs_dim=OBS_DIM, act_dim=ACT_DIM, hidden=HIDDEN, streams=streams, steps=steps, library=library
        )

    numpy_times = cl.measure(products("numpy"), threads=1)
    torch_times = cl.measure(products("torch"), threads=1)
    return sum(
        p.count * min(numpy_times[(p.shape, "numpy")], torch_times[(p.shape, "torch")])
        for p in products("numpy")
    )


def warm_up() -> int:
    import workers.evaluate  # noqa: F401

    return os.getpid()


@dataclass(frozen=True)
class Rates:
    wall: float
    """steps/s: the sum over processes of their own steps / wall seconds"""
    cpu: float
    """steps per CPU second over all processes (insensitive to other load on the machine)"""


def in_parallel(pools: list[concurrent.futures.Executor], calls: list[tuple[Any, ...]]) -> list[Any]:
    futures = [pool.submit(*call) for pool, call in zip(pools, calls, strict=True)]
    return [f.result() for f in futures]


def rates(results: list[tuple[Any, ...]]) -> Rates:
    return Rates(
        wall=sum(r[0] / r[1] for r in results),
        cpu=sum(r[0] for r in results) / sum(r[2] for r in results),
    )


def main(argv: list[str] | None = None) -> dict[str, object]:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--target", default="hopper", help="a Hopper target env name")
    parser.add_argument("--snapshots", type=int, default=20)
    parser.add_argument("--seeds", type=int, default=32)
    parser.add_argument("--steps", type=int, help="steps per seed (default 2048, --quick 256)")
    parser.add_argument("--procs", type=int, default=os.cpu_count() or 1, help="default: all cores")
    parser.add_argument(
        "--random-seconds", type=float, help="random-controls stepping (default 10, --quick 3)"
    )
    parser.add_argument("--quick", action="store_true", help="256 steps per seed, 3 s of random controls")
    args = parser.parse_args(argv)
    args.steps = args.steps or (256 if args.quick else 2048)
    args.random_seconds = args.random_seconds or (3.0 if args.quick else 10.0)
    info = machine()
    procs = min(args.procs, args.snapshots)

    ctx = multiprocessing.get_context("spawn")
    # one single-process pool per share, so a share's trace stays in the process that replays it
    pools: list[concurrent.futures.Executor] = [
        concurrent.futures.ProcessPoolExecutor(1, mp_context=ctx) for _ in range(procs)
    ]
    try:
        with tempfile.TemporaryDirectory() as tmp:
            store_url = f"file://{tmp}/store"
            snapshots = write_snapshots(store_url, args.snapshots)
            shares = [snapshots[p::procs] for p in range(procs)]
            in_parallel(pools, [(warm_up,)] * procs)
            sizes = ", ".join(str(len(s)) for s in shares)
            print(f"{procs} processes, shares of {sizes} snapshots; recording the physics", flush=True)
            in_parallel(
                pools, [(record_share, store_url, s, args.target, args.seeds, args.steps) for s in shares]
            )
            replay = [(replay_share, args.target)] * procs
            before = in_parallel(pools, replay)
            print(f"limit (replay) before: {rates(before).wall:,.0f} steps/s", flush=True)
            start = time.perf_counter()
            evals = in_parallel(
                pools, [(evaluate_share, store_url, s, args.target, args.seeds, args.steps) for s in shares]
            )
            eval_seconds = time.perf_counter() - start
            after = in_parallel(pools, replay)
            print(f"limit (replay) after: {rates(after).wall:,.0f} steps/s", flush=True)
            random = rates(
                in_parallel(
                    pools, [(random_stepping, args.target, args.random_seconds, p) for p in range(procs)]
                )
            )
    finally:
        for pool in pools:
            pool.shutdown()
    floors = [forward_floor_seconds(len(share) * args.seeds, args.steps) for share in shares]

    eval_steps = args.snapshots * args.seeds * args.steps
    eval_rate = eval_steps / eval_seconds
    limit = (rates(before).wall + rates(after).wall) / 2
    limit_cpu, eval_cpu = rates(before + after).cpu, rates(evals).cpu
    # per process at the limit: its replay (the mean of before and after) plus its forward's products
    process_floor_s = [(b[1] + a[1]) / 2 + f for b, a, f in zip(before, after, floors, strict=True)]
    compute_limit = sum(b[0] / s for b, s in zip(before, process_floor_s, strict=True))
    # the same jobs at the limit finish when the slower one does: that split's own limit
    split_limit = eval_steps / max(process_floor_s)
    compute_limit_cpu = sum(b[0] for b in before) / (
        sum((b[2] + a[2]) / 2 for b, a in zip(before, after, strict=True)) + sum(floors)
    )
    jobs = ", ".join(f"{r[1]:.2f}" for r in evals)
    print(
        f"evaluation: {eval_steps:,} steps in {eval_seconds:.2f} s = {eval_rate:,.0f} steps/s "
        f"(jobs {jobs} s); "
        f"random controls: {random.wall:,.0f} steps/s",
        flush=True,
    )
    print(
        f"compute-bound limit: {compute_limit:,.0f} steps/s (the forward's products "
        f"{', '.join(f'{f:.3f}' for f in floors)} s a process); evaluation at "
        f"{eval_rate / compute_limit:.1%} of it, {eval_cpu / compute_limit_cpu:.1%} per CPU second",
        flush=True,
    )
    print(
        f"each process at the limit: {', '.join(f'{x:.2f}' for x in process_floor_s)} s against "
        f"{jobs} s evaluating; these shares' own limit (the slower one) {split_limit:,.0f} steps/s, "
        f"evaluation at {eval_rate / split_limit:.1%} of it",
        flush=True,
    )
    result = {
        **info,
        "bench": "eval_throughput",
        "target": args.target,
        "procs": procs,
        "snapshots": args.snapshots,
        "seeds": args.seeds,
        "steps_per_seed": args.steps,
        "eval_steps": eval_steps,
        "eval_seconds": round(eval_seconds, 3),
        "limit_before_steps_per_s": round(rates(before).wall),
        "limit_after_steps_per_s": round(rates(after).wall),
        "replay_exact": all(r[3] for r in before + after),
        "random_controls_steps_per_s": round(random.wall),
        "limit_cpu_steps_per_s": round(limit_cpu),
        "eval_cpu_steps_per_s": round(eval_cpu),
        "fraction_of_limit_cpu": round(eval_cpu / limit_cpu, 3),
        "loadavg_at_end": [round(x, 2) for x in os.getloadavg()],
        "limit_steps_per_s": round(limit),
        "eval_steps_per_s": round(eval_rate),
        "fraction_of_limit": round(eval_rate / limit, 3),
        "forward_products_s": [round(f, 4) for f in floors],
        "compute_limit_steps_per_s": round(compute_limit),
        "compute_limit_cpu_steps_per_s": round(compute_limit_cpu),
        "fraction_of_compute_limit_cpu": round(eval_cpu / compute_limit_cpu, 3),
        "fraction_of_compute_limit": round(eval_rate / compute_limit, 3),
        "process_floor_s": [round(x, 2) for x in process_floor_s],
        "process_eval_s": [round(r[1], 2) for r in evals],
        "split_compute_limit_steps_per_s": round(split_limit),
        "fraction_of_split_compute_limit": round(eval_rate / split_limit, 3),
    }
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
