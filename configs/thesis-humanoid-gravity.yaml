# Thesis §5.5.2, Figs. 5.31-5.36: Fig. 5.1's four settings (eps 0.1; strict eps 0.01, 0.025; eps 0.01
# with decaying lr and clip) under 0.5, 1.5 and 1.75 times Earth's gravity, every 50th snapshot.
#   orch submit configs/thesis-humanoid-gravity.yaml --dry-run
#   orch report thesis-humanoid-gravity --best-on "humanoid?gravity_scale=1.75"
name: thesis-humanoid-gravity
description: >-
  §5.5.2 Humanoid gravity: four PPO settings, snapshots every 50 iterations under 0.5, 1.5 and 1.75
  g.
source: humanoid
train:
  algorithm: ppo
  seed: 0
  clip_schedule: constant
  lr_schedule: constant
  num_envs: 16                        # the thesis's 16 seeded processes
  horizon: 2048
  batch_size: 64                      # per env (Table 5.1)
  epochs: 10
  gamma: 0.99
  lam: 0.95
  entropy_coef: 0.0                   # §5.1: no entropy bonus for PPO
  total_timesteps: 49_152_000         # 1500 iterations of 16 x 2048 steps (the buffer plots reach 1500)
  snapshot_every: 50                  # Table 5.1: snapshots every 50 iterations
variants:                             # Fig. 5.1's four settings
  - {clip: 0.1, lr: 3.0e-4}           # OpenAI Baselines' Humanoid PPO (ppo1 run_humanoid.py)
  - {clip: [0.01, 0.025], lr: 1.0e-4} # strict clipping (Table 5.1's lr 1e-4)
  - {clip: 0.01, lr: 1.0e-4, lr_schedule: linear, clip_schedule: linear}   # decaying lr and clip
evaluate:
  episodes: 32
  steps_per_seed: 2048
  deterministic: true
  targets:
    - humanoid
    - {set: humanoid-gravity}      # 0.5, 1.5, 1.75 g
  groups:
    heavier: ["humanoid?gravity_scale=1.5", "humanoid?gravity_scale=1.75"]
  threshold: 5000
