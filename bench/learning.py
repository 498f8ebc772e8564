"""Does orch's PPO learn? Hopper for 1M env steps, two seeds, two configurations (or Humanoid).

    python bench/learning.py                    # both configs, seeds 0 1, 1M steps (hours on 2 cores)
    python bench/learning.py --quick            # a minute: checks the script, not the learning
    python bench/learning.py --sb3              # also SB3 PPO on the same configs and seeds
    python bench/learning.py --configs humanoid --seeds 0 1 2 --timesteps 5000000 --sb3
    nohup python bench/learning.py --json /tmp/learning.json > /tmp/learning.log 2>&1 &

Each run is `workers.train.Trainer` directly (no Ray, no database). Every snapshot (~50k steps) is
evaluated with `workers.evaluate.evaluate` on the source env: deterministic policy, seeded streams
of `--eval-steps` steps. Printed per run as it goes: a curve line per snapshot. At the end: per
config, the mean over seeds of the last snapshot's return and of each seed's best snapshot, and the
best point of the seed-mean curve. The JSON file is rewritten after every finished run.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import contextlib
import dataclasses
import math
import multiprocessing
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import machine, table, write_json

CONFIGS: dict[str, dict[str, Any]] = {
    # OpenAI Baselines ppo1 `run_mujoco.py` defaults; schedule='linear' multiplies lr and clip by
    # 1 - t / T (TrainConfig's linear schedules do so per iteration).
    "ppo1": dict(
        num_envs=1,
        horizon=2048,
        batch_size=64,
        epochs=10,
        clip=0.2,
        lr=3e-4,
        lr_schedule="linear",
        clip_schedule="linear",
        gamma=0.99,
        lam=0.95,
    ),
    # The thesis's best Hopper PPO setting: eps 0.3, lr 3e-4, batch 512, constant schedules.
    "thesis": dict(
        num_envs=1,
        horizon=2048,
        batch_size=512,
        epochs=10,
        clip=0.3,
        lr=3e-4,
        lr_schedule="constant",
        clip_schedule="constant",
        gamma=0.99,
        lam=0.95,
    ),
    # The thesis's Hopper setting at its own scale: 16 envs x 2048 steps (the thesis's 16 processes),
    # minibatches of 512 per env (8,192 in all, ppo1's optim_batchsize per MPI process); `--set
    # minibatch_size=512` (with batch_size null) reads Table 5.1's 512 as the whole minibatch instead.
    "thesis16": dict(
        num_envs=16,
        horizon=2048,
        batch_size=512,
        epochs=10,
        clip=0.3,
        lr=3e-4,
        lr_schedule="constant",
        clip_schedule="constant",
        gamma=0.99,
        lam=0.95,
    ),
    # Humanoid with OpenAI Baselines' Humanoid PPO setting (eps 0.1, lr 3e-4) on the thesis's batch
    # layout: 16 envs x 2048 steps, minibatch 64 per env (1024), 10 epochs, constant schedules.
    "humanoid": dict(
        source="humanoid",
        num_envs=16,
        horizon=2048,
        batch_size=64,
        epochs=10,
        clip=0.1,
        lr=3e-4,
        lr_schedule="constant",
        clip_schedule="constant",
        gamma=0.99,
        lam=0.95,
    ),
}
TARGET_RETURN = 2000.0

# orch as it trains ("normc-init": ppo1's choices) or with some of SB3's, to measure how much of a gap
# to SB3 each explains. "orthogonal-init": the networks start as SB3's ActorCriticPolicy starts them;
# "minibatch-advantages": advantages standardised again per minibatch, as SB3's PPO does;
# "collection-normalizer": the update sees the observations normalised as they were when collected
# (`update_normalizer: collected`; SB3's VecNormalize stores them so, where ppo1 updates the
# normaliser first and normalises again).
VARIANTS: dict[str, frozenset[str]] = {
    "normc-init": frozenset(),
    "orthogonal-init": frozenset({"orthogonal-init"}),
    "sb3-init-and-advantages": frozenset({"orthogonal-init", "minibatch-advantages"}),
    "collection-normalizer": frozenset({"collection-normalizer"}),
    "sb3-all": frozenset({"orthogonal-init", "minibatch-advantages", "collection-normalizer"}),
    "std-floor": frozenset({"std-floor"}),
}
# "std-floor" is not SB3's but ppo1's own normaliser (baselines.common.mpi_running_mean_std): it divides
# by sqrt(max(var, 1e-2)), so no observation component is scaled by less than 0.1, where orch (and
# SB3's VecNormalize) divide by sqrt(var + 1e-8).
PPO1_VAR_FLOOR = 1e-2


def source_of(config: str) -> str:
    """The env a config trains on (Hopper unless it names one)."""
    return CONFIGS[config].get("source", "hopper")


def train_params(config: str) -> dict[str, Any]:
    """A config's TrainConfig fields other than the env."""
    return {k: v for k, v in CONFIGS[config].items() if k != "source"}


@dataclasses.dataclass(frozen=True)
class RunSpec:
    impl: str
    """orch | sb3"""
    config: str
    seed: int
    timesteps: int
    snapshot_steps: int
    eval_episodes: int
    eval_steps: int
    variant: str = "normc-init"
    overrides: tuple[tuple[str, Any], ...] = ()
    """training keys set on top of the config (`--set KEY=VALUE`), in the order given"""
    targets: tuple[str, ...] = ()
    """target envs each snapshot is also evaluated on (orch runs), beside the source"""

    @property
    def source(self) -> str:
        return source_of(self.config)

    @property
    def setting(self) -> str:
        """The config and its overrides, e.g. "thesis16 batch_size=32 reward_scale=0.1": what
        `bench/learning_compare.py --config` matches."""
        return " ".join([self.config, *(f"{k}={_shown(v)}" for k, v in self.overrides)])

    @property
    def label(self) -> str:
        impl = self.impl if self.variant == "normc-init" else f"{self.impl}+{self.variant}"
        return f"{impl}/{self.setting.replace(' ', ',')}/seed{self.seed}"


def _shown(value: Any) -> str:
    return "null" if value is None else str(value)


def parse_override(text: str) -> tuple[str, Any]:
    """ "KEY=VALUE" -> (key, value), the value read as YAML reads it (0.1, null, return)."""
    import yaml

    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    return key, yaml.safe_load(value)


def orthogonal_init(policy: Any, critic: Any, seed: int) -> None:
    """SB3's initialisation in place: orthogonal weights with gain sqrt(2) in hidden layers, 0.01 in
    the policy's output and 1 in the critic's, zero biases; log-std untouched (0 in both codes)."""
    import torch

    generator = torch.Generator().manual_seed(seed)
    for net, out_gain in ((policy.mean_net, 0.01), (critic.value_net, 1.0)):
        linears = [m for m in net if isinstance(m, torch.nn.Linear)]
        for i, linear in enumerate(linears):
            gain = out_gain if i == len(linears) - 1 else math.sqrt(2)
            torch.nn.init.orthogonal_(linear.weight, gain=gain, generator=generator)
            torch.nn.init.zeros_(linear.bias)


def per_minibatch_advantages(policy_loss: Any) -> Any:
    """`policy_loss` that first standardises its minibatch's advantages, as SB3's PPO does
    ((a - mean) / (std + 1e-8), std with Bessel's correction). orch standardises over the whole batch
    before the epochs; standardising again per minibatch gives SB3's values up to rounding."""

    def loss(logp_new: Any, logp_old: Any, advantages: Any, clip: float) -> Any:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        return policy_loss(logp_new, logp_old, advantages, clip)

    return loss


def ppo1_scale(rms: Any) -> Any:
    """What ppo1's normaliser divides by: sqrt(max(var, 1e-2))."""
    import numpy as np

    return np.sqrt(np.maximum(rms.var, PPO1_VAR_FLOOR))


@contextlib.contextmanager
def _trained_as(variant: str, algorithm: Any, seed: int) -> Iterator[None]:
    """`algorithm` (a PPO) set up as `variant` says while the block trains it. The per-minibatch
    advantages swap this process's `workers.algos.update.policy_loss` and use the autograd backend
    (the hand-written one folds the loss into its own kernels), restored after: the pool reuses its
    processes. The collection normaliser is a training key (`train_config`). The std floor replaces
    `RunningMeanStd.scale`, which the rollout, the update's batch and the evaluation all divide by."""
    from workers.algos import update
    from workers.algos.normalizer import RunningMeanStd

    features = VARIANTS[variant]
    original, original_scale = update.policy_loss, RunningMeanStd.scale
    if "orthogonal-init" in features:
        orthogonal_init(algorithm.policy, algorithm.critic, seed)
    if "minibatch-advantages" in features:
        algorithm.backend = "autograd"
        update.policy_loss = per_minibatch_advantages(original)
    if "std-floor" in features:
        RunningMeanStd.scale = property(ppo1_scale)  # type: ignore[method-assign]
    try:
        yield
    finally:
        update.policy_loss = original
        RunningMeanStd.scale = original_scale  # type: ignore[method-assign]


def train_config(spec: RunSpec) -> Any:
    from workers.config import TrainConfig

    params = train_params(spec.config) | dict(spec.overrides)
    if "collection-normalizer" in VARIANTS[spec.variant]:
        params["update_normalizer"] = "collected"
    per_iteration = params["num_envs"] * params["horizon"]
    return TrainConfig(
        source=spec.source,
        seed=spec.seed,
        total_timesteps=spec.timesteps,
        snapshot_every=max(1, round(spec.snapshot_steps / per_iteration)),
        **params,
    )


def _log(spec: RunSpec, text: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {spec.label}: {text}", flush=True)


def run_orch(spec: RunSpec) -> dict[str, Any]:
    """Train with orch's Trainer; evaluate each snapshot as it is written."""
    import torch

    from workers.evaluate import evaluate
    from workers.jobs import SnapshotToEvaluate
    from workers.train import Trainer

    torch.set_num_threads(1)
    config = train_config(spec)
    curve: list[dict[str, float]] = []
    started = time.perf_counter()
    train_s = 0.0
    with (
        tempfile.TemporaryDirectory(prefix="orch-learning-") as tmp,
        Trainer(config, f"file://{tmp}") as t,
        _trained_as(spec.variant, t.algorithm, spec.seed),
    ):
        _log(spec, f"{config.iterations} iterations, snapshot every {config.snapshot_every}")
        kl_max = math.nan  # the largest approx. KL of the protagonist's updates since the last snapshot
        while not t.done:
            it_started = time.perf_counter()
            results = t.run_iterations(1)  # PPO: one phase; the RARL family: protagonist, adversary
            train_s += time.perf_counter() - it_started
            protagonist = results[0]
            kl_max = max(kl_max, protagonist.metrics.get("approx_kl", math.nan), key=_finite_or_low)
            for snap in results[-1].snapshots:
                if snap.role != "protagonist":
                    continue
                evaluations = {
                    target: evaluate(
                        f"file://{tmp}",
                        [SnapshotToEvaluate(protagonist.iteration, snap.uri)],
                        target,
                        episodes=spec.eval_episodes,
                        steps_per_seed=spec.eval_steps,
                    )[0]
                    for target in (spec.source, *spec.targets)
                }
                ev = evaluations[spec.source]
                point = _point(
                    protagonist.iteration,
                    protagonist.timesteps,
                    ev.mean_return,
                    ev.std_return,
                    ev.mean_length,
                    protagonist.metrics.get("train_return", math.nan),
                    started,
                )
                point["explained_variance"] = protagonist.metrics.get("explained_variance", math.nan)
                point["value_loss"] = protagonist.metrics.get("value_loss", math.nan)
                for key in ("entropy", "approx_kl", "clip_fraction"):
                    point[key] = protagonist.metrics.get(key, math.nan)
                point["approx_kl_max"], kl_max = kl_max, math.nan
                if spec.targets:
                    point["targets"] = {k: e.mean_return for k, e in evaluations.items() if k != spec.source}
                curve.append(point)
                _log(spec, _point_text(point))
    return _summary(spec, curve, train_s, time.perf_counter() - started)


def _finite_or_low(x: float) -> float:
    return x if math.isfinite(x) else -math.inf


def _point(
    iteration: int,
    timesteps: int,
    mean: float,
    std: float,
    length: float,
    train_return: float,
    started: float,
) -> dict[str, float]:
    return {
        "iteration": iteration,
        "timesteps": timesteps,
        "eval_return": mean,
        "eval_std": std,
        "eval_length": length,
        "train_return": train_return,
        "wall_s": time.perf_counter() - started,
    }


def _point_text(p: dict[str, Any]) -> str:
    targets = "".join(f"  {k.partition('?')[2] or k} {v:.0f}" for k, v in p.get("targets", {}).items())
    ev = f"  ev {p['explained_variance']:.2f}" if "explained_variance" in p else ""
    if "entropy" in p:
        ev += f"  ent {p['entropy']:.2f}  kl max {p['approx_kl_max']:.3f}"
    return (
        f"it {p['iteration']:4d}  steps {p['timesteps']:8d}  eval {p['eval_return']:7.1f} "
        f"± {p['eval_std']:6.1f}  len {p['eval_length']:6.1f}  train {p['train_return']:7.1f}{ev}  "
        f"{p['wall_s']:6.0f}s{targets}"
    )


def _summary(spec: RunSpec, curve: list[dict[str, float]], train_s: float, wall_s: float) -> dict[str, Any]:
    best = max(curve, key=lambda p: p["eval_return"])
    _log(
        spec,
        f"done in {wall_s:.0f}s: last {curve[-1]['eval_return']:.1f}, best {best['eval_return']:.1f} "
        f"at {best['timesteps']} steps",
    )
    return {
        "run": {**dataclasses.asdict(spec), "source": spec.source, "setting": spec.setting},
        "label": spec.label,
        "curve": curve,
        "last_return": curve[-1]["eval_return"],
        "best_return": best["eval_return"],
        "best_timesteps": best["timesteps"],
        "train_s": train_s,
        "wall_s": wall_s,
    }


SB3_OVERRIDES = {"batch_size", "minibatch_size", "reward_scale", "reward_normalizer", "clip", "lr", "epochs"}
"""the `--set` keys an SB3 run maps: the value-scale readings as VecNormalize(norm_reward=True, clip
10) and a reward multiplier after it, the rest as PPO's own arguments"""


def _scaled_rewards_wrapper() -> Any:
    from stable_baselines3.common.vec_env import VecEnvWrapper

    class ScaledRewards(VecEnvWrapper):
        """Rewards multiplied by a constant, as `reward_scale` multiplies what orch's GAE reads."""

        def __init__(self, venv: Any, scale: float) -> None:
            super().__init__(venv)
            self.scale = scale

        def reset(self) -> Any:
            return self.venv.reset()

        def step_wait(self) -> Any:
            obs, rewards, dones, infos = self.venv.step_wait()
            return obs, rewards * self.scale, dones, infos

    return ScaledRewards


def run_sb3(spec: RunSpec) -> dict[str, Any]:
    """Stable-Baselines3 PPO with the same configuration, evaluated with orch's episode runner.

    Mapped as closely as SB3 allows: obs normalised by VecNormalize (clip 5, rewards untouched, as
    ppo1), tanh 2x64 separate policy and value nets, state-independent log-std 0, vf_coef 1, no
    gradient clipping, advantages standardised per minibatch (SB3's way; ppo1 per batch), linear
    schedules as progress_remaining. SB3's own init (orthogonal) differs from ppo1's normc.
    """
    import numpy as np
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    ScaledRewards = _scaled_rewards_wrapper()

    from db.store import SnapshotStore
    from workers.algos.networks import GaussianPolicy
    from workers.algos.normalizer import RunningMeanStd
    from workers.envs import make
    from workers.evaluate import evaluate
    from workers.jobs import SnapshotToEvaluate
    from workers.snapshot import policy_state, write_snapshot

    torch.set_num_threads(1)
    params = CONFIGS[spec.config] | dict(spec.overrides)
    unmapped = {k for k, _ in spec.overrides} - SB3_OVERRIDES
    if unmapped:
        raise SystemExit(f"error: SB3 runs cannot take --set {', '.join(sorted(unmapped))}")
    n_envs, horizon = params["num_envs"], params["horizon"]
    per_iteration = n_envs * horizon
    snapshot_every = max(1, round(spec.snapshot_steps / per_iteration))
    iterations = math.ceil(spec.timesteps / per_iteration)

    def schedule(value: float, kind: str) -> Any:
        if kind == "constant":
            return value
        # SB3's progress_remaining is 1 - t/T at the start of each rollout, as ppo1's multiplier.
        return lambda progress_remaining: value * progress_remaining

    venv = DummyVecEnv([lambda: make(spec.source)] * n_envs)
    venv.seed(spec.seed)
    venv = VecNormalize(
        venv,
        norm_obs=True,
        norm_reward=params.get("reward_normalizer", "none") == "return",
        clip_obs=5.0,
        clip_reward=10.0,
        gamma=params["gamma"],
    )
    if params.get("reward_scale", 1.0) != 1.0:
        venv = ScaledRewards(venv, params["reward_scale"])
    model = PPO(
        "MlpPolicy",
        venv,
        learning_rate=schedule(params["lr"], params["lr_schedule"]),
        n_steps=horizon,
        batch_size=params.get("minibatch_size") or params["batch_size"] * n_envs,
        n_epochs=params["epochs"],
        gamma=params["gamma"],
        gae_lambda=params["lam"],
        clip_range=schedule(params["clip"], params["clip_schedule"]),
        ent_coef=0.0,
        vf_coef=1.0,
        max_grad_norm=1e10,
        policy_kwargs=dict(net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=torch.nn.Tanh),
        seed=spec.seed,
        device="cpu",
        verbose=0,
    )
    probe = make(spec.source)
    obs_dim, act_dim = probe.observation_space.shape[0], probe.action_space.shape[0]
    probe.close()
    tmp = tempfile.TemporaryDirectory(prefix="sb3-learning-")
    store_url = f"file://{tmp.name}"
    curve: list[dict[str, float]] = []
    started = time.perf_counter()
    eval_s = [0.0]

    def evaluate_now(iteration: int) -> None:
        """SB3's policy as an orch snapshot, so both are evaluated by the same `evaluate`."""
        t0 = time.perf_counter()
        policy = GaussianPolicy(obs_dim, act_dim)
        sb3 = model.policy
        pairs = (
            (0, sb3.mlp_extractor.policy_net[0]),
            (2, sb3.mlp_extractor.policy_net[2]),
            (4, sb3.action_net),
        )
        with torch.no_grad():
            for ours, theirs in pairs:
                policy.mean_net[ours].weight.copy_(theirs.weight)
                policy.mean_net[ours].bias.copy_(theirs.bias)
            policy.log_std.copy_(sb3.log_std)
        rms = RunningMeanStd(obs_dim)
        rms.mean, rms.var = venv.obs_rms.mean.astype(np.float64), venv.obs_rms.var.astype(np.float64)
        stored = write_snapshot(SnapshotStore(store_url), *policy_state(policy, rms))
        (ev,) = evaluate(
            store_url,
            [SnapshotToEvaluate(iteration, stored.uri)],
            spec.source,
            episodes=spec.eval_episodes,
            steps_per_seed=spec.eval_steps,
        )
        ep_info = [e["r"] for e in model.ep_info_buffer] if model.ep_info_buffer else []
        point = _point(
            iteration,
            iteration * per_iteration,
            ev.mean_return,
            ev.std_return,
            ev.mean_length,
            float(np.mean(ep_info)) if ep_info else math.nan,
            started,
        )
        curve.append(point)
        _log(spec, _point_text(point))
        eval_s[0] += time.perf_counter() - t0

    class Snapshots(BaseCallback):
        def _on_step(self) -> bool:
            return True

        def _on_rollout_start(self) -> None:
            # Called before each rollout but the first: the previous iteration's update is done.
            done = self.model.num_timesteps // per_iteration
            if done and done % snapshot_every == 0:
                evaluate_now(done)

    model.learn(total_timesteps=iterations * per_iteration, callback=Snapshots())
    evaluate_now(iterations)
    venv.close()
    tmp.cleanup()
    wall = time.perf_counter() - started
    return _summary(spec, curve, wall - eval_s[0], wall)


def _run(spec: RunSpec) -> dict[str, Any]:
    return run_orch(spec) if spec.impl == "orch" else run_sb3(spec)


def setting_of(run: dict[str, Any]) -> str:
    """A results file's run's setting (files written before `--set` hold the config alone)."""
    return str(run["run"].get("setting", run["run"]["config"]))


def aggregate(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (impl, config): mean over seeds of last and per-seed-best returns; best of the mean curve."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in runs:
        groups.setdefault((r["run"]["impl"], setting_of(r)), []).append(r)
    out = []
    for (impl, config), rs in sorted(groups.items()):
        n_points = min(len(r["curve"]) for r in rs)
        mean_curve = [
            {
                "timesteps": rs[0]["curve"][i]["timesteps"],
                "eval_return": sum(r["curve"][i]["eval_return"] for r in rs) / len(rs),
            }
            for i in range(n_points)
        ]
        best_mean = max(mean_curve, key=lambda p: p["eval_return"])
        out.append(
            {
                "impl": impl,
                "config": config,
                "seeds": sorted(r["run"]["seed"] for r in rs),
                "mean_last_return": sum(r["last_return"] for r in rs) / len(rs),
                "mean_best_return": sum(r["best_return"] for r in rs) / len(rs),
                "best_of_mean_curve": best_mean["eval_return"],
                "best_of_mean_curve_timesteps": best_mean["timesteps"],
                "mean_curve": mean_curve,
                "train_s": sum(r["train_s"] for r in rs) / len(rs),
            }
        )
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--timesteps", type=int, default=1_000_000)
    parser.add_argument("--snapshot-steps", type=int, default=50_000, help="env steps between snapshots")
    parser.add_argument("--eval-episodes", type=int, default=10, help="seeded streams per snapshot")
    parser.add_argument("--eval-steps", type=int, default=1000, help="steps per seeded stream")
    parser.add_argument("--sb3", action="store_true", help="also train SB3 PPO on the same configs/seeds")
    parser.add_argument("--sb3-only", action="store_true", help="only SB3 (to compare with an earlier run)")
    parser.add_argument(
        "--variant",
        choices=list(VARIANTS),
        default="normc-init",
        help="which of SB3's choices (or ppo1's own normaliser) orch trains with (SB3 runs ignore it)",
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        type=parse_override,
        default=[],
        metavar="KEY=VALUE",
        help="a training key on top of each config (repeatable), e.g. --set reward_scale=0.1",
    )
    parser.add_argument(
        "--targets",
        nargs="+",
        default=[],
        metavar="TARGET",
        help="target envs each orch snapshot is also evaluated on, e.g. 'hopper?torso_mass=6'",
    )
    parser.add_argument("--jobs", type=int, default=2, help="runs trained in parallel processes")
    parser.add_argument("--json", type=Path, default=Path("learning.json"), help="results file")
    parser.add_argument("--quick", action="store_true", help="tiny run: 3 iterations, short evaluation")
    args = parser.parse_args(argv)
    if args.quick:
        args.timesteps, args.snapshot_steps, args.eval_episodes, args.eval_steps = 3 * 2048, 2048, 2, 200
        args.seeds = args.seeds[:1]

    impls = ["sb3"] if args.sb3_only else (["orch", "sb3"] if args.sb3 else ["orch"])
    specs = [
        RunSpec(
            impl,
            config,
            seed,
            args.timesteps,
            args.snapshot_steps,
            args.eval_episodes,
            args.eval_steps,
            args.variant if impl == "orch" else "normc-init",
            tuple(args.overrides),
            tuple(args.targets),
        )
        for impl in impls
        for config in args.configs
        for seed in args.seeds
    ]
    meta = {**machine(), "argv": sys.argv[1:], "configs": {c: CONFIGS[c] for c in args.configs}}
    print(f"{len(specs)} runs, {args.jobs} at a time: {', '.join(s.label for s in specs)}", flush=True)
    runs: list[dict[str, Any]] = []
    ctx = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(max_workers=args.jobs, mp_context=ctx) as pool:
        futures = [pool.submit(_run, s) for s in specs]
        for fut in concurrent.futures.as_completed(futures):
            runs.append(fut.result())
            runs.sort(key=lambda r: r["label"])
            write_json(args.json, {"meta": meta, "runs": runs, "summary": aggregate(runs)})

    summary = aggregate(runs)
    write_json(args.json, {"meta": meta, "runs": runs, "summary": summary})
    print()
    for s in summary:
        curves = {
            r["run"]["seed"]: r["curve"]
            for r in runs
            if (r["run"]["impl"], setting_of(r)) == (s["impl"], s["config"])
        }
        print(f"{s['impl']}/{s['config']}: deterministic eval return by snapshot")
        rows = [
            [p["timesteps"], *(curves[seed][i]["eval_return"] for seed in s["seeds"]), p["eval_return"]]
            for i, p in enumerate(s["mean_curve"])
        ]
        print(table(["timesteps", *(f"seed {seed}" for seed in s["seeds"]), "mean"], rows))
        print()
    print(
        table(
            [
                "impl",
                "config",
                "seeds",
                "mean last",
                "mean best",
                "best of mean curve",
                "at steps",
                "train s",
            ],
            [
                [
                    s["impl"],
                    s["config"],
                    len(s["seeds"]),
                    s["mean_last_return"],
                    s["mean_best_return"],
                    s["best_of_mean_curve"],
                    s["best_of_mean_curve_timesteps"],
                    s["train_s"],
                ]
                for s in summary
            ],
        )
    )
    print(f"target: mean return >= {TARGET_RETURN:.0f} at 1M steps; results in {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
