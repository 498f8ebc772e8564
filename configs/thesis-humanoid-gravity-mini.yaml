# thesis-humanoid-gravity.yaml (Figs. 5.31-5.36) at laptop scale: the four settings, 4 envs x 512
# steps, 245,760 env steps per run (120 iterations), snapshots every 12, 4 episodes of 1000 steps on
# the source and 0.5, 1.5, 1.75 g. It CAN show the buffer plot per gravity and the grouped heatmap;
# it CANNOT show the thesis's finding (decaying clip's late snapshots best at 1.75 g): the decay
# reaches its end after 120 iterations, not 1500.
#   orch submit configs/thesis-humanoid-gravity-mini.yaml --wait
name: thesis-humanoid-gravity-mini
description: >-
  §5.5.2 Humanoid gravity at laptop scale: four PPO settings, snapshots every 12 under 0.5, 1.5 and
  1.75 g; a smoke test of the comparison, not a reproduction.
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
  total_timesteps: 245_760
  snapshot_every: 12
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
    - {set: humanoid-gravity}      # 0.5, 1.5, 1.75 g
  groups:
    heavier: ["humanoid?gravity_scale=1.5", "humanoid?gravity_scale=1.75"]
  threshold: 400
