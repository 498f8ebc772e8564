# Thesis §5.3.2, Figs. 5.16-5.19: the Humanoid policy buffer of eps 0.1 (the Baselines' settings) and
# strict eps 0.01, every 50th snapshot on the tall (one upper-waist segment added) and short (removed)
# humanoid, and on the source. 16 envs x 2048 steps, 1500 iterations, 32 seeded episodes of 2048 steps.
#   orch submit configs/thesis-humanoid-morphology.yaml --dry-run
#   orch report thesis-humanoid-morphology --validation humanoid     # Table 5.3's layout
name: thesis-humanoid-morphology
description: >-
  §5.3.2 Humanoid morphology: eps 0.1 vs strict eps 0.01, snapshots every 50 iterations on the tall
  and short humanoid.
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
variants:                             # §5.3.2's buffer: eps 0.1 vs strict eps 0.01
  - {clip: 0.1, lr: 3.0e-4}           # OpenAI Baselines' Humanoid PPO (ppo1 run_humanoid.py)
  - {clip: 0.01, lr: 1.0e-4}          # strict clipping (Table 5.1's lr 1e-4)
evaluate:
  episodes: 32
  steps_per_seed: 2048
  deterministic: true
  targets:
    - humanoid
    - {set: humanoid-morphology}   # tall, short
  threshold: 5000
