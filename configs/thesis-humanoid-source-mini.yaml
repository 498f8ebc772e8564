# thesis-humanoid-source.yaml (Fig. 5.1) at laptop scale: the same four settings, 4 envs x 512 steps,
# 299,008 env steps per run (146 iterations), snapshots every 15, 4 episodes of 1000 steps. It CAN
# show the four learning curves and the report's layout (strict clipping learns more slowly at the
# start); it CANNOT show the thesis's asymptotes or which setting generalises (~2% of the budget, one
# target: the source).
#   orch submit configs/thesis-humanoid-source-mini.yaml --wait
name: thesis-humanoid-source-mini
description: >-
  §5.1 Fig. 5.1 at laptop scale: four PPO settings (eps 0.1; strict eps 0.01, 0.025; eps 0.01 with
  decaying lr and clip) on the standard Humanoid; a smoke test of the comparison, not a
  reproduction.
source: humanoid
train:
  algorithm: ppo
  seed: 0
  clip_schedule: constant
  lr_schedule: constant
  num_envs: 4
  horizon: 512
  batch_size: 16                      # per env: 32 minibatches per epoch, as the full grid
  epochs: 10
  gamma: 0.99
  lam: 0.95
  entropy_coef: 0.0
  total_timesteps: 299_008
  snapshot_every: 15
variants:                             # Fig. 5.1's four settings
  - {clip: 0.1, lr: 3.0e-4}           # OpenAI Baselines' Humanoid PPO (ppo1 run_humanoid.py)
  - {clip: [0.01, 0.025], lr: 1.0e-4} # strict clipping (Table 5.1's lr 1e-4)
  - {clip: 0.01, lr: 1.0e-4, lr_schedule: linear, clip_schedule: linear}   # decaying lr and clip
evaluate:
  episodes: 4
  steps_per_seed: 1000
  deterministic: true
  targets:
    - humanoid
  threshold: 400
