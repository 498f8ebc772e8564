# Thesis §5.4, Figs. 5.22-5.23 and Table 5.5 (best performing iterations per clip on friction 3.5):
# the same buffer (eps 0.1 vs strict eps 0.01) on floors of tangential friction 3, 3.5 and 4.
# The thesis's continuation experiment (training on friction 4 from a source-trained policy against
# from scratch) is thesis-humanoid-friction-scratch.yaml: its from-scratch half (docs/thesis.md).
#   orch submit configs/thesis-humanoid-friction.yaml --dry-run
#   orch report thesis-humanoid-friction --best-on "humanoid?friction=3.5" --top 1   # Table 5.5
name: thesis-humanoid-friction
description: >-
  §5.4 Humanoid friction: eps 0.1 vs strict eps 0.01, snapshots every 50 iterations on tangential
  friction 3, 3.5 and 4.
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
    - {set: humanoid-friction}     # tangential friction 3, 3.5, 4
  threshold: 5000
