# Thesis §3.1.1 and §5.3.1 at scale: choose the algorithm, its clip, entropy bonuses and curriculum --
# and the snapshot -- on a surrogate validation task near the heavy targets (torso mass 6), with a few
# episodes per snapshot, and only then go to the held-out heaviest torsos (7 and 8).
#   orch tune configs/tune-hopper-heavy.yaml            # detached; `orch status tune-hopper-heavy`
# Budget per trial as configs/thesis-hopper-morphology.yaml (an RARL iteration is two rollouts of
# 16 x 2048 steps; 60M env steps give ~916 iterations, a snapshot every 10; a PPO trial spends the same
# env steps in ~1832 iterations: the budget is the same, not the iteration count). A trial whose validation
# return falls below the median of the finished trials at the same iteration is stopped.
name: tune-hopper-heavy
description: >-
  PPO and the RARL family tuned on torso mass 6 (8 validation episodes per snapshot), held out on
  torso masses 7 and 8 with the full protocol.
source: hopper
train:
  seed: 0
  iterations_pro: 1
  iterations_adv: 1
  clip_schedule: constant
  lr: 3.0e-4
  lr_schedule: constant
  num_envs: 16
  horizon: 2048
  batch_size: 512
  epochs: 10
  gamma: 0.99
  lam: 0.95
  total_timesteps: 60_000_000
  snapshot_every: 10
search:
  algorithm: [ppo, rarl, sc-rarl, acc-rarl]
  clip: {type: float, low: 0.01, high: 0.3, log: true}      # strict clipping (§3.1.2) to the usual
  entropy_coef: [0.0, 0.001]
  adversary_entropy_coef: [0.0, 0.001]
  curriculum: [none, last_t, ps]
  curriculum_last_t: {type: int, low: 10, high: 50, step: 10}
  chi: {type: float, low: 0.1, high: 0.9}
validation:
  - {env: hopper, torso_mass: 6}
targets:
  - {env: hopper, torso_mass: [7, 8]}
objective:
  metric: best_snapshot
  episodes: 8
  steps_per_seed: 2048
evaluate:
  episodes: 32
  steps_per_seed: 2048
  deterministic: true
  threshold: 2500
n_trials: 40
parallel: 4
sampler: {type: tpe, seed: 0}
pruner: {type: median, n_startup_trials: 5, n_warmup_steps: 100}
