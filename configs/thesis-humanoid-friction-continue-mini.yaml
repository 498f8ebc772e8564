# thesis-humanoid-friction-continue.yaml (§5.4) at laptop scale: eps 0.1 vs 0.01 on friction 4, each
# from the last snapshot of thesis-humanoid-friction-mini's run (200 iterations on the standard floor)
# and from scratch; 4 envs x 512 steps, 307,200 env steps per run, snapshots every 25, 4 episodes of
# 1000 steps. It CAN show the fine-tuning section's layout and whether a source start gives a
# jump-start; it CANNOT show the thesis's asymptotes (the source runs stop at ~3% of its budget).
#   orch submit configs/thesis-humanoid-friction-mini.yaml --wait
#   orch submit configs/thesis-humanoid-friction-continue-mini.yaml --wait
#   orch report thesis-humanoid-friction-continue-mini
name: thesis-humanoid-friction-continue-mini
description: >-
  §5.4 continuation at laptop scale: eps 0.1 vs strict eps 0.01 on tangential friction 4, each from
  thesis-humanoid-friction-mini's last snapshot and from scratch; a smoke test, not a reproduction.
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
  total_timesteps: 307_200
  snapshot_every: 25
variants:                             # §5.3.2's buffer, each continued and from scratch
  - clip: 0.1
    lr: 3.0e-4
    init_from: {experiment: thesis-humanoid-friction-mini, run: {clip: 0.1}, iteration: last}
  - clip: 0.01
    lr: 1.0e-4
    init_from: {experiment: thesis-humanoid-friction-mini, run: {clip: 0.01}, iteration: last}
  - {clip: 0.1, lr: 3.0e-4}           # from scratch
  - {clip: 0.01, lr: 1.0e-4}
evaluate:
  episodes: 4
  steps_per_seed: 1000
  deterministic: true
  targets:
    - humanoid?friction=4
  threshold: 400
