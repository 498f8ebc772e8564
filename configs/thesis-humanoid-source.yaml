# Thesis §5.1, Fig. 5.1: Humanoid learning curves of four PPO settings on the standard Humanoid: the
# Baselines' Humanoid settings (eps 0.1) and strict clipping eps 0.01, 0.025 and 0.01 with linearly
# decaying lr and clip (Table 5.1: batch 64, lr 1e-4, snapshots every 50 iterations, 16 envs x 2048
# steps), 1500 iterations each. Evaluated on the source env only. The same four settings make the
# buffer of thesis-humanoid-gravity.yaml.
#   orch submit configs/thesis-humanoid-source.yaml --dry-run
#   orch report thesis-humanoid-source --x steps
name: thesis-humanoid-source
description: >-
  §5.1 Fig. 5.1: four PPO settings (eps 0.1; strict eps 0.01, 0.025; eps 0.01 with decaying lr and
  clip) on the standard Humanoid.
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
  threshold: 5000
