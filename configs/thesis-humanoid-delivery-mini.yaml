# thesis-humanoid-delivery.yaml (Figs. 5.20-5.21) at laptop scale: eps 0.1 vs 0.01, 4 envs x 512
# steps, 409,600 env steps per run, snapshots every 25, 4 episodes of 1000 steps on the source and
# the delivery humanoid. It CAN show the buffer plot and the best-iterations table; it CANNOT show
# the thesis's concave curve (best near iteration 1200): it stops at 200 iterations.
#   orch submit configs/thesis-humanoid-delivery-mini.yaml --wait
name: thesis-humanoid-delivery-mini
description: >-
  §5.3.2 Humanoid delivery at laptop scale: eps 0.1 vs strict eps 0.01, snapshots every 25 carrying
  a 5 kg box in the right hand; a smoke test of the comparison, not a reproduction.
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
    - {set: humanoid-delivery}     # a 5 kg box in the right hand
  threshold: 400
