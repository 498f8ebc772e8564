# thesis-humanoid-friction-scratch.yaml (§5.4) at laptop scale: eps 0.1 vs 0.01 trained on friction 4,
# 4 envs x 512 steps, 409,600 env steps per run, snapshots every 25, 4 episodes of 1000 steps there. It CAN
# show the from-scratch learning curves the continuation would be compared with; it CANNOT show the
# comparison itself (the fine-tuned half does not exist yet) or the thesis's asymptotes.
#   orch submit configs/thesis-humanoid-friction-scratch-mini.yaml --wait
name: thesis-humanoid-friction-scratch-mini
description: >-
  §5.4 continuation, from-scratch half at laptop scale: eps 0.1 vs strict eps 0.01 trained on
  tangential friction 4; a smoke test of the comparison, not a reproduction.
source: humanoid?friction=4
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
  total_timesteps: 409_600
  snapshot_every: 25
variants:                             # §5.3.2's buffer: eps 0.1 vs strict eps 0.01
  - {clip: 0.1, lr: 3.0e-4}           # OpenAI Baselines' Humanoid PPO (ppo1 run_humanoid.py)
  - {clip: 0.01, lr: 1.0e-4}          # strict clipping (Table 5.1's lr 1e-4)
evaluate:
  episodes: 4
  steps_per_seed: 1000
  deterministic: true
  targets:
    - humanoid?friction=4
  threshold: 400
