# Thesis §5.4, the continuation experiment: training on the friction-4 floor starting from the last
# snapshot of thesis-humanoid-friction's source-trained run (policy, critic and normaliser; a fresh
# Adam), against the same training from scratch, eps 0.1 vs strict eps 0.01. The thesis finds a
# higher asymptote and a steeper slope for the continued runs. Needs thesis-humanoid-friction's
# results in the same database (submit refuses the grid until then).
#   orch submit configs/thesis-humanoid-friction.yaml --wait
#   orch submit configs/thesis-humanoid-friction-continue.yaml --dry-run
#   orch report thesis-humanoid-friction-continue --x steps   # the fine-tuning section compares them
name: thesis-humanoid-friction-continue
description: >-
  §5.4 continuation: eps 0.1 vs strict eps 0.01 trained on tangential friction 4, each from the
  source-trained policy of thesis-humanoid-friction and from scratch.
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
  total_timesteps: 49_152_000         # 1500 iterations of 16 x 2048 steps, as the source runs
  snapshot_every: 50                  # Table 5.1: snapshots every 50 iterations
variants:                             # §5.3.2's buffer, each continued and from scratch
  - clip: 0.1
    lr: 3.0e-4
    init_from: {experiment: thesis-humanoid-friction, run: {clip: 0.1}, iteration: last}
  - clip: 0.01
    lr: 1.0e-4
    init_from: {experiment: thesis-humanoid-friction, run: {clip: 0.01}, iteration: last}
  - {clip: 0.1, lr: 3.0e-4}           # from scratch (as thesis-humanoid-friction-scratch)
  - {clip: 0.01, lr: 1.0e-4}
evaluate:
  episodes: 32
  steps_per_seed: 2048
  deterministic: true
  targets:
    - humanoid?friction=4
  threshold: 5000
