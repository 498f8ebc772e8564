"""Speed of the PPO update: the autograd backend (the reference) against the manual (hand-written) one.

    python bench/update_speed.py              # ~15 s on 2 cores
    python bench/update_speed.py --repeats 3  # quicker
    python bench/update_speed.py --max-grad-norm 0.5  # each step's gradient clipped (both backends)

The thesis config on Hopper's shapes: GaussianPolicy(11, 3) and Critic(11), tanh 2x64, one Adam over
both as `PPO.__init__` builds it, a random batch of B = 32768 samples (actions drawn from the policy,
so ratios start at 1), 10 epochs of minibatch 1024 (320 steps), clip 0.2, entropy_coef 0, vf_coef 1,
and with `--max-grad-norm` each step's gradient clipped to that global norm (the `max_grad_norm` key).
Every variant runs on torch with one intra-op thread and starts from the same networks and Adam
state; the variants alternate within each repeat, and each figure is seconds per `ppo_update` call
(min and median over the repeats, after one warm-up call each).

  autograd      `ppo_update(backend="autograd")`: `update.autograd_epochs`, the reference
  fused         `ppo_update(backend="manual")` on one thread (ORCH_ENV_THREADS=1)
  fused_2thr    the same with the critic's steps on a helper thread: `ppo_update` with 2 CPUs
                (a clipped update keeps both on one thread, so with `--max-grad-norm` it equals fused)
  numpy_tanh, numpy_tanh_2thr
                fused and fused_2thr with `tanh_kernel: numpy` (the hidden layers' tanh by numpy's
                SIMD kernel instead of torch's)

(the variants keep the names of the figures recorded in BENCHMARKS.md)

The last line printed is one JSON object; `max_param_diff` is the largest absolute difference of any
parameter after one update from the same start, fused against autograd, and
`two_threads_bit_identical` whether fused_2thr gave the same parameters as fused to the bit (and
numpy_tanh_2thr as numpy_tanh); `numpy_tanh_max_param_diff` is numpy_tanh's difference from autograd.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import os
import statistics
import sys
import time
from pathlib import Path
from unittest import mock

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch

from bench.common import machine, table
from workers.algos import ppo
from workers.algos.common import make_adam
from workers.algos.networks import Critic, GaussianPolicy
from workers.algos.update import UpdateSettings
from workers.fastenv import THREADS_ENV_VAR

N, OBS, ACT, EPOCHS, MINIBATCH = 32768, 11, 3, 10, 1024
CLIP, ENTROPY_COEF, VF_COEF = 0.2, 0.0, 1.0


def setup(seed: int):
    g = torch.Generator().manual_seed(seed)
    policy, critic = GaussianPolicy(OBS, ACT, generator=g), Critic(OBS, generator=g)
    optimizer = make_adam([*policy.parameters(), *critic.parameters()], 3e-4)  # as training builds it
    obs = torch.randn(N, OBS, generator=g)
    with torch.no_grad():
        actions = policy.sample(obs, torch.randn(N, ACT, generator=g))
        logp_old = policy.log_prob(obs, actions)
    batch = ppo.PPOBatch(obs, actions, logp_old, torch.randn(N, generator=g), torch.randn(N, generator=g))
    return policy, critic, optimizer, batch


def run(variant: str, start, seed: int, settings: UpdateSettings) -> tuple[float, list[torch.Tensor]]:
    policy, critic, optimizer, batch = copy.deepcopy(start)
    generator = torch.Generator().manual_seed(seed)
    if variant.startswith("numpy_tanh"):
        settings = dataclasses.replace(settings, tanh_kernel="numpy")
    args = (policy, critic, optimizer, batch, settings)
    backend = "autograd" if variant == "autograd" else "manual"
    threads = "2" if variant.endswith("_2thr") else "1"
    with mock.patch.dict(os.environ, {THREADS_ENV_VAR: threads}):
        started = time.perf_counter()
        ppo.ppo_update(*args, generator=generator, backend=backend)
        elapsed = time.perf_counter() - started
    return elapsed, [p.detach().clone() for p in (*policy.parameters(), *critic.parameters())]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--max-grad-norm", type=float, default=None, help="clip each step's gradient")
    args = parser.parse_args()
    if args.max_grad_norm is not None and args.max_grad_norm <= 0:
        parser.error("--max-grad-norm must be positive")
    settings = UpdateSettings(CLIP, EPOCHS, MINIBATCH, ENTROPY_COEF, VF_COEF, args.max_grad_norm)
    torch.set_num_threads(1)
    start = setup(0)
    variants = ("autograd", "fused", "fused_2thr", "numpy_tanh", "numpy_tanh_2thr")
    for variant in variants:  # warm-up
        run(variant, start, 1, settings)
    times: dict[str, list[float]] = {v: [] for v in variants}
    for r in range(args.repeats):
        for variant in variants:
            times[variant].append(run(variant, start, 1 + r, settings)[0])
    _, reference = run("autograd", start, 1, settings)
    _, fused = run("fused", start, 1, settings)
    _, fused_2thr = run("fused_2thr", start, 1, settings)
    _, numpy_tanh = run("numpy_tanh", start, 1, settings)
    _, numpy_tanh_2thr = run("numpy_tanh_2thr", start, 1, settings)

    def max_diff_of(params: list[torch.Tensor]) -> float:
        return max(float((a - b).abs().max()) for a, b in zip(reference, params, strict=True))

    def equal(first: list[torch.Tensor], second: list[torch.Tensor]) -> bool:
        return all(torch.equal(a, b) for a, b in zip(first, second, strict=True))

    max_diff = max_diff_of(fused)
    bit_identical = equal(fused, fused_2thr) and equal(numpy_tanh, numpy_tanh_2thr)

    summary = {
        v: {"min_s": round(min(t), 4), "median_s": round(statistics.median(t), 4)} for v, t in times.items()
    }
    base = summary["autograd"]["median_s"]
    rows = [[v, s["min_s"], s["median_s"], f"{base / s['median_s']:.2f}x"] for v, s in summary.items()]
    print(table(["variant", "min s", "median s", "speed-up (median)"], rows))
    result = {
        "bench": "update_speed",
        "machine": machine(),
        "config": {
            "batch": N,
            "epochs": EPOCHS,
            "minibatch": MINIBATCH,
            "obs_dim": OBS,
            "act_dim": ACT,
            "hidden": [64, 64],
            "torch_threads": 1,
            "repeats": args.repeats,
            "max_grad_norm": args.max_grad_norm,
        },
        "seconds_per_update": summary,
        "speedup_vs_autograd": {v: round(base / summary[v]["median_s"], 2) for v in variants[1:]},
        "max_param_diff": max_diff,
        "numpy_tanh_max_param_diff": max_diff_of(numpy_tanh),
        "two_threads_bit_identical": bit_identical,
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
