"""Does this code train as another commit does? The same run, iteration by iteration, in both.

    python bench/agreement.py --against 5cafc90                 # thesis Hopper setting, 10 iterations
    python bench/agreement.py --against 5cafc90 --iterations 30 --json agreement.json
    python bench/agreement.py --against HEAD --config humanoid --iterations 2   # 16 Humanoid envs

The other commit is checked out in a temporary git worktree; each code trains the same PPO run (by default
Hopper in bench/learning.py's thesis setting: 1 env, horizon 2048, minibatch 512, 10 epochs, clip 0.3,
lr 3e-4, constant schedules; `--config` another of its settings; seed 0) in its own
process through `workers.train.Trainer` and saves its state tensors (policy, critic, normaliser, Adam)
after every iteration. Printed per iteration: the largest difference between the two over each group of
tensors, relative to the group's largest magnitude, and both codes' training returns.

Codes that compute the same algorithm differ after one iteration by float32 rounding (~1e-7); training
is chaotic, so such a difference grows iteration by iteration until the runs are different samples of
the same distribution of outcomes. A semantic change (another loss, normalisation, initialisation or
step order) shows as a difference far above rounding from the first iteration on.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import ROOT, commit_of, machine, table, worktree, write_json
from bench.learning import CONFIGS, source_of, train_params

TRAIN = """
import json, sys, tempfile
import numpy as np
from workers.train import TrainConfig, Trainer

out, iterations, source, params = sys.argv[1], int(sys.argv[2]), sys.argv[3], json.loads(sys.argv[4])
per_iteration = params["num_envs"] * params["horizon"]
config = TrainConfig(
    source=source, seed=0, total_timesteps=iterations * per_iteration, snapshot_every=10_000, **params
)
arrays, returns = {}, []
with tempfile.TemporaryDirectory() as tmp, Trainer(config, f"file://{tmp}") as trainer:
    for i in range(1, iterations + 1):
        (result,) = trainer.run_iterations(1)
        returns.append(float(result.metrics["train_return"]))
        tensors, _ = trainer.algorithm.state_tensors("protagonist")
        for name, value in tensors.items():
            if value.dtype.is_floating_point and not name.endswith(".step"):
                arrays[f"{i}/{name}"] = value.detach().double().numpy()
np.savez(out + ".npz", **arrays)
with open(out + ".json", "w") as f:
    json.dump(returns, f)
"""

GROUPS = {"policy": "policy.", "critic": "critic.", "normaliser": "obs_rms.", "adam": "optimizer."}


def train(root: Path, out: Path, iterations: int, config: str = "thesis") -> None:
    """bench/learning.py's `config`, trained by the code under `root`."""
    env = {**os.environ, "PYTHONPATH": str(root)}
    params = json.dumps(train_params(config))
    cmd = [sys.executable, "-c", TRAIN, str(out), str(iterations), source_of(config), params]
    subprocess.run(cmd, env=env, cwd=root, check=True)


def differences(ours: Any, theirs: Any, iteration: int) -> dict[str, float]:
    """Per tensor group: max |ours - theirs| / max |ours| over the group's tensors at `iteration`."""
    import numpy as np

    out = {}
    for group, prefix in GROUPS.items():
        names = [n for n in ours.files if n.startswith(f"{iteration}/{prefix}")]
        if not names or any(n not in theirs.files or ours[n].shape != theirs[n].shape for n in names):
            out[group] = float("nan")  # the codes store this group differently
            continue
        diff = max(float(np.abs(ours[n] - theirs[n]).max()) for n in names)
        scale = max(float(np.abs(ours[n]).max()) for n in names)
        out[group] = diff / scale if scale else diff
    return out


def main(argv: list[str] | None = None) -> int:
    import numpy as np

    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--against", required=True, help="the other commit (any git revision)")
    parser.add_argument("--iterations", type=int, default=10)
    parser.add_argument(
        "--config", default="thesis", choices=list(CONFIGS), help="one of bench/learning.py's settings"
    )
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    commit = commit_of(args.against)
    if commit is None:
        print(f"error: {args.against!r} is not a commit of this repository", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="orch-agreement-") as tmp:
        with worktree(commit, Path(tmp) / "other") as other:
            train(ROOT, Path(tmp) / "ours", args.iterations, args.config)
            train(other, Path(tmp) / "theirs", args.iterations, args.config)
        ours, theirs = np.load(Path(tmp) / "ours.npz"), np.load(Path(tmp) / "theirs.npz")
        our_returns = json.loads((Path(tmp) / "ours.json").read_text())
        their_returns = json.loads((Path(tmp) / "theirs.json").read_text())
        rows = []
        for i in range(1, args.iterations + 1):
            d = differences(ours, theirs, i)
            rows.append(
                {"iteration": i, **d, "train_return": our_returns[i - 1], "theirs": their_returns[i - 1]}
            )
    print(f"this tree against {commit[:12]}: largest difference relative to the largest magnitude")
    print(
        table(
            ["iteration", *GROUPS, "train return (this)", f"({commit[:7]})"],
            [
                [r["iteration"], *(f"{r[g]:.1e}" for g in GROUPS), r["train_return"], r["theirs"]]
                for r in rows
            ],
        )
    )
    if args.json is not None:
        meta = {**machine(), "argv": sys.argv[1:], "against": commit, "config": args.config}
        write_json(args.json, {"meta": meta, "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
