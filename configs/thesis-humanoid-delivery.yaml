# Thesis §5.3.2, Figs. 5.20-5.21 and Table 5.4: the same buffer (eps 0.1 vs strict eps 0.01) on the
# delivery humanoid, a 5 kg box in its right hand (our v5 humanoid weighs 42.1 against the thesis's
# 39.6, so the box is relatively lighter: docs/thesis.md), and on the source.
#   orch submit configs/thesis-humanoid-delivery.yaml --dry-run
#   orch report thesis-humanoid-delivery --best-on "humanoid?delivery_mass=5"
name: thesis-humanoid-delivery
description: >-
  §5.3.2 Humanoid delivery: eps 0.1 vs strict eps 0.01, snapshots every 50 iterations carrying a
  5 kg box in the right hand.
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
    - {set: humanoid-delivery}     # a 5 kg box in the right hand
  threshold: 5000
