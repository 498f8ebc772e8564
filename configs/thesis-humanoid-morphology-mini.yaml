# thesis-humanoid-morphology.yaml (Figs. 5.16-5.19) at laptop scale: eps 0.1 vs 0.01, 4 envs x 512
# steps, 409,600 env steps per run (200 iterations), snapshots every 25, 4 episodes of 1000 steps on
# the source, tall and short humanoid. It CAN show the buffer plots per morphology and the tables'
# layout; it CANNOT show the thesis's finding (strict clipping's late snapshots running on both
# morphologies): after 200 iterations neither setting runs.
#   orch submit configs/thesis-humanoid-morphology-mini.yaml --wait
name: thesis-humanoid-morphology-mini
description: >-
  §5.3.2 Humanoid morphology at laptop scale: eps 0.1 vs strict eps 0.01, snapshots every 25 on the
  tall and short humanoid; a smoke test of the comparison, not a reproduction.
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
    - humanoid
    - {set: humanoid-morphology}   # tall, short
  threshold: 400
