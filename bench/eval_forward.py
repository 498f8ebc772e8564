"""The evaluation job's forward pass against other batch-invariant forms of it: exact? faster?

    python bench/eval_forward.py                       # Hopper policies, 10 snapshots x 32 seeds
    python bench/eval_forward.py --snapshots 20 --json forward.json

An evaluation job computes the mean actions of S stacked snapshots for E streams each with
`StackedPolicies.mean_actions`: per linear layer an elementwise product [S, E, out, in] and a sum
over its last axis, so a stream's actions do not depend on the other streams in the batch (a BLAS
matmul may change its summation order with the batch's size). The alternatives, on the same
snapshots and observations:

- `outer`: the weights transposed, a product [S, E, in, out] summed over `in` (torch's outer
  reduction, vectorised across `out`);
- `per-snapshot`: the current product and sum, one snapshot at a time into a buffer of [E, out, in].

Each form is checked for batch invariance (every stream's actions computed alone equal the batch's,
`==`) and timed per step of all S x E streams, the forms alternating `--repeats` times in one process
on one thread (an evaluation job's). `mj_step_us` is Hopper's physics for one env step (frame skip 4)
on the same core, for the forward's share of a stream's step.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import machine, table, write_json


def stacked_policies(snapshots: int, seed: int) -> Any:
    import torch

    from workers.algos.networks import GaussianPolicy
    from workers.algos.normalizer import RunningMeanStd
    from workers.evaluate import StackedPolicies

    generator = torch.Generator().manual_seed(seed)
    policies = [(GaussianPolicy(11, 3, generator=generator), RunningMeanStd(11)) for _ in range(snapshots)]
    return StackedPolicies.stack(policies)


def outer_form(stacked: Any) -> Callable[[Any], Any]:
    """The forward with each product laid out [S, E, in, out] and summed over `in`."""
    import torch

    layers = [
        (layer[0].transpose(-1, -2).contiguous(), layer[1]) if isinstance(layer, tuple) else layer
        for layer in stacked.layers
    ]

    def forward(x: Any) -> Any:
        for layer in layers:
            if isinstance(layer, tuple):
                weight_t, bias = layer
                x = torch.mul(x.unsqueeze(-1), weight_t).sum(-2) + bias
            else:
                x = layer(x)
        return x

    return forward


def per_snapshot_form(stacked: Any) -> Callable[[Any], Any]:
    """The current product and sum, one snapshot at a time (a product buffer S times smaller)."""
    import torch

    def forward(x: Any) -> Any:
        for layer in stacked.layers:
            if isinstance(layer, tuple):
                weight, bias = layer
                out = torch.empty(*x.shape[:-1], weight.shape[-2])
                product = torch.empty(x.shape[1], weight.shape[-2], x.shape[-1])
                for s in range(x.shape[0]):
                    torch.mul(x[s].unsqueeze(-2), weight[s], out=product)
                    torch.sum(product, -1, out=out[s])
                x = out + bias
            else:
                x = layer(x)
        return x

    return forward


def batch_invariant(make_form: Callable[[Any], Callable[[Any], Any]], stacked: Any, x: Any) -> bool:
    """Every stream's actions computed alone (its snapshot stacked alone) equal the batch's."""

    full = make_form(stacked)(x)
    for s in range(x.shape[0]):
        single = _one_snapshot(stacked, s)
        form = make_form(single)
        for e in range(x.shape[1]):
            if not bool((form(x[s : s + 1, e : e + 1])[0, 0] == full[s, e]).all()):
                return False
    return True


def _one_snapshot(stacked: Any, s: int) -> Any:
    import dataclasses

    layers = tuple(
        (layer[0][s : s + 1], layer[1][s : s + 1]) if isinstance(layer, tuple) else layer
        for layer in stacked.layers
    )
    return dataclasses.replace(
        stacked,
        layers=layers,
        obs_mean=stacked.obs_mean[s : s + 1],
        obs_scale=stacked.obs_scale[s : s + 1],
        action_std=stacked.action_std[s : s + 1],
        _buffers={},
    )


def mj_step_us(steps: int) -> float:
    """Hopper's physics per env step (frame skip 4) on this thread, from its initial state."""
    import mujoco
    import numpy as np

    from workers.envs import make

    env = make("hopper").unwrapped
    model, data = env.model, mujoco.MjData(env.model)
    controls = np.random.default_rng(0).uniform(-1, 1, size=(steps, model.nu))
    started = time.perf_counter()
    for t in range(steps):
        data.ctrl[:] = controls[t]
        mujoco.mj_step(model, data, env.frame_skip)
        if data.qpos[1] < 0.7:  # fallen: start again, as an episode would
            mujoco.mj_resetData(model, data)
            data.qpos[:], data.qvel[:] = env.init_qpos, env.init_qvel
            mujoco.mj_forward(model, data)
    return (time.perf_counter() - started) / steps * 1e6


def main(argv: list[str] | None = None) -> int:
    import numpy as np
    import torch

    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--snapshots", type=int, default=10, help="snapshots in a job (the eval bench's 10)")
    parser.add_argument("--seeds", type=int, default=32, help="streams per snapshot")
    parser.add_argument("--steps", type=int, default=500, help="forward passes per measurement")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)

    stacked = stacked_policies(args.snapshots, seed=0)
    x = stacked.normalize(np.random.default_rng(1).normal(size=(args.snapshots, args.seeds, 11)) * 3)
    forms: dict[str, Callable[[Any], Callable[[Any], Any]]] = {
        "current": lambda st: st.mean_actions,
        "outer": outer_form,
        "per-snapshot": per_snapshot_form,
    }
    reference = stacked.mean_actions(x)
    exact = {name: batch_invariant(make, stacked, x) for name, make in forms.items()}
    largest = {name: float((make(stacked)(x) - reference).abs().max()) for name, make in forms.items()}

    streams = args.snapshots * args.seeds
    timings: dict[str, list[float]] = {name: [] for name in forms}
    for _ in range(args.repeats):
        for name, make in forms.items():
            forward = make(stacked)
            forward(x)
            started = time.perf_counter()
            for _ in range(args.steps):
                forward(x)
            timings[name].append((time.perf_counter() - started) / args.steps / streams * 1e6)
    physics = float(np.median([mj_step_us(2000) for _ in range(args.repeats)]))
    medians = {name: float(np.median(values)) for name, values in timings.items()}
    rows = [
        [
            name,
            exact[name],
            f"{largest[name]:.1e}",  # a rounding-level difference would print as 0.000
            medians[name],
            medians[name] / medians["current"],
            medians[name] / (medians[name] + physics),
        ]
        for name in forms
    ]
    print(
        table(
            [
                "form",
                "batch-invariant",
                "largest diff vs current",
                "µs per stream-step",
                "vs current",
                "share of a stream's step",
            ],
            rows,
        )
    )
    print(f"Hopper mj_step (frame skip 4): {physics:.1f} µs per env step")
    if args.json is not None:
        summary = {
            "exact": exact,
            "largest_difference": largest,
            "forward_us_per_stream_step": medians,
            "mj_step_us": physics,
            "snapshots": args.snapshots,
            "seeds": args.seeds,
        }
        write_json(args.json, {"meta": {**machine(), "argv": sys.argv[1:]}, "summary": summary})
    return 0


if __name__ == "__main__":
    sys.exit(main())
