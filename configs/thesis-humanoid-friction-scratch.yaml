# Thesis §5.4, the continuation experiment's from-scratch half: training on the friction-4 floor from
# a fresh policy, eps 0.1 vs strict eps 0.01, every 50th snapshot evaluated there. The other half,
# the same training started from the last snapshot of thesis-humanoid-friction's source run, needs
# a grid key to start a run from a stored snapshot, which orch does not have yet (docs/thesis.md).
#   orch submit configs/thesis-humanoid-friction-scratch.yaml --dry-run
#   orch report thesis-humanoid-friction-scratch --x steps
name: thesis-humanoid-friction-scratch
description: >-
  §5.4 continuation, from-scratch half: eps 0.1 vs strict eps 0.01 trained on tangential friction 4.
source: humanoid?friction=4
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
    - humanoid?friction=4
  threshold: 5000
